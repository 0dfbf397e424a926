"""Running ``testbed`` in the test's own process."""

from __future__ import annotations

import contextlib
import io
import json

from testbed.cli.main import main


def run_json(argv: list) -> dict:
    """``testbed ARGV --json`` in this process (it must exit 0); its printed JSON."""
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main([*map(str, argv), "--json"]) == 0
    return json.loads(stdout.getvalue())
