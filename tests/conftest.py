"""Shared fixtures: a real Prefect server for the test session, and paths to shared data."""

from __future__ import annotations

import importlib.util
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """Start a real local Prefect server (SQLite, 127.0.0.1) via `ivmp server start`.

    Yields the environment that CLI subprocesses need to use it and a fresh store.
    """
    home = tmp_path_factory.mktemp("ivmp-home")
    env = {**os.environ, "IVMP_HOME": str(home), "IVMP_PREFECT_PORT": str(_free_port())}
    env.pop("PREFECT_API_URL", None)
    cli = [sys.executable, "-m", "flows.cli"]
    out = subprocess.run(
        [*cli, "server", "start"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=180
    )
    assert out.returncode == 0, out.stderr
    try:
        yield env
    finally:
        subprocess.run([*cli, "server", "stop"], env=env, cwd=ROOT, capture_output=True, timeout=60)


def shared_data(*parts: str) -> Path:
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared data {path} not present (see ../shared/data/README.md)")
    return path


def bench_module(name: str) -> ModuleType:
    """A bench script as a module, loaded by its file (bench/ is not put on sys.path: its
    scripts' names, coverage.py among them, would shadow packages for the rest of the session)."""
    path = ROOT / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
