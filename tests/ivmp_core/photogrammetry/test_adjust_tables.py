"""The adjustment's QA tables: the min-rays gate over the surface targets."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.adjust_tables import QA_COLUMNS, surface_min_rays


def _qa(min_rays: float) -> pd.DataFrame:
    rows = [
        ("sigma0", 1.0, 2.0, "1", True, ""),
        ("min_rays_per_point", min_rays, 3.0, "rays", min_rays >= 3, "all targets"),
        ("targets_not_adjusted", 0.0, 0.0, "targets", True, ""),
    ]
    return pd.DataFrame(rows, columns=list(QA_COLUMNS))


def test_a_raised_target_with_two_rays_is_reported_not_gated() -> None:
    # The MMVII panel's case: the three raised fixture targets are off the surface, one seen
    # in 2 images only; the surface targets in 5 or more.
    points = pd.DataFrame({"target_id": ["1", "2", "72", "73", "u9"], "n_obs": [6, 5, 2, 7, 9]})
    on = np.array([True, True, False, False, True])
    out = surface_min_rays(_qa(2.0), points, on, AdjustParams())
    gates = out.set_index("gate")
    assert list(out["gate"]) == [
        "sigma0",
        "min_rays_per_point",
        "min_rays_off_surface",
        "targets_not_adjusted",
    ]
    assert gates.at["min_rays_per_point", "value"] == 5.0
    assert bool(gates.at["min_rays_per_point", "passed"])
    assert gates.at["min_rays_off_surface", "value"] == 2.0
    assert bool(gates.at["min_rays_off_surface", "passed"])
    assert "72" in gates.at["min_rays_off_surface", "detail"]
    assert "73" not in gates.at["min_rays_off_surface", "detail"]  # 7 rays: not weak


def test_a_surface_target_with_two_rays_still_fails_the_gate() -> None:
    points = pd.DataFrame({"target_id": ["1", "2", "72"], "n_obs": [2, 5, 6]})
    out = surface_min_rays(_qa(2.0), points, np.array([True, True, False]), AdjustParams())
    gates = out.set_index("gate")
    assert gates.at["min_rays_per_point", "value"] == 2.0
    assert not bool(gates.at["min_rays_per_point", "passed"])
    assert "min_rays_off_surface" in gates.index  # 72 is off the surface, 6 rays


def test_every_target_on_the_surface_adds_no_row() -> None:
    points = pd.DataFrame({"target_id": ["1", "2"], "n_obs": [4, 5]})
    out = surface_min_rays(_qa(4.0), points, np.array([True, True]), AdjustParams())
    assert list(out["gate"]) == ["sigma0", "min_rays_per_point", "targets_not_adjusted"]
    assert out.set_index("gate").at["min_rays_per_point", "value"] == 4.0
