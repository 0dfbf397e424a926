"""The project's own contract types for ``lint-imports`` (tools/layout_contracts.py) on a planted package: each one
keeps a package that follows its rule and breaks on each way of breaking it."""

from __future__ import annotations

from pathlib import Path

import grimp
import pytest

from tools.layout_contracts import ModuleFilesContract, PrivateImportsContract

CLEAN = {
    "__init__.py": '"""A planted package."""\n',
    "base.py": "_HIDDEN = 1\nSHOWN = 2\n\n\ndef __getattr__(name):\n    raise AttributeError(name)\n",
    "user.py": "from planted.base import SHOWN, __getattr__\nfrom planted import base\n",
    "inner/__init__.py": '"""Inner."""\n',
    "inner/_impl.py": "def _helper():\n    return 1\n",
}


def _plant(root: Path, files: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> grimp.ImportGraph:
    """Write ``files`` as the package ``planted`` under ``root``, put it on ``sys.path``; its import graph."""
    for name, text in files.items():
        (root / "planted" / name).parent.mkdir(parents=True, exist_ok=True)
        (root / "planted" / name).write_text(text)
    monkeypatch.syspath_prepend(str(root))
    return grimp.build_graph("planted", cache_dir=None)


def _check(contract: type, graph: grimp.ImportGraph, **options: str):
    return contract("planted rule", {"root_packages": ["planted"]}, options).check(graph, verbose=False)


def test_private_imports_keeps_public_names_dunders_and_a_modules_own_private_names(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    files = dict(CLEAN, **{"base.py": CLEAN["base.py"] + "from planted.base import _HIDDEN as _AGAIN\n"})
    assert _check(PrivateImportsContract, _plant(tmp_path, files, monkeypatch)).kept


@pytest.mark.parametrize(
    ("module", "line", "found"),
    [
        ("user.py", "from planted.base import SHOWN, _HIDDEN\n", ("planted.user", 1, "planted.base", "_HIDDEN")),
        ("user.py", "from .base import _HIDDEN\n", ("planted.user", 1, "planted.base", "_HIDDEN")),
        ("user.py", "from planted.inner import _impl\n", ("planted.user", 1, "planted.inner", "_impl")),
        # a package's __init__ importing from its own module is an import across modules too
        ("inner/__init__.py", "from ._impl import _helper\n", ("planted.inner", 1, "planted.inner._impl", "_helper")),
        (
            "inner/_impl.py",
            "from .. import base\nfrom ..base import (\n    SHOWN,\n    _HIDDEN,\n)\n",
            ("planted.inner._impl", 2, "planted.base", "_HIDDEN"),
        ),
    ],
)
def test_private_imports_breaks_on_a_private_name_from_another_module(
    module: str, line: str, found: tuple, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    check = _check(PrivateImportsContract, _plant(tmp_path, dict(CLEAN, **{module: line}), monkeypatch))
    assert not check.kept
    assert check.metadata["private_imports"] == [found]


def test_module_files_breaks_on_a_long_module_and_on_a_folder_the_graph_cannot_see(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    files = dict(CLEAN, **{"long.py": "x = 1\n" * 451, "exact.py": "x = 1\n" * 450, "loose/orphan.py": "x = 1\n"})
    check = _check(ModuleFilesContract, _plant(tmp_path, files, monkeypatch), max_lines="450")
    assert not check.kept
    assert check.metadata["long"] == [("planted.long", 451)]
    assert [module for module, _ in check.metadata["outside"]] == ["planted.loose.orphan"]
    (tmp_path / "planted" / "long.py").write_text("x = 1\n" * 450)
    (tmp_path / "planted" / "loose" / "__init__.py").write_text("")
    assert _check(ModuleFilesContract, grimp.build_graph("planted", cache_dir=None), max_lines="450").kept
