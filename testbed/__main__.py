"""``python -m testbed``: the ``testbed`` command."""

from testbed.cli import run

run()
