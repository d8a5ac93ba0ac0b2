"""Campaign time against the paper's Table 5 (0.13 h for IVMP at 50, 100 and 150 targets; API
tracker 3: 0.25 / 0.52 / 0.79 h; Leica theodolites: 0.33 / 0.69 / 1.03 h), on the paper's
2.5 m x 10 m antenna with 50, 100 and 150 targets.

Ours is the model's `predicted_campaign_s` of the paper's plan (`ivmp_core.planning.campaign_time`,
kinematics from configs/devices/): acquisition, and separately the calibration's plate views
(the paper's time is the acquisition; its calibration is not in Table 5). Printed as hours and
as ratios to each instrument of the paper.

"Predicted vs simulated clock": the model against the simulators' physical clock
(`devices.sim.devices.SimClock`) on the default plan and on the plan designed to
``--target-u-mm`` (default 0.008, as `ivmp plan --target-u-mm 0.008`): the plan's stations are
driven through the real drivers on the simulated devices (no cameras: a station is a move and a
trigger; the host's time between them is not platform time), and the simulated time of the
last trigger is set against the model's acquisition time (its plate campaign apart: the
simulators have no plate).

Usage: .venv/bin/python bench/campaign_time.py [--target-u-mm 0.008] [--no-clock]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from devices.config import load_devices_config  # noqa: E402
from devices.sim.simulator_set import DEFAULT_CONFIG_DIR  # noqa: E402
from ivmp_core.geometry.camera_model import default_rig  # noqa: E402
from ivmp_core.planning.campaign_time import campaign_time  # noqa: E402
from ivmp_core.planning.path_plan import PlanParams, plan_stations  # noqa: E402
from ivmp_core.simulation.scene import SceneParams, TargetParams, build_scene  # noqa: E402
from tasks.stages.plan import kinematics_from  # noqa: E402

PAPER_H = {  # Table 5: targets -> (IVMP, laser scanner, API tracker 3, theodolites) hours
    50: (0.13, 0.10, 0.25, 0.33),
    100: (0.13, 0.10, 0.52, 0.69),
    150: (0.13, 0.10, 0.79, 1.03),
}


def simulated_clock_s(stations: pd.DataFrame) -> float:
    """The simulators' physical clock at the last trigger after visiting ``stations`` from
    home (the demo's devices: configs/devices/ at the demo's time scale)."""
    from devices.platform import Platform, Station
    from devices.sim.simulator_set import quick_config, run_simulators

    devices = quick_config(load_devices_config(DEFAULT_CONFIG_DIR), 50.0)
    last_us = 0
    with run_simulators(devices, seed=0) as sims, Platform(devices.platform, ports=sims) as pf:
        for row in stations.to_dict(orient="records"):
            pf.move_to(Station.from_mapping(row))
            last_us = pf.trigger().device_time_us
    return last_us / 1e6


def clock_table(target_u_mm: float) -> None:
    from flows.plan_design import plan_stage_params
    from tasks.stages.plan import plan_and_predict

    print("\npredicted vs simulated clock (acquisition, s; ratio = predicted / simulated)\n")
    print("| plan | stations | predicted s | simulated clock s | ratio | wall s |")
    print("|---|---|---|---|---|---|")
    for label, target in (("default", None), (f"designed to {target_u_mm:g} mm", target_u_mm)):
        args = argparse.Namespace(scene=None, set=[], target_u_mm=target)
        plan, _, _, ct = plan_and_predict(plan_stage_params(args))
        predicted = ct.total_s - ct.breakdown["calibrating"]
        t0 = time.perf_counter()
        clock = simulated_clock_s(plan.stations)
        print(
            f"| {label} | {len(plan.stations)} | {predicted:.1f} | {clock:.1f} | "
            f"{predicted / clock:.3f} | {time.perf_counter() - t0:.0f} |",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target-u-mm", type=float, default=0.008)
    ap.add_argument("--no-clock", action="store_true", help="only the Table 5 comparison")
    args = ap.parse_args()
    kin = kinematics_from(load_devices_config(DEFAULT_CONFIG_DIR))
    rig = default_rig()
    print(
        "targets  stations  ours_acq_h  ours_cal_h  paper_ivmp_h  ours/paper_ivmp  "
        "ours/tracker  ours/theodolite"
    )
    for n, (ivmp, _scanner, tracker, theo) in PAPER_H.items():
        scene = build_scene(SceneParams(targets=TargetParams(count=n, coded_count=min(40, n // 3))))
        plan = plan_stations(scene, rig, PlanParams())
        ct = campaign_time(plan.stations, kin, plate_views=16)
        acq = (ct.total_s - ct.breakdown["calibrating"]) / 3600.0
        cal = ct.breakdown["calibrating"] / 3600.0
        print(
            f"{n:7d}  {len(plan.stations):8d}  {acq:10.3f}  {cal:10.3f}  {ivmp:12.2f}  "
            f"{acq / ivmp:15.2f}  {acq / tracker:12.2f}  {acq / theo:15.2f}"
        )
    if not args.no_clock:
        clock_table(args.target_u_mm)


if __name__ == "__main__":
    main()
