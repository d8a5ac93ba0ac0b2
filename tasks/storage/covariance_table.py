"""The panel points' covariance as Parquet tables.

The adjust stage stores it factored (`points3d_covariance_factor`, O(N) rows at any size: the
per-point factors, the point-camera coupling, the reduced camera system's Cholesky factor and the
low-rank terms of `ivmp_core.photogrammetry.factored_covariance`) with the per-point marginal
blocks beside it (`points3d_covariance_blocks`); `read_points_covariance` is the one reader.
Runs stored before it, and small point sets, have the dense form described next.

The adjust stage's `covariance_mm2` is a dense (3N, 3N) matrix in points3d row order, x, y, z per
target. Stored as its upper triangle including the diagonal, one row per entry, with the two
coordinates named by target ID and axis, so the table stays valid when a reader orders the
targets differently (a subset, another run's order): `covariance_from_table` places each entry by
name and mirrors it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import scipy.sparse as sp

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.factored_covariance import FactoredCovariance
from tasks.storage.schemas import (
    POINTS3D_COVARIANCE,
    POINTS3D_COVARIANCE_BLOCKS,
    POINTS3D_COVARIANCE_FACTOR,
    TableSchema,
)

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


# Factored form (`ivmp_core.photogrammetry.factored_covariance`): O(N) rows, any network size.
_DENSE_PARTS = ("lowrank", "transform_a", "transform_b", "post")


def _entries(part: str, mat: np.ndarray | sp.spmatrix) -> pd.DataFrame:
    coo = sp.coo_matrix(mat)
    return pd.DataFrame(
        {
            "part": part,
            "row": coo.row.astype(np.int64),
            "col": coo.col.astype(np.int64),
            "value": coo.data,
            "target_id": None,
        }
    )


def factored_to_table(target_ids: Sequence[str], cov: FactoredCovariance) -> pd.DataFrame:
    """Long table (POINTS3D_COVARIANCE_FACTOR) of ``cov`` whose outputs are ``target_ids``."""
    ids = [str(t) for t in target_ids]
    if len(ids) != cov.n_points or len(set(ids)) != len(ids):
        raise InputError(
            f"covariance: {len(ids)} target IDs for {cov.n_points} points (or duplicates)"
        )
    parts: list[tuple[str, np.ndarray | sp.spmatrix]] = [
        ("point_factor", sp.block_diag(list(cov.point_factor), format="coo")),
        ("coupling", cov.coupling),
        ("camera_factor", np.tril(cov.camera_factor)),
    ] + [(name, getattr(cov, name)) for name in _DENSE_PARTS]
    frames = [_entries(name, mat) for name, mat in parts]
    shapes = pd.DataFrame(
        {
            "part": "shape",
            "row": [np.shape(m)[0] for _, m in parts],
            "col": [np.shape(m)[1] for _, m in parts],
            "value": 0.0,
            "target_id": [name for name, _ in parts],
        }
    )
    output = pd.DataFrame(
        {
            "part": "output",
            "row": cov.rows.astype(np.int64),
            "col": np.arange(len(ids), dtype=np.int64),
            "value": 0.0,
            "target_id": ids,
        }
    )
    out = pd.concat([shapes, output, *frames], ignore_index=True)
    if not np.isfinite(out["value"]).all():
        raise InputError("covariance has non-finite entries")
    return out[POINTS3D_COVARIANCE_FACTOR.column_names]


def factored_from_table(df: pd.DataFrame, target_ids: Sequence[str]) -> FactoredCovariance:
    """The factored covariance of ``target_ids`` (that order; a subset may be read)."""
    ids = [str(t) for t in target_ids]
    if len(set(ids)) != len(ids):
        raise InputError("covariance: duplicate target IDs requested")
    shapes = df[df["part"] == "shape"]
    shape = {
        str(t): (int(r), int(c))
        for t, r, c in zip(shapes["target_id"], shapes["row"], shapes["col"], strict=True)
    }
    needed = ("point_factor", "coupling", "camera_factor", *_DENSE_PARTS)
    missing = [n for n in needed if n not in shape]
    if missing:
        raise InputError(f"points3d_covariance_factor: no shape for {', '.join(missing)}")

    def matrix(name: str) -> sp.csr_matrix:
        e = df[df["part"] == name]
        rows, cols = e["row"].to_numpy(np.int64), e["col"].to_numpy(np.int64)
        nr, nc = shape[name]
        if len(e) and (rows.min() < 0 or rows.max() >= nr or cols.min() < 0 or cols.max() >= nc):
            raise InputError(f"points3d_covariance_factor: {name} entry outside {nr} x {nc}")
        values = e["value"].to_numpy(np.float64)
        if not np.isfinite(values).all():
            raise InputError("points3d_covariance_factor has non-finite entries")
        return sp.csr_matrix((values, (rows, cols)), shape=(nr, nc))

    out = df[df["part"] == "output"]
    where = dict(zip(out["target_id"].astype(str), out["row"].astype(np.int64), strict=True))
    absent = [t for t in ids if t not in where]
    if absent:
        raise InputError(
            f"points3d_covariance_factor: no covariance for {len(absent)} requested targets "
            f"(e.g. {absent[0]!r})"
        )
    pf = matrix("point_factor").tocoo()
    if (pf.row // 3 != pf.col // 3).any():
        raise InputError("points3d_covariance_factor: a point factor entry off its 3 x 3 block")
    blocks = np.zeros((pf.shape[0] // 3, 3, 3))
    blocks[pf.row // 3, pf.row % 3, pf.col % 3] = pf.data
    return FactoredCovariance(
        point_factor=blocks,
        coupling=matrix("coupling"),
        camera_factor=matrix("camera_factor").toarray(),
        **{name: matrix(name).toarray() for name in _DENSE_PARTS},
        rows=np.array([where[t] for t in ids], dtype=np.int64),
    )


def blocks_to_table(target_ids: Sequence[str], cov: FactoredCovariance) -> pd.DataFrame:
    """Per-point marginal blocks (POINTS3D_COVARIANCE_BLOCKS) of ``cov``'s outputs."""
    b = cov.blocks()
    names = POINTS3D_COVARIANCE_BLOCKS.column_names
    cols: dict[str, Any] = {"target_id": [str(t) for t in target_ids]}
    for name, (i, j) in zip(
        names[1:], ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), strict=True
    ):
        cols[name] = b[:, i, j]
    return pd.DataFrame(cols, columns=names)


def read_points_covariance(
    stage_dir: str | Path, read: Callable[[TableSchema], pd.DataFrame], target_ids: Sequence[str]
) -> FactoredCovariance | np.ndarray | None:
    """The covariance of ``target_ids`` stored in a points stage, for the flatness Monte Carlo
    (the flatness stage, `ivmp audit --recompute`, compare): the factored form, else the dense
    upper triangle of runs stored before it, else None. ``read(schema)`` reads a table of the
    stage (`Store.read_table` bound to its ref)."""
    folder = Path(stage_dir)
    if (folder / f"{POINTS3D_COVARIANCE_FACTOR.name}.parquet").is_file():
        return factored_from_table(read(POINTS3D_COVARIANCE_FACTOR), target_ids)
    if (folder / f"{POINTS3D_COVARIANCE.name}.parquet").is_file():
        return covariance_from_table(read(POINTS3D_COVARIANCE), target_ids)
    return None


def stored_covariance_path(stage_dir: str | Path) -> Path | None:
    """The file that holds a points stage's covariance (factored, else dense), for messages."""
    for schema in (POINTS3D_COVARIANCE_FACTOR, POINTS3D_COVARIANCE):
        path = Path(stage_dir) / f"{schema.name}.parquet"
        if path.is_file():
            return path
    return None


def covariance_variances(cov: FactoredCovariance | np.ndarray) -> np.ndarray:
    """(n, 3) variances, mm^2, of each target's x, y, z from either stored form."""
    if isinstance(cov, np.ndarray):
        return np.diag(cov).reshape(-1, 3)
    return np.diagonal(cov.blocks(), axis1=1, axis2=2)
