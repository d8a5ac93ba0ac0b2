"""Stage `points`: import a measured point set (CSV or Parquet) into the store.

Reads: a user file with columns `x,y,z` in mm (or `x_mm,y_mm,z_mm`), optional `id`/`target_id`
and `panel`. Writes: `points3d.parquet` (schema POINTS3D; sigmas NaN when the file has none).
The key holds the file's sha256, not its path, so a moved file is still a cache hit. The file is
an outside input (see `tasks.stage`): read once, hashed as read, refused if it no longer has the
content the key records.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from tasks.sources.point_files import PointsSource, read_points_file, source_params
from tasks.stage import StageResult, StageSpec, run_stage
from tasks.storage.schemas import POINTS3D
from tasks.storage.store import OutsideInput, StageRef, StageWriter, Store


def _outside(params: Any, runtime: Mapping[str, Any]) -> list[OutsideInput]:
    return [OutsideInput("points_file", str(runtime["path"]), params.sha256)]


SPEC = StageSpec("points", 1, outside=_outside)


def _compute(
    writer: StageWriter,
    params: PointsSource,
    inputs: dict[str, StageRef],
    store: Store,
    *,
    path: str,
) -> None:
    df = read_points_file(path, data=writer.read_outside("points_file"))
    writer.write_table(POINTS3D, df)


def run(
    store_root: str,
    params: PointsSource,
    inputs: dict[str, StageRef],
    refresh: bool = False,
    path: str = "",
) -> StageResult:
    return run_stage(Store(store_root), SPEC, params, inputs, _compute, refresh=refresh, path=path)


__all__ = ["SPEC", "PointsSource", "run", "source_params"]
