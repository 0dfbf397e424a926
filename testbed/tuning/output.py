"""What a search writes: the chosen settings as a controller settings file, the study's record beside it as JSON,
and, when the search turned the profile's estimator off, that profile as a realism TOML file.

``SETTINGS.toml`` (``testbed.control.registry.write_settings_file``: every field, read back equal by
``load_settings_file`` and by ``--controller-settings``), ``SETTINGS.json`` (``TuningResult.record``) and, only when
the chosen estimator is not the profile's, ``SETTINGS.realism.toml`` (``--realism`` reads it).
"""

from __future__ import annotations

import json
from pathlib import Path

from testbed.config import toml_text
from testbed.control.registry import write_settings_file
from testbed.files import write_text_atomic
from testbed.realism.profile import RealismProfile
from testbed.tuning.search import TuningResult


def outputs_of(out: str | Path) -> dict[str, Path]:
    """The files a search with ``--out`` ``out`` writes: ``settings``, ``record``, ``realism`` (the last only when
    the estimator changed)."""
    out = Path(out)
    return {
        "settings": out,
        "record": out.with_name(f"{out.stem}.json"),
        "realism": out.with_name(f"{out.stem}.realism.toml"),
    }


def write_tuning(result: TuningResult, out: str | Path, given: RealismProfile) -> dict[str, str]:
    """Write ``result``'s files (module docstring) for a search under profile ``given``; their paths by name. The
    record is written last."""
    paths = outputs_of(out)
    controller = result.record["controller"]
    write_settings_file(paths["settings"], {controller: result.settings})
    written = {"settings": str(paths["settings"])}
    if result.realism != given:
        write_text_atomic(paths["realism"], toml_text(result.realism.to_dict()))
        written["realism"] = str(paths["realism"])
    else:
        paths["realism"].unlink(missing_ok=True)
    record = {**result.record, "outputs": {**written, "record": str(paths["record"])}}
    write_text_atomic(paths["record"], json.dumps(record, indent=1))
    return {**written, "record": str(paths["record"])}
