"""The full covariance of the panel points as a long Parquet table (`points3d_covariance`).

The adjust stage's `covariance_mm2` is a dense (3N, 3N) matrix in points3d row order, x, y, z per
target. Stored as its upper triangle including the diagonal, one row per entry, with the two
coordinates named by target ID and axis, so the table stays valid when a reader orders the
targets differently (a subset, another run's order): `covariance_from_table` places each entry by
name and mirrors it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from ivmp_core.errors import InputError
from tasks.schemas import POINTS3D_COVARIANCE

AXES = ("x", "y", "z")


def covariance_to_table(target_ids: Sequence[str], cov: np.ndarray) -> pd.DataFrame:
    """Long upper triangle (incl. diagonal) of `cov` (3N, 3N) mm^2, coordinates ordered
    (target_ids[0].x, .y, .z, target_ids[1].x, ...). Columns: POINTS3D_COVARIANCE."""
    ids = [str(t) for t in target_ids]
    cov = np.asarray(cov, dtype=np.float64)
    n = 3 * len(ids)
    if cov.shape != (n, n):
        raise InputError(f"covariance is {cov.shape}, expected ({n}, {n}) for {len(ids)} targets")
    if len(set(ids)) != len(ids):
        raise InputError("covariance: duplicate target IDs")
    if not np.all(np.isfinite(cov)):
        raise InputError("covariance has non-finite entries")
    i, j = np.triu_indices(n)
    id_arr = np.asarray(ids, dtype=object)
    ax_arr = np.asarray(AXES, dtype=object)
    return pd.DataFrame(
        {
            "target_id_a": id_arr[i // 3],
            "axis_a": ax_arr[i % 3],
            "target_id_b": id_arr[j // 3],
            "axis_b": ax_arr[j % 3],
            "cov_mm2": cov[i, j],
        },
        columns=POINTS3D_COVARIANCE.column_names,
    )


def covariance_from_table(df: pd.DataFrame, target_ids: Sequence[str]) -> np.ndarray:
    """Dense symmetric (3N, 3N) mm^2 covariance of `target_ids` (in that order) from the long table.

    Entries of targets not in `target_ids` are ignored (a subset may be read); every pair of the
    requested coordinates must be present exactly once (in either orientation), else InputError.
    """
    ids = [str(t) for t in target_ids]
    if len(set(ids)) != len(ids):
        raise InputError("covariance: duplicate target IDs requested")
    n = 3 * len(ids)
    pos = {t: k for k, t in enumerate(ids)}
    axis_pos = {a: k for k, a in enumerate(AXES)}
    ta = df["target_id_a"].astype(str).map(pos)
    tb = df["target_id_b"].astype(str).map(pos)
    aa = df["axis_a"].astype(str).map(axis_pos)
    ab = df["axis_b"].astype(str).map(axis_pos)
    bad_axis = (aa.isna() | ab.isna()).to_numpy()
    if bad_axis.any():
        raise InputError("points3d_covariance: axis other than 'x', 'y', 'z'")
    keep = (ta.notna() & tb.notna()).to_numpy()
    r = (3 * ta[keep] + aa[keep]).to_numpy(dtype=np.int64)
    c = (3 * tb[keep] + ab[keep]).to_numpy(dtype=np.int64)
    values = df["cov_mm2"].to_numpy(dtype=np.float64)[keep]
    lo, hi = np.minimum(r, c), np.maximum(r, c)
    flat = lo * n + hi
    if len(np.unique(flat)) != len(flat):
        raise InputError("points3d_covariance: an entry is given twice")
    expected = n * (n + 1) // 2
    if len(flat) != expected:
        raise InputError(
            f"points3d_covariance: {expected - len(flat)} of {expected} entries missing"
            f" for the {len(ids)} requested targets"
        )
    if not np.all(np.isfinite(values)):
        raise InputError("points3d_covariance has non-finite entries")
    cov = np.zeros((n, n))
    cov[lo, hi] = values
    cov[hi, lo] = values
    return cov
