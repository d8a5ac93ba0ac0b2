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


def stage_modules() -> set[str]:
    """The stage modules: every module of the `tasks.stages` package (one per pipeline stage)."""
    return {
        f"tasks.stages.{path.stem}"
        for path in (ROOT / "tasks" / "stages").glob("*.py")
        if path.stem != "__init__"
    }


def imported_modules(path: Path) -> set[tuple[str, int]]:
    """Dotted names a module imports (anywhere in it): `from a.b import c` gives a.b and a.b.c."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: set[tuple[str, int]] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {(alias.name, node.lineno) for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add((node.module, node.lineno))
            found |= {(f"{node.module}.{alias.name}", node.lineno) for alias in node.names}
    return found


def stage_borrowings(stages: set[str]) -> list[str]:
    problems = []
    for stage in sorted(stages):
        path = ROOT / Path(*stage.split(".")).with_suffix(".py")
        for name, line in sorted(imported_modules(path)):
            if name in stages - {stage}:
                problems.append(f"{path.relative_to(ROOT)}:{line} imports stage module {name}")
    return problems


def test_a_stage_module_imports_no_other_stage_module() -> None:
    """A stage depends on shared infrastructure only (what it reads of another stage's output
    comes from `tasks.storage.stage_outputs`)."""
    stages = stage_modules()
    assert {"tasks.stages.adjust", "tasks.stages.calibrate", "tasks.stages.flatness"} <= stages
    assert stage_borrowings(stages) == []


def test_the_stage_checker_sees_a_borrowing(tmp_path: Path) -> None:
    """The rule can fail: a stage module that borrows from another (lazily too) is caught."""
    stages = tmp_path / "tasks" / "stages"
    stages.mkdir(parents=True)
    (stages / "one.py").write_text("def f():\n    from tasks.stages import two\n")
    (stages / "two.py").write_text("import tasks.stages.one\n")
    global ROOT
    real, ROOT = ROOT, tmp_path
    try:
        found = stage_borrowings(stage_modules())
    finally:
        ROOT = real
    assert found == [
        "tasks/stages/one.py:2 imports stage module tasks.stages.two",
        "tasks/stages/two.py:1 imports stage module tasks.stages.one",
    ]


# The tasks/ modules that may import Prefect: the one module that wraps the stages as Prefect
# tasks, and the fan-out of per-item work onto the flow's task runner (lazily, in a flow only).
PREFECT_IN_TASKS = {"tasks.prefect_tasks", "tasks.parallel.fan_out"}


def test_only_the_wrapper_imports_prefect_in_tasks() -> None:
    importing = {
        ".".join(path.relative_to(ROOT).with_suffix("").parts)
        for path in (ROOT / "tasks").rglob("*.py")
        if any(name in ("prefect", "prefect_dask") for name, _ in imported_roots(path))
    }
    assert importing <= PREFECT_IN_TASKS
    assert not importing & stage_modules()


def test_importing_every_stage_module_does_not_load_prefect() -> None:
    """Stage modules are Prefect-free all the way down (a config, a compute-pool worker or a test
    importing them never starts Prefect)."""
    import subprocess
    import sys

    code = (
        "import importlib, sys\n"
        f"for m in {sorted(stage_modules())!r}: importlib.import_module(m)\n"
        "print('prefect' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "False"


# -- the CLI's verbs: imported by the parser only ------------------------------------------------
# A verb module (flows/cli/<verb>.py) parses and prints; what it calls lives in library modules
# named for what they do. Library code (flows outside flows/cli, tasks, devices, ivmp_core) never
# imports the CLI, and a verb imports no other verb: only the shared arguments and output.
CLI_SHARED = {"flows.cli.arguments", "flows.cli.output"}


def cli_import_violations(root: Path) -> list[str]:
    cli = root / "flows" / "cli"
    problems: list[tuple[str, int, str]] = []
    for package in ("flows", "tasks", "devices", "ivmp_core"):
        for path in sorted((root / package).rglob("*.py")):
            in_cli = cli in path.parents
            if path.parent == cli and path.stem in ("__init__", "__main__"):
                continue  # the parser and dispatcher, and `python -m flows.cli`
            for name, line in sorted(imported_modules(path)):
                if name != "flows.cli" and not name.startswith("flows.cli."):
                    continue
                if in_cli and (name in CLI_SHARED or name.rpartition(".")[0] in CLI_SHARED):
                    continue  # the shared output or arguments, or a name imported from them
                who = "a verb module" if in_cli else "library code"
                problems.append((str(path.relative_to(root)), line, f"{who} imports {name}"))
    return [f"{file}:{line}: {what}" for file, line, what in sorted(problems)]


def test_no_library_code_or_other_verb_imports_a_verb_module() -> None:
    assert cli_import_violations(ROOT) == []
    verbs = {p.stem for p in (ROOT / "flows" / "cli").glob("*.py")} - {
        "__init__",
        "__main__",
        "arguments",
        "output",
    }
    assert {"demo", "flatness", "rerun", "network", "server"} <= verbs  # the rule sees the verbs


def test_the_verb_checker_sees_a_violation(tmp_path: Path) -> None:
    """The rule can fail: library code that imports a verb (even inside a function), and a verb
    that imports another verb or the parser, are caught; the shared output is allowed."""
    (tmp_path / "flows" / "cli").mkdir(parents=True)
    for package in ("tasks", "devices", "ivmp_core"):
        (tmp_path / package).mkdir()
    (tmp_path / "flows" / "rerun.py").write_text("def f():\n    from flows.cli.demo import run\n")
    (tmp_path / "flows" / "cli" / "demo.py").write_text(
        "from flows.cli.output import print_json\nfrom flows.cli import rerun\n"
        "from flows import cli\n"
    )
    (tmp_path / "flows" / "cli" / "__init__.py").write_text("from flows.cli import demo\n")
    (tmp_path / "tasks" / "stage.py").write_text("import flows.cli.output\n")
    assert cli_import_violations(tmp_path) == [
        "flows/cli/demo.py:2: a verb module imports flows.cli",
        "flows/cli/demo.py:2: a verb module imports flows.cli.rerun",
        "flows/cli/demo.py:3: a verb module imports flows.cli",
        "flows/rerun.py:2: library code imports flows.cli.demo",
        "flows/rerun.py:2: library code imports flows.cli.demo.run",
        "tasks/stage.py:1: library code imports flows.cli.output",
    ]
