"""The `testbed` command line: the parser and exit codes (`main`), and the subcommands (`commands`).

``run`` is the console script. Building the parser imports none of the stages (``--help`` is instant); a subcommand
imports what it uses when it runs (``testbed.cli.commands``), and a Ctrl-C during start-up ends it with one line and
exit 130, not an import traceback.
"""

import sys


def run() -> None:
    """The ``testbed`` console script and ``python -m testbed``: ``testbed.cli.main.main``, its status the exit
    status."""
    try:
        from testbed.cli.main import main
    except KeyboardInterrupt:
        print("testbed: interrupted by SIGINT while starting; nothing was done", file=sys.stderr)
        sys.exit(130)
    sys.exit(main())
