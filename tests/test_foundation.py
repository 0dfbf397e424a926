"""What every stage builds on: the RK4 step against exact solutions, the heading conventions, strict JSON, atomic
writes, settings from KEY=VALUE pairs (tuple fields included) and the controllers' ``--controller-set``."""

from __future__ import annotations

import importlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import testbed
from testbed.angles import turns_between, unwrap_next, wrap_angle
from testbed.config import convert, from_mapping, settable_fields, type_name
from testbed.control.lmpc import LMPCSettings
from testbed.control.nmpc import NMPCSettings
from testbed.control.registry import controller_settings
from testbed.errors import ConfigError, first_line
from testbed.files import cleanup_temporaries, json_ready, write_atomic
from testbed.plants.base import rk4_step
from testbed.store import FINGERPRINTS, write_unless_current


def test_rk4_step_is_the_fourth_order_taylor_polynomial_on_a_linear_system() -> None:
    """For y' = a y one classical RK4 step multiplies y by 1 + z + z^2/2 + z^3/6 + z^4/24, z = a h."""
    a, h = -3.0, 0.1
    y = rk4_step(lambda t, y: a * y, 0.0, np.array([2.0, -1.0]), h)
    z = a * h
    np.testing.assert_allclose(y, np.array([2.0, -1.0]) * (1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24), rtol=1e-15)


def test_rk4_step_integrates_a_quartic_in_time_exactly() -> None:
    """y' = f(t) is Simpson's rule, exact for polynomials of degree <= 3; the time argument reaches f."""
    y = rk4_step(lambda t, y: np.array([4 * t**3 - 2 * t + 1]), 0.5, np.array([0.0]), 0.25)
    exact = (0.75**4 - 0.75**2 + 0.75) - (0.5**4 - 0.5**2 + 0.5)
    assert y[0] == pytest.approx(exact, abs=1e-15)


def test_headings_wrap_into_minus_pi_pi_and_unwrap_continuously() -> None:
    angles = np.array([0.0, math.pi, -math.pi, 3 * math.pi, 7.5, -7.5, 1e-12])
    wrapped = wrap_angle(angles)
    assert np.all((wrapped >= -math.pi) & (wrapped < math.pi))
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-12)
    np.testing.assert_allclose(np.sin(wrapped), np.sin(angles), atol=1e-12)
    theta, readings = 0.0, np.remainder(np.linspace(0.0, 20.0, 400) + math.pi, math.tau) - math.pi
    unwrapped = [theta := unwrap_next(theta, r) for r in readings]
    np.testing.assert_allclose(unwrapped, np.linspace(0.0, 20.0, 400), atol=1e-12)
    assert turns_between(4 * math.pi + 0.1, 0.0) == 2 and turns_between(-3.0, 3.5) == -1
    assert turns_between(math.nan, 0.0) == 0


def test_json_ready_is_strict_json() -> None:
    value = {"a": (1.0, math.nan), "b": np.float64(2.5), "c": [np.inf, {"d": np.int64(3)}], 4: np.array([1.0, 2.0])}
    ready = json_ready(value)
    assert ready == {"a": [1.0, None], "b": 2.5, "c": [None, {"d": 3}], "4": [1.0, 2.0]}
    assert json.loads(json.dumps(ready, allow_nan=False)) == ready


def test_a_failed_atomic_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    target.write_text("old")

    def fail(tmp: str) -> None:
        Path(tmp).write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_atomic(target, fail)
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    (tmp_path / ".tmp-out.txt.abc").write_text("left by a killed writer")
    assert [p.name for p in cleanup_temporaries(tmp_path)] == [".tmp-out.txt.abc"]
    assert first_line(ValueError("first\nsecond")) == "first" and first_line(ValueError()) == "ValueError"


def test_an_output_is_rewritten_only_when_its_fingerprint_or_its_size_changed(tmp_path: Path) -> None:
    """``write_unless_current``: the first call writes; the same fingerprint keeps the file; another fingerprint,
    or a file whose size is not the one remembered, or a missing one, writes again; a writer that fails leaves no
    fingerprint, so the next call writes."""
    target, calls = tmp_path / "figure.png", []

    def write(text: str = "drawn") -> None:
        calls.append(text)
        target.write_text(text)

    assert write_unless_current(target, "a", write) and calls == ["drawn"]
    assert not write_unless_current(target, "a", write) and calls == ["drawn"]
    assert write_unless_current(target, "b", write) and len(calls) == 2
    target.write_text("damaged, longer")
    assert write_unless_current(target, "b", write) and len(calls) == 3
    target.unlink()
    assert write_unless_current(target, "b", write) and len(calls) == 4

    def fail() -> None:
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_unless_current(target, "c", fail)
    assert target.name not in json.loads((tmp_path / FINGERPRINTS).read_text())
    assert write_unless_current(target, "b", write) and len(calls) == 5


def test_tuple_fields_take_comma_lists_and_sequences() -> None:
    fields = settable_fields(LMPCSettings)
    assert fields["horizon"] is int and type_name(fields["q"]) == "comma list of float"
    settings = from_mapping(LMPCSettings, {"q": "1e4, 1e4, 300, 10", "p": [0.1, 1], "horizon": "12"}, "lmpc")
    assert settings.q == (1e4, 1e4, 300.0, 10.0) and settings.p == (0.1, 1.0) and settings.horizon == 12
    assert convert("1,2", tuple[int, ...], "k") == (1, 2)
    with pytest.raises(ConfigError, match=r"lmpc: 'q' must be a float, got 'x'"):
        from_mapping(LMPCSettings, {"q": "1,x,3,4"}, "lmpc")
    with pytest.raises(ConfigError, match=r"lmpc: .*q must be a tuple of 4"):
        from_mapping(LMPCSettings, {"q": "1,2"}, "lmpc")
    with pytest.raises(ConfigError, match="empty list"):
        from_mapping(LMPCSettings, {"q": " , "}, "lmpc")


def test_controller_set_reaches_every_controller_with_the_field_or_the_one_named() -> None:
    both = controller_settings({"horizon": "12"}, ("koopman", "bicycle"))
    assert both["koopman"].horizon == both["bicycle"].horizon == 12
    only = controller_settings({"bicycle.horizon": "9", "alpha": "1.6"}, ("koopman", "koopman-linear", "bicycle"))
    assert only["bicycle"].horizon == 9 and only["koopman"].horizon == LMPCSettings().horizon
    assert only["koopman"].alpha == only["koopman-linear"].alpha == 1.6 and isinstance(only["bicycle"], NMPCSettings)
    with pytest.raises(ConfigError, match=r"unknown key 'alpha'; valid keys: .*horizon"):
        controller_settings({"alpha": "1.6"}, ("bicycle",))
    with pytest.raises(ConfigError, match="unknown controller 'pid'"):
        controller_settings({}, ("pid",))


def test_the_package_namespace_resolves_every_name_from_its_home_on_first_use() -> None:
    for name in testbed.__all__:
        value = getattr(testbed, name)
        if name != "__version__":
            assert value is getattr(importlib.import_module(testbed._HOMES[name]), name), name
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        _ = testbed.nothing
    loaded = subprocess.run(
        [sys.executable, "-c", "import sys, testbed.driving.campaign; print(' '.join(sorted(sys.modules)))"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert "sympy" not in loaded and "osqp" not in loaded and "rerun" not in loaded, "a worker loads what it uses"
