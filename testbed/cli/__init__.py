"""The `testbed` command line: the parser and exit codes (`main`), and the subcommands (`commands`)."""
