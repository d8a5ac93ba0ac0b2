"""Campaign time against the paper's Table 5 (0.13 h for IVMP at 50, 100 and 150 targets; API
tracker 3: 0.25 / 0.52 / 0.79 h; Leica theodolites: 0.33 / 0.69 / 1.03 h), on the paper's
2.5 m x 10 m antenna with 50, 100 and 150 targets.

Ours is the model's `predicted_campaign_s` of the paper's plan (`ivmp_core.planning.campaign_time`,
kinematics from configs/devices/): acquisition, and separately the calibration's plate views
(the paper's time is the acquisition; its calibration is not in Table 5). Printed as hours and
as ratios to each instrument of the paper.

Usage: .venv/bin/python bench/campaign_time.py
"""

from __future__ import annotations

import sys
from pathlib import Path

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


def main() -> None:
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


if __name__ == "__main__":
    main()
