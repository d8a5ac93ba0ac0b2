"""A laser-tracker-like reference measurement of the simulated truth (paper section 5, Table 3).

Uncertainty model, stated: the published form of a laser tracker's point uncertainty,
U = 15 um + 6 um/m x range (e.g. API Radian / Leica AT9x0 class), read as an expanded
uncertainty (k = 2) of each coordinate, so each axis gets independent Gaussian noise of
standard deviation (15 um + 6 um/m x range) / 2, range being the distance from the tracker
station to the target. The station stands in front of the panel (default: 4 m from the
centre of the targets, along the targets' mean normal). Seeded. Only for simulations: it
reads the truth, so nothing it writes may enter a processing stage; it stands in for an
independent instrument in `ivmp compare RUN --reference FILE`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from pydantic import Field

from ivmp_core.errors import InputError
from ivmp_core.params import Params


class TrackerModel(Params):
    """U = base_um + per_m_um x range (k = 2), per coordinate."""

    base_um: float = Field(default=15.0, ge=0.0, le=10_000.0)
    per_m_um: float = Field(default=6.0, ge=0.0, le=10_000.0)
    standoff_mm: float = Field(default=4000.0, gt=0.0, le=100_000.0)
    coverage_factor: float = Field(default=2.0, gt=0.0, le=10.0)
    seed: int = Field(default=0, ge=0, le=2**32 - 1)


def tracker_reference(
    ids: list[str], truth_mm: np.ndarray, normal: np.ndarray, model: TrackerModel | None = None
) -> pd.DataFrame:
    """Reference rows `target_id, x_mm, y_mm, z_mm, sx_mm, sy_mm, sz_mm` for (n, 3) truth points.

    Args:
        ids: (n,) reference target IDs (coded: the code; uncoded: any 'u'-prefixed label).
        truth_mm: (n, 3) true target centres, world frame, mm.
        normal: (3,) direction from the panel towards the tracker station.
    """
    model = model or TrackerModel()
    pts = np.asarray(truth_mm, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) != len(ids):
        raise InputError(f"tracker reference: {len(ids)} IDs for points of shape {pts.shape}")
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    station = pts.mean(axis=0) + model.standoff_mm * n
    range_m = np.linalg.norm(pts - station, axis=1) / 1000.0
    sigma_mm = (model.base_um + model.per_m_um * range_m) / model.coverage_factor / 1000.0
    noisy = pts + np.random.default_rng(model.seed).standard_normal(pts.shape) * sigma_mm[:, None]
    return pd.DataFrame(
        {
            "target_id": [str(i) for i in ids],
            "x_mm": noisy[:, 0],
            "y_mm": noisy[:, 1],
            "z_mm": noisy[:, 2],
            "sx_mm": sigma_mm,
            "sy_mm": sigma_mm,
            "sz_mm": sigma_mm,
        }
    )
