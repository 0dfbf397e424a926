"""Controller settings files: every controller's settings written and read back equal, the file's tables reaching the
run under ``--controller-set``, and a bad file refused in one line naming the key."""

from __future__ import annotations

import argparse
import dataclasses
import tomllib
from pathlib import Path

import pytest

from testbed.cli.arguments import controller_pairs
from testbed.config import toml_text
from testbed.control.registry import (
    REGISTRY,
    controller_settings,
    load_settings_file,
    read_settings_file,
    write_settings_file,
)
from testbed.errors import ConfigError
from testbed.realism.profile import builtin_profiles, load_profile

TAKERS = [name for name, entry in REGISTRY.items() if entry.settings_type is not None]


def _changed(settings: object) -> object:
    """``settings`` with a field of every kind off its default: an int, a float tuple, a bool and a float."""
    changes = {"horizon": 7, "q": (1.5, 2.5, 0.125, 1e-7), "compensate_delay": False, "delay_s": 0.1 / 3}
    if hasattr(settings, "frame"):
        changes["frame"] = "car"
    return dataclasses.replace(settings, **changes)


@pytest.mark.parametrize("name", TAKERS)
def test_every_controllers_settings_round_trip_through_a_file(name: str, tmp_path: Path) -> None:
    settings = _changed(REGISTRY[name].settings_type())
    path = write_settings_file(tmp_path / "s.toml", {name: settings})
    assert load_settings_file(path) == {name: settings}
    assert set(tomllib.loads(path.read_text())[name]) == {f.name for f in dataclasses.fields(settings)}


def test_a_file_of_several_controllers_round_trips(tmp_path: Path) -> None:
    chosen = {name: _changed(REGISTRY[name].settings_type()) for name in TAKERS}
    assert load_settings_file(write_settings_file(tmp_path / "all.toml", chosen)) == chosen


@pytest.mark.parametrize("profile", builtin_profiles())
def test_realism_profiles_round_trip_through_toml_text(profile: str) -> None:
    given = load_profile(profile)
    assert load_profile(tomllib.loads(toml_text(given.to_dict()))) == given


def _args(path: Path | None, *pairs: str) -> argparse.Namespace:
    return argparse.Namespace(controller_settings=None if path is None else str(path), controller_set=list(pairs))


def test_a_file_sets_its_keys_and_controller_set_overrides_them(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text("[bicycle]\nhorizon = 12\nr = [0.5, 0.25]\n\n[koopman]\nhorizon = 9\n")
    pairs = controller_pairs(_args(path, "horizon=30"), ["bicycle"])
    settings = controller_settings(pairs, ["bicycle"])["bicycle"]
    assert (settings.horizon, settings.r) == (30, (0.5, 0.25))  # the plain key beats the file's bicycle.horizon
    both = controller_settings(controller_pairs(_args(path), ["bicycle", "koopman"]), ["bicycle", "koopman"])
    assert (both["bicycle"].horizon, both["koopman"].horizon) == (12, 9)
    assert controller_pairs(_args(None, "horizon=5"), ["bicycle"]) == {"horizon": "5"}


BAD = [
    ("[bicycle]\nhorizn = 12\n", ("[bicycle]", "unknown key 'horizn'", "valid keys")),
    ('[bicycle]\nhorizon = "twelve"\n', ("[bicycle]", "'horizon'", "int")),
    ("[bicycle]\nhorizon = 0\n", ("[bicycle]", "horizon must be an integer >= 1")),
    ("[koopman]\nq = [1.0, 2.0]\n", ("[koopman]", "q must be a tuple of 4")),
    ("[bicycle]\nsteer_max = 2.0\n", ("[bicycle]", "steer_max")),
    ("[bicycel]\nhorizon = 12\n", ("[bicycel] is not a controller", "bicycle")),
    ("[replay]\nhorizon = 12\n", ("[replay] is not a controller that takes settings",)),
    ("horizon = 12\n", ("'horizon' is not a table",)),
    ("[bicycle\n", ("invalid TOML",)),
]


@pytest.mark.parametrize(("text", "needles"), BAD)
def test_a_bad_file_is_refused_in_one_line_naming_the_key(text: str, needles: tuple[str, ...], tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as raised:
        read_settings_file(path)
    message = str(raised.value)
    assert len(message.splitlines()) == 1 and message.startswith(f"--controller-settings {path}: "), message
    for needle in needles:
        assert needle in message, message


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        read_settings_file(tmp_path / "none.toml")


def test_settings_of_another_type_are_not_written(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="settings must be NMPCSettings"):
        write_settings_file(tmp_path / "s.toml", {"bicycle": REGISTRY["koopman"].settings_type()})
    assert not (tmp_path / "s.toml").exists()
