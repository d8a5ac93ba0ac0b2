"""Benchmark: renderer time and memory per image, and the planned route against naive orders.

Renders the default plan's images (default scene, 48 images) at the paper's full 6576 x 4384
resolution on ONE core (OpenCV threads = 1) and reports CPU seconds per image (process time,
robust to other load on the machine), wall seconds, and the peak of numpy/OpenCV array memory
during one render (tracemalloc). Baselines: the 1 s per image target; one float32 full frame
(115 MB) for memory; for the route, the AGV travel of the order in which stations are
generated and of the paper's two-pass order (a horizontal-attitude pass along the antenna,
then a vertical-attitude pass back).

    .venv/bin/python bench/render.py [--images N] [--profile full|half|quick]
"""

from __future__ import annotations

import argparse
import statistics
import time
import tracemalloc

import cv2
import numpy as np
import pandas as pd

from ivmp_core.geometry.camera_model import default_rig
from ivmp_core.geometry.kinematics import PlatformMount, invert, world_from_rig
from ivmp_core.planning.path_plan import PlanParams, plan_stations, planned_pose, route_length_mm
from ivmp_core.simulation.imaging import RenderParams
from ivmp_core.simulation.render import render_view
from ivmp_core.simulation.scene import SceneParams, build_scene


def _row(name: str, ours: float, base: float, unit: str, base_name: str) -> str:
    ratio = ours / base if base else float("nan")
    return f"| {name:<38} | {ours:>10.3f} {unit:<4} | {base:>10.3f} {unit:<4} | {ratio:>6.2f} | {base_name} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=48)
    ap.add_argument("--profile", choices=["full", "half", "quick"], default="full")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    scene = build_scene(SceneParams())
    plan_rig = default_rig()
    t0 = time.process_time()
    plan = plan_stations(scene, plan_rig, PlanParams())
    plan_s = time.process_time() - t0
    rig = default_rig(args.profile)
    mount = PlatformMount()
    params = RenderParams()
    jobs = [(row, cam) for row in plan.stations.itertuples() for cam in ("main", "assistant")]
    jobs = jobs[: args.images]

    warm = jobs[0][0]
    warm_pose = world_from_rig(
        warm.agv_x_mm, warm.agv_y_mm, 0.0, warm.lift_mm, warm.yaw_deg, 0.0, 0.0, mount
    )
    render_view(scene, rig.main, invert(warm_pose), params, seed=0)  # imports, tables, page faults
    cpu, wall, targets = [], [], []
    for k, (row, cam) in enumerate(jobs):
        pose = planned_pose(row._asdict(), mount)
        cam_from_world = rig.cam_from_rig(cam) @ invert(pose)
        c0, w0 = time.process_time(), time.perf_counter()
        res = render_view(scene, rig.intrinsics(cam), cam_from_world, params, seed=k)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
        targets.append(len(res.truth))

    row, cam = jobs[0]
    pose = planned_pose(row._asdict(), mount)
    tracemalloc.start()
    res = render_view(scene, rig.main, rig.cam_from_rig(cam) @ invert(pose), params, seed=0)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    frame_mb = rig.main.width_px * rig.main.height_px * 4 / 1e6

    st = plan.stations
    start = np.array([st["agv_x_mm"].min(), st["agv_y_mm"].iloc[0]])
    horiz = st[st["attitude"] == "horizontal"].sort_values("agv_x_mm", kind="stable")
    vert = st[st["attitude"] == "vertical"].sort_values("agv_x_mm", ascending=False, kind="stable")
    two_pass = pd.concat([horiz, vert])
    two_pass_mm = route_length_mm(two_pass, start)

    w, h = rig.main.width_px, rig.main.height_px
    print(
        f"renderer: {len(jobs)} images of {w} x {h} px, default scene ({len(scene.target_id)} targets), "
        f"1 OpenCV thread; plan: {len(st)} stations, {len(plan.images)} images, {plan_s:.2f} s CPU"
    )
    print(f"targets drawn per image: mean {statistics.mean(targets):.0f}, max {max(targets)}")
    print(
        "| metric                                 |       ours      |    baseline     |  ratio | baseline |"
    )
    print(
        "|----------------------------------------|-----------------|-----------------|--------|----------|"
    )
    print(_row("render CPU time per image, mean", statistics.mean(cpu), 1.0, "s", "1 s target"))
    print(_row("render CPU time per image, median", statistics.median(cpu), 1.0, "s", "1 s target"))
    print(_row("render CPU time per image, max", max(cpu), 1.0, "s", "1 s target"))
    print(_row("render wall time per image, mean", statistics.mean(wall), 1.0, "s", "1 s target"))
    print(
        _row("peak array memory during one render", peak / 1e6, frame_mb, "MB", "one float32 frame")
    )
    print(_row("output image", res.image.nbytes / 1e6, frame_mb, "MB", "one float32 frame"))
    print(
        _row(
            "AGV route, planned (NN + 2-opt)",
            plan.route_length_mm / 1000,
            plan.naive_route_length_mm / 1000,
            "m",
            "generation order",
        )
    )
    print(
        _row(
            "AGV route, planned (NN + 2-opt)",
            plan.route_length_mm / 1000,
            two_pass_mm / 1000,
            "m",
            "paper two-pass",
        )
    )


if __name__ == "__main__":
    main()
