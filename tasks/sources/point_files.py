"""Reading user point files (CSV or Parquet) into the POINTS3D layout, with one-line errors.

Kept apart from the `points` stage module so that `ivmp flatness` reads a file without
importing Prefect. Rows are counted from 1 (the first data row after the header) in every
message. Coordinates beyond +-MAX_COORDINATE_MM are refused before any maths.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd

from ivmp_core.errors import InputError
from ivmp_core.flatness.evaluation import MAX_COORDINATE_MM
from ivmp_core.params import Params
from tasks.storage.schemas import POINTS3D

_AXES = (("x", "x_mm"), ("y", "y_mm"), ("z", "z_mm"))
_SIGMAS = ("sx_mm", "sy_mm", "sz_mm")


def _read_raw(path: Path, data: bytes, suffix: str) -> pd.DataFrame:
    try:
        if suffix in (".parquet", ".pq"):
            return pd.read_parquet(io.BytesIO(data))
        if suffix in (".csv", ".txt", ""):
            return pd.read_csv(io.BytesIO(data), skipinitialspace=True)
    except pd.errors.EmptyDataError:
        raise InputError(f"{path}: file has no data") from None
    except Exception as exc:  # pandas/pyarrow raise many types for a corrupt file
        msg = " ".join(str(exc).split())[:120]
        raise InputError(f"{path}: cannot read ({type(exc).__name__}: {msg})") from None
    raise InputError(f"{path}: unsupported format {suffix!r} (use .csv or .parquet)")


def _missing_column_hint(columns: list[str]) -> str:
    """Why x, y, z were not found, when the header suggests a reason."""
    lowered = {c.lower() for c in columns}
    if {"x", "y", "z"} <= lowered or {"x_mm", "y_mm", "z_mm"} <= lowered:
        return "; column names are case-sensitive: use lower-case x, y, z"
    if len(columns) == 1 and any(sep in columns[0] for sep in ";\t|"):
        return "; the header has one column: separate columns with commas, not ';' or tabs"
    return ""


def _numeric_column(path: Path, raw: pd.DataFrame, col: str, typed: bool) -> pd.Series:
    """Column `col` as float64, or InputError naming the column and the first bad row.

    `typed`: the file format carries column types (Parquet): only numeric ones are accepted,
    so a timestamp never becomes nanoseconds nor a boolean 0/1 mm. Text (CSV) is parsed.
    """
    series = raw[col]
    numeric = pd.api.types.is_numeric_dtype(series) and not pd.api.types.is_bool_dtype(series)
    text = series.dtype == object or pd.api.types.is_string_dtype(series)
    if not numeric and (typed or not text):
        raise InputError(f"{path}: column {col!r} has type {series.dtype}, expected numbers (mm)")
    values = pd.to_numeric(series, errors="coerce")
    if not numeric:
        # Text (or Python objects): each must be a number (or a numeric string), not a bool.
        is_bool = series.map(lambda v: isinstance(v, bool | np.bool_)).to_numpy(dtype=bool)
        bad = (values.isna() & series.notna()).to_numpy(dtype=bool) | is_bool
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise InputError(
                f"{path}: column {col!r} row {row + 1}: non-numeric value {series.iloc[row]!r}"
            )
    arr = values.to_numpy(dtype="float64")
    nonfinite = ~np.isfinite(arr)
    if nonfinite.any():
        row = int(np.flatnonzero(nonfinite)[0])
        raise InputError(
            f"{path}: column {col!r} row {row + 1}: value {float(arr[row])} is not finite "
            f"({int(nonfinite.sum())} such row(s))"
        )
    big = np.abs(arr) > MAX_COORDINATE_MM
    if big.any():
        row = int(np.flatnonzero(big)[0])
        raise InputError(
            f"{path}: column {col!r} row {row + 1}: {float(arr[row]):g} mm is beyond the accepted "
            f"+-{MAX_COORDINATE_MM:.0e} mm"
        )
    return pd.Series(arr, index=raw.index)


def read_points_file(path: Path | str, data: bytes | None = None) -> pd.DataFrame:
    """Read a point file into the POINTS3D layout, or raise InputError naming the problem.

    `data`: the file's bytes when the caller has read (and hashed) them already; `path` then
    only names the file and its format.
    """
    path = Path(path)
    if data is None:
        if path.is_dir():
            raise InputError(f"{path}: is a directory, not a point file")
        if not path.is_file():
            raise InputError(f"{path}: file not found")
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if not data:
        raise InputError(f"{path}: file is empty")
    suffix = path.suffix.lower()
    raw = _read_raw(path, data, suffix)
    raw.columns = [str(c).strip() for c in raw.columns]
    out = pd.DataFrame(index=raw.index)
    for short, long in _AXES:
        col = short if short in raw.columns else long if long in raw.columns else None
        if col is None:
            hint = _missing_column_hint(list(raw.columns))
            raise InputError(f"{path}: missing column {short!r} (need x, y, z in mm){hint}")
        out[long] = _numeric_column(path, raw, col, typed=suffix in (".parquet", ".pq"))
    if len(out) == 0:
        raise InputError(f"{path}: no points")
    id_col = next((c for c in ("target_id", "id") if c in raw.columns), None)
    out["target_id"] = raw[id_col].astype(str) if id_col else [f"P{i + 1}" for i in range(len(raw))]
    for s in _SIGMAS:
        out[s] = pd.to_numeric(raw[s], errors="coerce") if s in raw.columns else np.nan
    out["panel"] = raw["panel"].astype(str) if "panel" in raw.columns else None
    out["on_surface"] = True  # a user's point file is the surface as given (contract 1)
    return out[POINTS3D.column_names].reset_index(drop=True)


class PointsSource(Params):
    """Identity of an imported file: its content hash and format (the path is not identity)."""

    sha256: str
    format: str


def source_params(path: Path | str) -> PointsSource:
    """The `points` stage parameters of a file: what its key records (hash taken now)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a point file")
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    # Here, not at the top: tasks.storage.stage_files pulls in pyarrow.parquet (and its file systems),
    # which `ivmp flatness` on a CSV never needs.
    from tasks.storage.stage_files import sha256_file

    return PointsSource(sha256=sha256_file(path), format=path.suffix.lower().lstrip("."))
