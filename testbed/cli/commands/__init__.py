"""The ``testbed`` subcommands, one module each (named by ``testbed.cli.main``'s ``handler``): a module reads its
parsed arguments in ``run(args)``, calls the stage that does the work, prints, and returns the exit status.

A module imports only the stages its command uses, and only when that command runs (``testbed.cli.guard``), so
that ``testbed --help`` and a light command load none of the heavy libraries. Bad input raises ``ConfigError``,
``InputError`` or ``DataError``, which ``testbed.cli.main`` turns into one line and exit status 2.
"""
