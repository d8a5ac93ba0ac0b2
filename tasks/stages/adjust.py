"""Stage `adjust`: rig-constrained bundle adjustment with scale bars, QA gates and covariance.

Reads: `observations.parquet` (extract), `images.parquet` (acquire), the processing rig
(`calibrate`'s `rig.json`), and reconstruct's `recon_poses`, `tracks`, `recon_points`. The
scale bars are certificates (`ScaleBarSpec`: end-target labels and certified length) in the
stage parameters, from the scene's bar definitions in a simulation or the `[adjust] scale_bars`
config list; never a truth table. Calls `ivmp_core.photogrammetry.bundle_adjustment.adjust`.

Writes (read by flatness, report and the uncertainty tools): `points3d.parquet` (contract 3:
panel targets, antenna datum, sx/sy/sz), `points3d_covariance_factor.parquet` and
`points3d_covariance_blocks.parquet` (the covariance factored, O(N), and its per-point blocks:
`tasks.storage.covariance_table`), `scale_bars.parquet`, `residuals.parquet`,
`rejected_observations.parquet`, `adjusted_poses.parquet`, `qa.parquet`, `adjust_summary.json`
(sigma0, iterations, counts, datum, the rig used) and the adjusted model in `colmap/`.
"""

from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np

from ivmp_core.flatness.surface_membership import SurfaceSelectionParams, select_surface
from ivmp_core.params import Params
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.adjust_tables import surface_min_rays
from ivmp_core.photogrammetry.bundle_adjustment import adjust
from ivmp_core.photogrammetry.scale_bars import ScaleBarSpec
from tasks.self_calibration import self_calibration_of
from tasks.stage import StageResult, StageSpec, run_stage_naming_errors
from tasks.storage.covariance_table import blocks_to_table, factored_to_table
from tasks.storage.schemas import (
    ADJUSTED_POSES,
    POINTS3D,
    POINTS3D_COVARIANCE_BLOCKS,
    POINTS3D_COVARIANCE_FACTOR,
    QA,
    REJECTED_OBSERVATIONS,
    RESIDUALS,
    SCALE_BARS,
)
from tasks.storage.stage_outputs import SURFACE_SUMMARY, adjust_inputs
from tasks.storage.store import StageRef, StageWriter, Store

# v4: rejection bounded by adjust.max_reject_fraction (summary: rejection_bounded);
# v5: the covariance stored factored; v6: points3d.on_surface from the surface selection
# (surface_selection.json); v7: summary records redundancy and whether a covariance was
# computed (adjust.compute_covariance = false writes none); v8: self-calibration fits the
# distortion before each rejection round (`robust_solve._fit_distortion`), and observes the
# scale bars in its weighted steps and covariance (`sparse_covariance.condition_on_distances`);
# v9: adjust.per_image_intrinsics (per-image principal distance / point as unknowns; the
# summary's per_image_intrinsics gives their offsets); the min-rays gate counts the surface
# targets, the off-surface ones get a row of their own (min_rays_off_surface, not gated).
# 10: with no bar or distance, the refined baseline is set to the nominal one (a stated unit).
# 11: the eccentricity's target radius from blur-corrected measured axes over distorted unit
# axes (`network_eccentricity`), no longer 2-6 % short.
# 12: scale_bars gains length_sigma_mm (the measured length's sigma from the covariance) and
#     residual_z, for bars that are an independent check.
# 13: self-calibration holds the principal point in the first robust round (a nominal start
#     fell into a degenerate focal length, rendered self demo seed 111), and stops with one
#     line when the intrinsics leave physical bounds (`robust_solve.check_intrinsics`).
SPEC = StageSpec("adjust", 13)


class AdjustStageParams(Params):
    """What the adjustment depends on: its parameters and the scale-bar certificates."""

    adjust: AdjustParams = AdjustParams()
    scale_bars: tuple[ScaleBarSpec, ...] = ()
    surface: SurfaceSelectionParams = SurfaceSelectionParams()


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Params):
        return obj.model_dump(mode="json")
    return obj


def _compute(
    writer: StageWriter, params: AdjustStageParams, inputs: dict[str, StageRef], store: Store
) -> None:
    given = adjust_inputs(store, inputs)
    adjust_params = params.adjust
    own = self_calibration_of(inputs["calibrate"].dir)
    if own is not None and adjust_params.scale_free_baseline_mm is None:
        # Without bars the unit is the self-calibration's nominal baseline (calibrate.nominal).
        adjust_params = adjust_params.model_copy(update={"scale_free_baseline_mm": own.baseline_mm})
    result = adjust(
        given.observations,
        given.images,
        given.rig,
        given.recon_poses,
        given.tracks,
        given.recon_points,
        params.scale_bars,
        adjust_params,
        given.rig_covariance,
    )
    points = result.points3d.assign(panel=None)
    ids = points["target_id"].astype(str).tolist()
    selection = select_surface(ids, points[["x_mm", "y_mm", "z_mm"]].to_numpy(), params.surface)
    points["on_surface"] = selection.on_surface
    writer.write_json(
        SURFACE_SUMMARY,
        {
            "n_points": len(ids),
            "n_on_surface": int(selection.on_surface.sum()),
            "excluded_target_ids": sorted(selection.reasons),
            "reasons": selection.reasons,
            "robust_scale_mm": _finite_or_none(selection.scale_mm),
            "threshold_mm": _finite_or_none(selection.threshold_mm),
            "parameters": params.surface.model_dump(mode="json"),
        },
    )
    if selection.reasons:
        print(
            f"adjust: {len(selection.reasons)} target(s) left out of the flatness: "
            + "; ".join(f"{t}: {r}" for t, r in sorted(selection.reasons.items())[:5]),
            file=sys.stderr,
        )
    qa = surface_min_rays(result.qa, result.points3d, selection.on_surface, params.adjust)
    writer.write_table(POINTS3D, points[POINTS3D.column_names])
    if result.covariance is not None:
        ids = list(points["target_id"])
        writer.write_table(POINTS3D_COVARIANCE_FACTOR, factored_to_table(ids, result.covariance))
        writer.write_table(POINTS3D_COVARIANCE_BLOCKS, blocks_to_table(ids, result.covariance))
    writer.write_table(SCALE_BARS, result.scale_bars)
    writer.write_table(RESIDUALS, result.residuals)
    writer.write_table(REJECTED_OBSERVATIONS, result.rejected)
    writer.write_table(ADJUSTED_POSES, result.poses)
    writer.write_table(QA, qa)
    summary = _json_safe(dict(result.summary))
    summary["rig_used"] = json.loads(result.rig.model_dump_json())
    summary["n_points"] = int(len(points))
    summary["qa_passed"] = bool(qa["passed"].all()) if len(qa) else True
    writer.write_json("adjust_summary.json", summary)
    model_dir = writer.file("colmap/.keep").parent
    result.model.write(str(model_dir))
    (model_dir / ".keep").unlink(missing_ok=True)
    # A failed gate is a result the report shows, not a crash; say it where the user looks.
    for gate in qa[~qa["passed"]].to_dict(orient="records"):
        detail = f" - {gate['detail']}" if gate["detail"] else ""
        print(
            f"adjust: QA gate {gate['gate']} failed: {gate['value']:.4g} {gate['unit']} "
            f"(limit {gate['limit']:.4g}){detail}",
            file=sys.stderr,
        )


def run(
    store_root: str,
    params: AdjustStageParams,
    inputs: dict[str, StageRef],
    refresh: bool = False,
) -> StageResult:
    return run_stage_naming_errors(
        Store(store_root), SPEC, params, inputs, _compute, refresh=refresh
    )
