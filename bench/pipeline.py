"""Pipeline wall time per stage, threads vs processes, and the calibration against the truth rig.

    .venv/bin/python bench/pipeline.py [--quick] [--scene FILE] [--seed N] [--store DIR]

Runs one simulated inspection (`ivmp demo`'s config) on the thread runner (with its compute
pool; the calibration starts beside the acquisition, so its wall time overlaps it), then the
stages from `calibrate` to `report` again (recomputed, plan and acquire reused) on Prefect's process pool,
and prints each stage's wall time for both with the ratio threads / processes. For the extract
stage it also times a plain `concurrent.futures` process pool over the same images (the
alternative to Prefect's runner: no per-task engine overhead, same spawn cost) and checks that
all three give bit-identical observations. Last, the calibrate stage's rig against the
simulator's true cameras (this bench may read the truth; no stage does).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DOWNSTREAM = ("calibrate", "extract", "reconstruct", "adjust", "flatness", "report")


def _run(store: Any, config: Any, runner: str, reuse: dict, refresh: tuple[str, ...]) -> dict:
    from flows.pipeline_flow import run_flow
    from flows.task_runners import make_task_runner

    run_id = store.new_run_id()
    flow = run_flow.with_options(task_runner=make_task_runner(runner))
    t0 = time.perf_counter()
    record = flow(
        str(store.root), run_id, "inspection", config, {"quiet": True}, reuse=reuse,
        refresh=refresh, quiet=True,
    )  # fmt: skip
    record["wall_s"] = time.perf_counter() - t0
    return record


def _extract_one(item: tuple[str, str], params: Any) -> pd.DataFrame:
    from tasks.stages.extract import extract_file

    targets, _, _, _ = extract_file(item[0], params)
    return targets.assign(image_id=item[1])


def _plain_pool(acquire_dir: Path, params: Any) -> tuple[float, pd.DataFrame]:
    import multiprocessing as mp

    from tasks.storage.schemas import OBSERVATIONS

    images = pd.read_parquet(acquire_dir / "images.parquet")
    items = [
        (str(acquire_dir / p), i) for p, i in zip(images["path"], images["image_id"], strict=True)
    ]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(len(os.sched_getaffinity(0)), mp.get_context("spawn")) as pool:
        tables = list(pool.map(_extract_one, items, [params] * len(items)))
    obs = pd.concat([t for t in tables if len(t)], ignore_index=True)[OBSERVATIONS.column_names]
    return time.perf_counter() - t0, obs


def _calibration_errors(rig_json: Path, truth: Any) -> list[tuple[str, float, float]]:

    cal = json.loads(rig_json.read_text())
    rows = []
    for cam in ("main", "assistant"):
        t, c = truth.intrinsics(cam), cal[cam]
        for name, true in (("fx", t.fx_px), ("fy", t.fy_px), ("cx", t.cx_px), ("cy", t.cy_px)):
            rows.append((f"{cam} {name} px", c[name] - true, c["std"][name]))
        for k, name in enumerate(("k1", "k2", "p1", "p2", "k3")):
            rows.append((f"{cam} {name}", c["dist"][k] - t.dist[k], c["std"][name]))
    x = cal["assistant_from_main"]
    dt = np.asarray(x["t_mm"]) - np.asarray(truth.t_mm)
    for k, axis in enumerate("xyz"):
        rows.append((f"t{axis} mm", float(dt[k]), x["t_mm_std"][k]))
    base = float(np.linalg.norm(x["t_mm"]) - np.linalg.norm(truth.t_mm))
    rows.append(("baseline mm", base, cal["baseline_mm_std"]))
    # Not cv2.Rodrigues: it returns 0 for rotations below 1e-5 rad (2 arcsec), i.e. here.
    dr = Rotation.from_matrix(np.asarray(x["R"]) @ np.asarray(truth.R).T).as_rotvec()
    sigma = float(np.linalg.norm(x["rotation_vector_std_deg"]))
    rows.append(("rotation deg", float(np.degrees(np.linalg.norm(dr))), sigma))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scene")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--store", help="stage store (default: a temporary one)")
    args = ap.parse_args()
    store_dir = Path(args.store or tempfile.mkdtemp(prefix="ivmp-bench-"))
    os.environ["IVMP_STORE"] = str(store_dir)

    from flows.demo_config import demo_config

    config = demo_config(
        argparse.Namespace(scene=args.scene, seed=args.seed, quick=args.quick, set=[])
    )
    from flows.server import use_server

    use_server(progress=False)
    from tasks.storage.schemas import OBSERVATIONS
    from tasks.storage.store import Store

    store = Store(store_dir)
    threads = _run(store, config, "threads", {}, ())
    # The processes run recomputes the same keys (the threads stages are moved aside): keep
    # the threads observations now.
    threads_obs = pq.read_table(
        Path(store.ref_from_run(threads, "extract").dir) / "observations.parquet"
    ).to_pandas()
    upstream = {n: store.ref_from_run(threads, n) for n in ("plan", "acquire")}
    procs = _run(store, config, "processes", upstream, DOWNSTREAM)

    print(f"{'stage':<12} {'threads s':>10} {'processes s':>12} {'ratio':>7}")
    for name in threads["stages"]:
        a = threads["stages"][name]["seconds"]
        b = procs["stages"][name]["seconds"]
        tag = "" if name in DOWNSTREAM else "  (reused by the processes run)"
        ratio = f"{a / b:7.2f}" if name in DOWNSTREAM and b > 0 else "      -"
        print(f"{name:<12} {a:10.2f} {b:12.2f} {ratio}{tag}")
    sums = [sum(r["stages"][n]["seconds"] for n in DOWNSTREAM) for r in (threads, procs)]
    print(f"{'calibrate..report':<12} {sums[0]:10.2f} {sums[1]:12.2f} {sums[0] / sums[1]:7.2f}")
    print(f"whole run (threads, incl. plan+acquire): {threads['wall_s']:.1f} s wall")
    st = threads["stages"]
    after = sum(st[n]["seconds"] for n in DOWNSTREAM if n != "calibrate")
    print(
        f"threads run: calibrate ran beside the acquisition ({st['calibrate']['seconds']:.1f} s "
        f"within acquire's {st['acquire']['seconds']:.1f} s); extract..report after it: "
        f"{after:.1f} s"
    )

    ext = [Path(store.ref_from_run(r, "extract").dir) for r in (threads, procs)]
    status = pd.read_parquet(ext[0] / "extraction_status.parquet")
    acquire_dir = Path(upstream["acquire"].dir)
    plain_s, plain_obs = _plain_pool(acquire_dir, config.extract)
    obs = [threads_obs, pq.read_table(ext[1] / "observations.parquet").to_pandas()]
    print(
        f"\nextract, {len(status)} images, {status['cpu_seconds'].sum():.1f} s summed per-image "
        f"CPU: threads {threads['stages']['extract']['seconds']:.1f} s, Prefect processes "
        f"{procs['stages']['extract']['seconds']:.1f} s, plain process pool {plain_s:.1f} s"
    )
    # Through the table schema, as the stage writes it, so only values are compared.
    plain = OBSERVATIONS.to_arrow(plain_obs).to_pandas()
    same = all(
        o[OBSERVATIONS.column_names].equals(plain) for o in (obs[0].astype(plain.dtypes), obs[1])
    )
    print(f"observations bit-identical across the three runners: {same}")

    cal = Path(store.ref_from_run(threads, "calibrate").dir)
    views = pd.read_parquet(cal / "calibration_views.parquet")
    rms = json.loads((cal / "rig.json").read_text())["rms_px"]
    print(
        f"\ncalibration: {int(views['used'].sum())}/{len(views)} plate views used, rms {rms:.4f} px"
    )
    print(f"{'parameter':<18} {'error':>12} {'sigma':>10} {'error/sigma':>12}")
    assert config.rig is not None
    for name, err, sigma in _calibration_errors(cal / "rig.json", config.rig):
        ratio = err / sigma if sigma and np.isfinite(sigma) else float("nan")
        print(f"{name:<18} {err:12.3e} {sigma:10.3e} {ratio:12.2f}")
    print(f"\nstore: {store_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
