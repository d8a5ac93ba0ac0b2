"""The layers import one way: flows -> tasks -> {devices, ivmp_core}, devices -> ivmp_core.

Read from the source (ast), so a lazy import inside a function counts as much as one at the top:
a lower layer that reaches up, even only at run time, is what makes a core untestable alone.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# What each package may not import (its own upper layers, and Prefect below the flows/tasks).
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "ivmp_core": ("devices", "tasks", "flows", "prefect", "prefect_dask"),
    "devices": ("tasks", "flows", "prefect", "prefect_dask"),
    "tasks": ("flows",),
}


def imported_roots(path: Path) -> set[tuple[str, int]]:
    """Top-level package names a module imports (anywhere in it), with the line of each."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: set[tuple[str, int]] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {(alias.name.split(".")[0], node.lineno) for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add((node.module.split(".")[0], node.lineno))
    return found


def layer_violations(package: str) -> list[str]:
    forbidden = FORBIDDEN[package]
    problems = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name, line in sorted(imported_roots(path)):
            if name in forbidden:
                problems.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    return problems


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_lower_layer_imports_an_upper_one(package: str) -> None:
    assert layer_violations(package) == []


def test_the_checker_sees_a_violation(tmp_path: Path) -> None:
    """The rule can fail: a module that imports upwards inside a function is caught."""
    module = tmp_path / "core_module.py"
    module.write_text("def f():\n    from flows.cli import main\n    import prefect\n")
    assert imported_roots(module) == {("flows", 2), ("prefect", 3)}
