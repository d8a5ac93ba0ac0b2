"""The inspection config of `ivmp demo` (and `ivmp plan`, the benches): the scene file, --seed,
--quick, --target-u-mm, then --set."""

from __future__ import annotations

import argparse
from typing import Any


def demo_config(args: argparse.Namespace) -> Any:
    """The inspection config of `ivmp demo`: scene file, --seed, --quick, then --set."""
    from flows.config import apply_overrides, build, load_toml
    from flows.inspection_config import InspectionConfig
    from ivmp_core.geometry.camera_model import PROFILES
    from ivmp_core.simulation.scene import SceneParams

    scene_data = load_toml(args.scene) if args.scene else {}
    scene = build(SceneParams, scene_data, str(args.scene or "default scene"))  # names the file
    data: dict[str, Any] = {
        "scene": {**scene_data, "seed": args.seed},
        "acquire": {"seed": args.seed},
        "extract": {"code_bits": scene.targets.code_bits},  # read the codes the scene carries
    }
    sets = list(args.set)
    if getattr(args, "target_u_mm", None) is not None:  # network design (flows.plan_design)
        sets.append(f"plan.target_flatness_u_mm={args.target_u_mm!r}")
    if args.quick:
        # Reduced resolution = binned pixels; targets scaled by the binning image at the same
        # size in pixels as at full resolution, so extraction sees the same problem.
        binning = PROFILES["quick"].binning
        targets = SceneParams.model_validate(data["scene"]).targets
        data["scene"].setdefault("targets", {})["diameter_mm"] = targets.diameter_mm * binning
        data["camera_profile"] = "quick"
        # Fewer plate views keep the quick run's calibration short (10 still calibrate the
        # binned cameras to ~0.05 px; the full campaign has 16).
        data["calibrate"] = {"views": {"n_views": 10}}
    from devices.config import load_devices_config
    from devices.sim.simulator_set import DEFAULT_CONFIG_DIR

    if DEFAULT_CONFIG_DIR.is_dir():  # the vendor register maps and wiring of configs/devices/
        data["acquire"]["devices"] = load_devices_config(DEFAULT_CONFIG_DIR).model_dump(mode="json")
    data = apply_overrides(data, sets)
    source = f"{args.scene or 'default scene'}" + (f" with --set {' '.join(sets)}" if sets else "")
    config = build(InspectionConfig, data, source)
    # The demo's devices are simulated: run their clock fast (physics x time_scale) with driver
    # timeouts to match, whatever the camera resolution.
    config = config.model_copy(update={"acquire": config.acquire.fast_simulation()})
    from flows.plan_design import apply_design

    return apply_design(config.resolved())
