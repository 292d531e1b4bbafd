"""The layers of ``cam4docc/__init__.py``: a module imports only its own layer and lower ones
(a command's module, listed in ``cli.COMMANDS``, is the top layer wherever it lives)."""

import ast
from pathlib import Path

from cam4docc.cli import COMMANDS

PACKAGE = Path(__file__).resolve().parent.parent / "cam4docc"
LAYERS = [
    ["errors", "tasks", "occ3d", "versions", "arguments", "geometry", "config", "io"],
    ["sources", "synthetic"], ["builder"], ["data"], ["models"], ["instances"], ["metrics"], ["engine"], ["viz"],
    ["zoo", "demo", "cli", "__init__"],
]
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}
TOP = len(LAYERS) - 1


def imported_packages(path: Path) -> list[tuple[int, str]]:
    """(line, top-level cam4docc package) of every cam4docc import in ``path``, function-level ones too."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("cam4docc."):
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [alias.name for alias in node.names if alias.name.startswith("cam4docc.")]
        found += [(node.lineno, name.split(".")[1]) for name in names]
    return found


def test_every_package_has_a_layer():
    names = {path.stem if path.is_file() else path.name for path in PACKAGE.iterdir()
             if path.suffix == ".py" or (path / "__init__.py").is_file()}
    assert names - set(LAYER) == set()


def test_no_module_imports_a_higher_layer():
    commands = {module for module, _ in COMMANDS.values()}
    wrong = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        own = TOP if ".".join(parts) in commands else LAYER[parts[1]]
        wrong += [f"{path.name}:{line} imports cam4docc.{name}" for line, name in imported_packages(path)
                  if LAYER[name] > own]
    assert wrong == []
