"""The planned network's covariance when the rig calibrates itself (`calibrate.mode = "self"`).

What the self-calibrating adjustment does (`flows.inspection_config.adjust_params` in self
mode, `photogrammetry.bundle_adjustment`): both cameras' nine intrinsics (fx, fy, cx, cy,
k1, k2, p1, p2, k3) and the assistant's pose relative to the main camera are unknowns of the
bundle adjustment, with no plate prior and no nominal prior (`propagate_calibration` off, no
calibration covariance); the baseline is free, so the datum has 7 parameters and the scale
comes from the bars: the bars are distance observations of the adjustment
(`sparse_covariance.condition_on_distances`, two or more bars) and their weighted length fit
sets the scale, with the certificates' uncertainty (`add_bar_scale_uncertainty_factored`).
The prediction forms the same covariance with the same functions, on the planned network.
"""

from __future__ import annotations

import numpy as np

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.network import INTRINSIC_NAMES, Network
from ivmp_core.photogrammetry.scale_bars import ScaleBarSpec
from ivmp_core.photogrammetry.sparse_covariance import (
    add_bar_scale_uncertainty_factored,
    condition_on_distances,
    sparse_network_covariance,
)
from ivmp_core.simulation.scene import Scene

SELF_FREE_INTRINSICS = (INTRINSIC_NAMES, INTRINSIC_NAMES)
"""Every intrinsic of both cameras, as the self-calibrating adjustment frees them."""

_CERTIFICATE_U_MM = float(ScaleBarSpec.model_fields["certificate_u_mm"].default)


def bar_rows(scene: Scene, keep: np.ndarray) -> list[tuple[int, int, float, float]]:
    """The scene's bars whose ends are both in the network: (network index a, index b,
    certified length mm, certificate u mm; the simulated runs' default certificate)."""
    where = {int(t): i for i, t in enumerate(scene.target_id[keep])}
    return [
        (where[b.target_id_a], where[b.target_id_b], b.certified_length_mm, _CERTIFICATE_U_MM)
        for b in scene.bars
        if b.target_id_a in where and b.target_id_b in where
    ]


def self_calibrated_covariance(
    net: Network, panel: np.ndarray, bars: list[tuple[int, int, float, float]]
) -> np.ndarray:
    """(3K, 3K) covariance of the panel points ``panel`` (network indices), world axes, mm^2,
    in the panel's 6-parameter inner datum with the bars' scale (module docstring).

    ``net``: the planned network with `SELF_FREE_INTRINSICS` free and the sensor refined.
    Raises:
        InputError: no bar has both ends in the plan (the scale would be undetermined).
    """
    if not bars:
        raise InputError(
            "self-calibration: the plan sees no scale bar's two ends from 2 or more stations, "
            "so the scale is undetermined (the rig's baseline is an unknown)"
        )
    used = np.arange(len(net.uv))
    cov = sparse_network_covariance(net, used, panel, True, None)
    points = cov.points
    distances = np.array([(a, b, length, max(u, 1e-3)) for a, b, length, u in bars])
    if len(distances) >= 2:  # as the adjustment: one distance alone only sets the scale
        points = condition_on_distances(points, net.X, distances)
    return add_bar_scale_uncertainty_factored(points, net.X, panel, bars).dense()
