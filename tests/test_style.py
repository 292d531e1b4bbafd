"""House style the code is held to: no package function over 80 lines, and ruff finds nothing."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "cam4docc"
MAX_LINES = 80


def long_functions(max_lines: int = MAX_LINES) -> list[str]:
    """``file:line name (N lines)`` of every function (methods and nested ones too) over ``max_lines``."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > max_lines:
                    found.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {node.name} ({lines} lines)")
    return found


def test_no_function_is_over_80_lines():
    assert long_functions() == []


def test_ruff_finds_nothing():
    """The linter of .ci/run (pyproject's [tool.ruff]: line length 120, E F W I B)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "ruff", "check", "--output-format", "concise", "."],
                          cwd=PACKAGE.parent, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-1000:]
