"""Stage `sweep`: DE-PSO parameter sweep over the points of a stored run.

Reads: `points3d.parquet` of the upstream `points` or `adjust` stage.
Writes: `sweep_results.parquet` (one row per setting: parameters, DE-PSO flatness, exact value,
error, iterations, seconds). Per-setting work is a separate task so a flow can map it over
threads or a Dask cluster.
"""

from __future__ import annotations

import pandas as pd

from ivmp_core.flatness.evaluation import DePsoParams, FlatnessParams, evaluate_flatness
from ivmp_core.params import Params
from tasks.parallel.fan_out import ItemWork
from tasks.stage import StageResult, StageSpec, run_stage
from tasks.storage.schemas import POINTS3D, SWEEP_RESULTS
from tasks.storage.stage_outputs import surface_points
from tasks.storage.store import StageRef, StageWriter, Store

SPEC = StageSpec("sweep", 1)


class SweepParams(Params):
    settings: tuple[DePsoParams, ...]


def setting(
    store_root: str, points: StageRef, index: int, setting: DePsoParams
) -> dict[str, object]:
    """One grid setting: DE-PSO against the exact minimum zone on the same points."""
    df = surface_points(Store(store_root).read_table(points, POINTS3D))
    xyz = df[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype="float64")
    result = evaluate_flatness(xyz, FlatnessParams(method="de-pso", de_pso=setting))
    assert result.de_pso_flatness_mm is not None
    return {
        "setting": index,
        **setting.model_dump(include=set(SWEEP_RESULTS.column_names)),
        "de_pso_flatness_mm": result.de_pso_flatness_mm,
        "exact_flatness_mm": result.flatness_mm,
        "error_mm": result.de_pso_flatness_mm - result.flatness_mm,
        "iterations": int(result.de_pso_iterations or 0),
        "seconds": float(result.de_pso_seconds or 0.0),
    }


# Mapped by the sweep flow over the settings (one task run per setting).
SETTING = ItemWork(setting, name="de-pso-setting", run_name="de-pso-setting-{index}")


def _compute(
    writer: StageWriter,
    params: SweepParams,
    inputs: dict[str, StageRef],
    store: Store,
    *,
    rows: list[dict[str, object]],
) -> None:
    if len(rows) != len(params.settings):
        raise ValueError(f"sweep: {len(rows)} results for {len(params.settings)} settings")
    ordered = sorted(rows, key=lambda r: int(str(r["setting"])))
    table = pd.DataFrame(ordered)
    writer.write_table(SWEEP_RESULTS, table[SWEEP_RESULTS.column_names])


def run(
    store_root: str,
    params: SweepParams,
    inputs: dict[str, StageRef],
    refresh: bool = False,
    rows: list[dict[str, object]] | None = None,
) -> StageResult:
    return run_stage(
        Store(store_root), SPEC, params, inputs, _compute, refresh=refresh, rows=rows or []
    )


__all__ = ["SETTING", "SPEC", "SweepParams", "run", "setting"]
