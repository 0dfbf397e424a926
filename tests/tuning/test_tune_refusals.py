"""``testbed tune`` refuses what it cannot tune in one line (exit 2), before any trial runs or any file is written."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import ExitTwo


@pytest.mark.parametrize(
    ("extra", "needles"),
    [
        (["--controller", "replay", "--budget", "2"], ("replay", "nothing to tune")),
        (["--controller", "koopman", "--budget", "2"], ("needs --model",)),
        (["--controller", "bicycle", "--budget", "0"], ("budget must be an integer >= 1",)),
        (["--controller", "bicycle", "--budget", "2", "--seeds", "0"], ("seeds must be an integer >= 1",)),
        (["--controller", "bicycle", "--budget", "2", "--effort-weight", "-1"], ("effort_weight",)),
        (["--controller", "bicycle", "--budget", "2", "--controller-set", "horizn=3"], ("unknown key 'horizn'",)),
        (["--controller", "bicycle", "--budget", "2"], ("no-data", "no such file")),
    ],
)
def test_tune_refuses_in_one_line(extra: list[str], needles: tuple[str, ...], tmp_path: Path, exits_2: ExitTwo) -> None:
    out = tmp_path / "out" / "s.toml"
    exits_2(["tune", "--data", tmp_path / "no-data", "--out", out, *extra], *needles)
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_a_storage_optuna_cannot_open_is_named(tmp_path: Path) -> None:
    from testbed.errors import ConfigError
    from testbed.tuning.search import open_storage

    for url in ("nonsense", "nodialect://x", f"sqlite:///{tmp_path / 'missing' / 'folder' / 'x.db'}"):
        with pytest.raises(ConfigError, match="Optuna cannot open it") as raised:
            open_storage(url)
        assert url in str(raised.value) and len(str(raised.value).splitlines()) == 1


def test_tune_refuses_a_folder_as_its_out(tmp_path: Path, exits_2: ExitTwo) -> None:
    exits_2(
        ["tune", "--controller", "bicycle", "--data", tmp_path, "--budget", "1", "--out", tmp_path], "is a directory"
    )
