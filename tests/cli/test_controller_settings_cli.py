"""``--controller-settings FILE`` on the commands that run controllers: a bad file exits 2 with one line naming the
table and key, before any work (nothing is written)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import ExitTwo

COMMANDS = {
    "track": ["track", "--controller", "bicycle", "--reference", "missing.parquet"],
    "reproduce": ["reproduce", "--quick"],
    "fidelity": ["fidelity", "--quick"],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ("[bicycle]\nhorizn = 3\n", ("[bicycle]", "unknown key 'horizn'")),
        ("[bicycle]\nhorizon = 2.5\n", ("[bicycle]", "'horizon'", "int")),
        ("[bicycle]\nhorizon = -1\n", ("[bicycle]", "horizon must be an integer >= 1")),
        ("[kopman]\nhorizon = 3\n", ("[kopman] is not a controller",)),
    ],
)
def test_a_bad_settings_file_exits_2_naming_the_key(
    command: str, text: str, needles: tuple[str, ...], tmp_path: Path, exits_2: ExitTwo
) -> None:
    settings = tmp_path / "bad.toml"
    settings.write_text(text)
    out = tmp_path / "out"
    exits_2([*COMMANDS[command], "--out", out, "--controller-settings", settings], str(settings), *needles)
    assert not out.exists() or not any(p for p in out.rglob("*") if not p.name.startswith(".")), "nothing written"
