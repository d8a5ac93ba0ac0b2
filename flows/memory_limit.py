"""The memory limit of a run: refuse a scene that will not fit before anything is started."""

from __future__ import annotations

import argparse
import os

from flows.config import apply_overrides, build, load_toml
from ivmp_core.photogrammetry.network_size import check_network_memory
from ivmp_core.simulation.scene import SceneParams


def machine_memory_mb() -> float:
    """Physical memory of this machine, MB (the default limit)."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e6


def check_demo_memory(args: argparse.Namespace) -> None:
    """InputError (one line, the predicted size) when `ivmp demo`'s scene exceeds the limit:
    `--set memory_limit_mb=M`, else the machine's memory. Reads only the scene and the limit,
    so that it runs before the server and the pipeline start."""
    scene_data = load_toml(args.scene) if args.scene else {}
    wanted = [
        s
        for s in args.set
        if s.split("=", 1)[0].strip().split(".")[0] in ("scene", "memory_limit_mb")
    ]
    data = apply_overrides({"scene": scene_data}, wanted)
    scene = build(SceneParams, data["scene"], str(args.scene or "default scene"))
    limit = data.get("memory_limit_mb")
    limit_mb = float(limit) if isinstance(limit, int | float) and limit > 0 else machine_memory_mb()
    check_network_memory(scene.targets.count, limit_mb, f"scene {args.scene or 'default'}")
