"""The two layout rules of docs/design.md that import-linter has no contract type for, as contract types that
``lint-imports`` loads from ``[tool.importlinter] contract_types`` in pyproject.toml (the project root is on its
``sys.path``):

- ``private_imports``: no module imports a private name (one underscore, not a dunder) from another module:
  ``from testbed.x import _helper`` or ``from testbed.x import _module`` in ``testbed.y``.
- ``module_files``: every ``.py`` file under the root package is a module of the import graph (its folder has an
  ``__init__.py``, so the other contracts see it) and has at most ``max_lines`` lines.

Both read the source files themselves: the import graph knows which modules import which, not the names they import
nor how long a module is."""

from __future__ import annotations

import ast
import importlib.util
from collections.abc import Iterator
from pathlib import Path

from importlinter import Contract, ContractCheck, fields, output


def package_files(package: str) -> dict[str, Path]:
    """Every ``.py`` file under the top-level package ``package``, by the module name it would be imported as
    (``pkg.sub`` for ``pkg/sub/__init__.py``), found without importing the package.

    Raises:
        ValueError: ``package`` is not an importable top-level package.
    """
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise ValueError(f"{package!r} is not an importable package; run lint-imports from the project root")
    files = {}
    for location in spec.submodule_search_locations:
        root = Path(location)
        for file in sorted(root.rglob("*.py")):
            parts = (package, *file.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            files[".".join(parts)] = file
    return files


def _imported_from(module: str, file: Path, node: ast.ImportFrom) -> str:
    """The absolute name of the module ``node`` (in ``module``, read from ``file``) imports from."""
    if not node.level:
        return node.module or ""
    base = module.split(".")
    if file.name != "__init__.py":
        base = base[:-1]
    base = base[: len(base) - node.level + 1]
    return ".".join([*base, *([node.module] if node.module else [])])


def private_imports(module: str, file: Path) -> Iterator[tuple[int, str, str]]:
    """``(line, imported module, name)`` for each private name ``module`` (read from ``file``) imports from another
    module of its own top-level package."""
    package = module.split(".")[0]
    for node in ast.walk(ast.parse(file.read_text(), filename=str(file))):
        if not isinstance(node, ast.ImportFrom):
            continue
        target = _imported_from(module, file, node)
        if target == module or target.split(".")[0] != package:
            continue
        for alias in node.names:
            if alias.name.startswith("_") and not alias.name.startswith("__"):
                yield node.lineno, target, alias.name


class PrivateImportsContract(Contract):
    """No module of the root packages imports a private name from another module (``from a import _b``)."""

    type_name = "private_imports"

    def check(self, graph, verbose: bool) -> ContractCheck:
        found = []
        for package in self.session_options["root_packages"]:
            for module, file in package_files(package).items():
                found += [(module, *hit) for hit in private_imports(module, file)]
        return ContractCheck(kept=not found, metadata={"private_imports": found})

    def render_broken_contract(self, check: ContractCheck) -> None:
        for module, line, target, name in check.metadata["private_imports"]:
            output.print_error(f"{module} (l.{line}) imports the private {name} from {target}", bold=False)
        output.new_line()
        output.print("Make the name public where other modules need it, or keep its use inside its module.")
        output.new_line()


class ModuleFilesContract(Contract):
    """Every ``.py`` file under the root packages is in the import graph and at most ``max_lines`` lines long."""

    type_name = "module_files"

    max_lines = fields.IntegerField(minimum=1)

    def check(self, graph, verbose: bool) -> ContractCheck:
        outside, long = [], []
        for package in self.session_options["root_packages"]:
            for module, file in package_files(package).items():
                if module not in graph.modules:
                    outside.append((module, str(file)))
                lines = file.read_text().count("\n")
                if lines > self.max_lines:
                    long.append((module, lines))
        return ContractCheck(kept=not (outside or long), metadata={"outside": outside, "long": long})

    def render_broken_contract(self, check: ContractCheck) -> None:
        for module, lines in check.metadata["long"]:
            output.print_error(
                f"{module} has {lines} lines, more than {self.max_lines}: make it two modules", bold=False
            )
        for module, file in check.metadata["outside"]:
            output.print_error(
                f"{module} ({file}) is not in the import graph: give its folder an __init__.py", bold=False
            )
