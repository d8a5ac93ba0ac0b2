"""Running `ivmp` in a subprocess from the project root, and what the flows tests share."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]


def ivmp(
    *args: str, env: dict[str, str] | None = None, timeout: float = 300
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "flows.cli", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def two_plane_points(path: Path, gap_mm: float = 0.5, n: int = 200, seed: int = 1) -> Path:
    """Points strictly between z=0 and z=gap, plus three on each plane: minimum zone = gap."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 1000, size=(n, 2))
    z = rng.uniform(0.05, gap_mm - 0.05, size=n)
    lower = np.array([[0, 0, 0], [1000, 0, 0], [500, 1000, 0]], float)
    upper = np.array([[0, 1000, gap_mm], [1000, 1000, gap_mm], [500, 0, gap_mm]], float)
    pts = np.vstack([np.column_stack([xy, z]), lower, upper])
    pd.DataFrame(pts, columns=["x", "y", "z"]).assign(id=[f"T{i}" for i in range(len(pts))]).to_csv(
        path, index=False
    )
    return path


def _run(env: dict[str, str], *args: str) -> dict[str, object]:
    out = ivmp(*args, "--json", env=env)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _record(env: dict[str, str], run_id: str) -> dict:
    return json.loads((Path(env["IVMP_STORE"]) / "runs" / run_id / "run.json").read_text())
