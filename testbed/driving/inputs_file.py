"""An inputs file (``testbed simulate --inputs``, the ``replay`` maneuver): a CSV of t, the drive input (``tau``
for a throttle car, ``speed_cmd`` for a speed-commanded one: ``VehicleSpec.drive_input``) and delta_cmd."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from testbed.car.spec import DRIVE_INPUTS
from testbed.errors import InputError, first_line


def read_inputs(path: Path) -> pd.DataFrame:
    """The validated inputs table of ``path``: t, delta_cmd and one drive column, ``tau`` or ``speed_cmd``.

    Raises:
        InputError: missing or unreadable file, missing column, non-numeric or non-finite value, non-increasing t.
    """
    try:
        frame = pd.read_csv(path)
    except FileNotFoundError:
        raise InputError(f"inputs file {path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"inputs file {path}: a directory, not a CSV file") from None
    except OSError as error:
        raise InputError(f"inputs file {path}: cannot read it ({error.strerror or first_line(error)})") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as error:
        raise InputError(f"inputs file {path}: not a CSV table ({first_line(error)})") from None
    drives = [c for c in DRIVE_INPUTS.values() if c in frame.columns]
    if len(drives) > 1:
        raise InputError(f"inputs file {path}: columns 'tau' and 'speed_cmd': give one drive input, not both")
    for column in ("t", drives[0] if drives else "tau", "delta_cmd"):
        if column not in frame.columns:
            raise InputError(
                f"inputs file {path}: column {column!r}: missing (expected t, tau or speed_cmd, delta_cmd)"
            )
        values = pd.to_numeric(frame[column], errors="coerce").to_numpy(dtype=float)
        if not np.isfinite(values).all():
            row = int(np.argmax(~np.isfinite(values)))
            raise InputError(f"inputs file {path}: column {column!r}: non-numeric or non-finite value at row {row}")
        frame[column] = values
    if len(frame) < 1:
        raise InputError(f"inputs file {path}: no rows")
    if not (np.diff(frame["t"].to_numpy()) > 0).all() or frame["t"].iloc[0] < 0:
        raise InputError(f"inputs file {path}: column 't': must start at >= 0 and increase strictly")
    return frame


def drive_column(frame: pd.DataFrame) -> str:
    """The drive column of a table ``read_inputs`` gave: ``tau`` or ``speed_cmd``."""
    return "speed_cmd" if "speed_cmd" in frame.columns else "tau"
