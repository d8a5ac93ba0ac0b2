"""The comparisons of `ivmp compare`: the paper's experiments (section 4-5, Tables 2-4; contract 11).

    ivmp compare RUN RUN [RUN...] [--json]        repeatability of inspections of one panel
    ivmp compare RUN --reference FILE [--json]    against a reference instrument's CSV

Any run with a points3d stage (`adjust` of an inspection, `points` of `ivmp flatness --store`)
can be compared. Targets are matched by ID, uncoded ('u...') ones by position after a rigid fit
on the coded ones (`ivmp_core.flatness.comparison`). Runs are aligned rigidly; when any run's
scale is unknown (`scale: unknown`: no bar, no known distance) by a 7-parameter similarity,
said in the output (`alignment: similarity`), with lengths in the first run's units. Runs must be of one panel, judged by what
they measured: >= 4 coded targets in common whose shapes agree within 2 mm after the best
similarity (IDs alone are shared by every panel with the same coded targets), in one unit (mm),
and of one points3d schema version; a reference file must have unique IDs, none unknown to the
run, >= 4 in common, and the same shape and unit by the same test.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ivmp_core.errors import InputError
from ivmp_core.flatness.comparison import (
    MIN_COMMON,
    fit_rigid,
    fit_similarity,
    match_targets,
    repeatability,
    shape_agreement,
    unit_hint,
)
from ivmp_core.flatness.evaluation import FlatnessParams, evaluate_flatness
from ivmp_core.flatness.uncertainty import UncertaintyParams, flatness_uncertainty
from tasks.storage.covariance_table import read_points_covariance
from tasks.storage.schemas import POINTS3D
from tasks.storage.store import StageRef, Store, validate_run_id

POINT_STAGES = ("adjust", "points")
_XYZ = ["x_mm", "y_mm", "z_mm"]
_SIG = ["sx_mm", "sy_mm", "sz_mm"]


@dataclass(frozen=True)
class RunPoints:
    run_id: str
    ref: StageRef
    points: pd.DataFrame
    schema_version: int
    scene: Any
    flatness: dict[str, Any]


def load_run(store: Store, run_id: str) -> RunPoints:
    """A stored run's points3d, its schema version, its scene (if simulated) and flatness."""
    record = store.read_run(validate_run_id(run_id))
    stage = next((s for s in POINT_STAGES if s in record.get("stages", {})), None)
    if stage is None:
        raise InputError(f"run {run_id} has no points3d stage (adjust or points)")
    ref = store.ref_from_run(record, stage)
    version = store.read_manifest(ref).get("schemas", {}).get(POINTS3D.name)
    if version != POINTS3D.version:
        raise InputError(
            f"run {run_id}: points3d schema version {version}, this software reads "
            f"{POINTS3D.version}"
        )
    points = store.read_table(ref, POINTS3D)
    flat: dict[str, Any] = {}
    if "flatness" in record["stages"]:
        path = Path(store.ref_from_run(record, "flatness").dir) / "summary.json"
        flat = json.loads(path.read_text())
    if not flat:
        flat = evaluate_flatness(points[_XYZ].to_numpy(), FlatnessParams(method="lsq")).to_summary()
    return RunPoints(run_id, ref, points, int(version), record.get("config", {}).get("scene"), flat)


# Two measurements of one panel agree in shape (after the best similarity) to the measurement
# error, well under a millimetre; two panels whose coded targets share IDs disagree by the
# targets' placement, tens of mm. A scale outside [1/2, 2] is a unit, not a measurement.
SAME_PANEL_MM = 2.0
MAX_SCALE_RATIO = 2.0
SAME_SHAPE_RELATIVE = 0.05  # median residual / spread: one shape in another unit is ~1e-5


def _coded_pairs(ids_a: list[str], ids_b: list[str]) -> tuple[list[int], list[int]]:
    pos = {t: k for k, t in enumerate(ids_b)}
    pairs = [(i, pos[t]) for i, t in enumerate(ids_a) if not t.startswith("u") and t in pos]
    return [a for a, _ in pairs], [b for _, b in pairs]


def check_same_panel(
    a_xyz: np.ndarray,
    b_xyz: np.ndarray,
    a_ids: list[str],
    b_ids: list[str],
    a: str,
    b: str,
    any_scale: bool = False,
) -> None:
    """Refuse, by what was measured, two point sets (named ``a``, ``b``) that are not of one
    panel in one unit (``any_scale``: a scale-free set has no unit to check). Fewer than
    MIN_COMMON coded targets in common are left to `match_targets`' own message."""
    ia, ib = _coded_pairs(a_ids, b_ids)
    if len(ia) < MIN_COMMON:
        return
    agree = shape_agreement(a_xyz[ia], b_xyz[ib])
    if (
        not any_scale
        and agree.relative_residual <= SAME_SHAPE_RELATIVE
        and not (1 / MAX_SCALE_RATIO <= agree.scale <= MAX_SCALE_RATIO)
    ):
        raise InputError(
            f"{b}: its coordinates are {agree.scale:.4g} x those of {a} over the {len(ia)} "
            f"targets in common, in the same shape ({unit_hint(agree.scale)}); give them in mm"
        )
    if not agree.median_residual <= SAME_PANEL_MM or not (
        agree.relative_residual <= SAME_SHAPE_RELATIVE
    ):
        raise InputError(
            f"{a} and {b} are of different panels: their {len(ia)} common coded targets disagree "
            f"in shape by a median {agree.median_residual:.1f} mm after the best fit (one panel "
            f"measured twice agrees within {SAME_PANEL_MM:g} mm)"
        )


def _check_same_panel(runs: list[RunPoints]) -> None:
    first = runs[0]
    for r in runs[1:]:
        check_same_panel(
            first.points[_XYZ].to_numpy(),
            r.points[_XYZ].to_numpy(),
            _ids(first.points),
            _ids(r.points),
            f"run {first.run_id}",
            f"run {r.run_id}",
        )


def _ids(df: pd.DataFrame) -> list[str]:
    return df["target_id"].astype(str).tolist()


def scale_free(run: RunPoints) -> bool:
    """The run's scale is unknown (no scale bar or known distance): its size is nominal."""
    return str(run.flatness.get("scale")) == "unknown"


def compare_runs(store: Store, run_ids: list[str]) -> dict[str, Any]:
    """Contract 11, repeatability form, plus the per-run rows of Table 2 and per-target spread."""
    if len(set(run_ids)) != len(run_ids):
        raise InputError("compare: a run is given twice")
    return compare_loaded([load_run(store, r) for r in run_ids])


def compare_loaded(runs: list[RunPoints]) -> dict[str, Any]:
    """`compare_runs` on loaded runs. Aligned rigidly; by a 7-parameter similarity when the
    scale of any run is unknown (then lengths are in the first run's nominal units and each
    run's flatness is also given in them, scaled by its similarity scale)."""
    _check_same_panel(runs)
    similar = any(scale_free(r) for r in runs)
    rep = repeatability(
        [(_ids(r.points), r.points[_XYZ].to_numpy()) for r in runs], similarity=similar
    )
    flat = np.array([r.flatness["flatness_mm"] for r in runs])
    if similar:  # in the first run's units: only then are the values comparable
        flat = flat * rep.scales
    rows = [
        {
            "run_id": r.run_id,
            "flatness_mm": float(r.flatness["flatness_mm"]),
            "max_dev_mm": r.flatness.get("max_dev_mm"),
            "min_dev_mm": r.flatness.get("min_dev_mm"),
            "lsq_flatness_mm": r.flatness.get("lsq_flatness_mm"),
            "flatness_u_mm": r.flatness.get("flatness_u_mm"),
            "n_points": len(r.points),
            "scale": r.flatness.get("scale"),
            **({"flatness_in_first_run_units": float(f)} if similar else {}),
        }
        for r, f in zip(runs, flat, strict=True)
    ]
    per_target = [
        {"target_id": t, "sx_mm": float(s[0]), "sy_mm": float(s[1]), "sz_mm": float(s[2])}
        for t, s in zip(rep.target_ids, rep.per_target_std_mm, strict=True)
    ]
    return {
        "runs": rows,
        "flatness_std_mm": float(flat.std(ddof=1)),
        "flatness_range_mm": float(flat.max() - flat.min()),
        "n_common_targets": len(rep.target_ids),
        "coord_std_mm": [float(v) for v in rep.coord_std_mm],
        "coord_std_max_mm": [float(v) for v in rep.per_target_std_mm.max(axis=0)],
        "alignment": "similarity" if similar else "rigid",
        "units": (
            f"scale-free: run {runs[0].run_id}'s nominal units (scale unknown in "
            f"{', '.join(r.run_id for r in runs if scale_free(r))})"
            if similar
            else "mm"
        ),
        "scales": [float(v) for v in rep.scales],
        "rms_to_first_mm": [[float(v) for v in row] for row in rep.rms_to_first_mm],
        "matching": "coded targets by ID; uncoded ('u...') by position after a "
        + ("similarity" if similar else "rigid fit"),
        "per_target_std": per_target,
    }


def read_reference(path: Path) -> pd.DataFrame:
    """Reference CSV `target_id,x_mm,y_mm,z_mm[,sx_mm,sy_mm,sz_mm]`, or InputError."""
    if not path.is_file():
        raise InputError(f"{path}: reference file not found")
    try:
        ref = pd.read_csv(path, skipinitialspace=True, dtype={"target_id": str})
    except Exception as exc:  # pandas raises many types for a corrupt file
        raise InputError(f"{path}: cannot read ({type(exc).__name__})") from None
    missing = [c for c in ["target_id", *_XYZ] if c not in ref.columns]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}")
    for c in [*_XYZ, *[s for s in _SIG if s in ref.columns]]:
        values = pd.to_numeric(ref[c], errors="coerce")
        if not np.isfinite(values.to_numpy(dtype=float)).all():
            row = int(np.flatnonzero(~np.isfinite(values.to_numpy(dtype=float)))[0])
            raise InputError(f"{path}: column {c} row {row + 1} is not a finite number")
        ref[c] = values.astype(float)
        if c in _SIG and (ref[c] < 0).any():
            row = int(np.flatnonzero((ref[c] < 0).to_numpy())[0])
            raise InputError(
                f"{path}: column {c} row {row + 1} is negative ({ref[c].iloc[row]:g}); a sigma "
                "is >= 0"
            )
    ref["target_id"] = ref["target_id"].astype(str).str.strip()
    dup = sorted(set(ref["target_id"][ref["target_id"].duplicated()]))
    if dup:
        raise InputError(f"{path}: duplicate target ID(s) {', '.join(dup[:10])}")
    return ref


def _run_uncertainty(
    store: Store, run: RunPoints, rows: np.ndarray, params: UncertaintyParams
) -> float | None:
    pts = run.points.iloc[rows]
    xyz = pts[_XYZ].to_numpy()
    cov = read_points_covariance(
        run.ref.dir, lambda schema: store.read_table(run.ref, schema), _ids(pts)
    )
    if cov is not None:
        return flatness_uncertainty(xyz, params, covariance_mm2=cov).get().u_mm
    sig = pts[_SIG].to_numpy(dtype=float)
    if not np.isfinite(sig).all():
        return None
    return flatness_uncertainty(xyz, params, sigmas_mm=sig).get().u_mm


def compare_reference(
    store: Store, run_id: str, path: Path, params: UncertaintyParams
) -> dict[str, Any]:
    """Contract 11, reference form: rigid fit by ID (a similarity when the run's scale is
    unknown: its lengths, flatness and u are then brought to the reference's mm by the fitted
    scale), per-target differences, flatness of both."""
    run = load_run(store, run_id)
    similar = scale_free(run)
    ref = read_reference(path)
    run_ids = set(_ids(run.points))
    unknown = sorted(t for t in ref["target_id"] if not t.startswith("u") and t not in run_ids)
    if unknown:
        raise InputError(
            f"{path}: {len(unknown)} target ID(s) unknown to run {run_id}: {', '.join(unknown[:10])}"
        )
    check_same_panel(
        run.points[_XYZ].to_numpy(),
        ref[_XYZ].to_numpy(),
        _ids(run.points),
        ref["target_id"].tolist(),
        f"run {run_id}",
        f"reference {path}",
        any_scale=similar,
    )
    ri, pi = match_targets(
        ref["target_id"].tolist(),
        ref[_XYZ].to_numpy(),
        _ids(run.points),
        run.points[_XYZ].to_numpy(),
        what=f"run {run_id} vs {path.name}",
        similarity=similar,
    )
    ours = run.points.iloc[pi]
    theirs = ref.iloc[ri]
    fit = (fit_similarity if similar else fit_rigid)(ours[_XYZ].to_numpy(), theirs[_XYZ].to_numpy())
    # Flatness is datum-invariant but not scale-invariant: a scale-free run's in the
    # reference's mm is that of its points brought there by the fitted scale.
    mine = evaluate_flatness(fit.scale * ours[_XYZ].to_numpy(), FlatnessParams(method="lsq"))
    other = evaluate_flatness(theirs[_XYZ].to_numpy(), FlatnessParams(method="lsq"))
    u_run = _run_uncertainty(store, run, pi, params)
    u_run = None if u_run is None else fit.scale * u_run
    u_ref = None
    if all(c in ref.columns for c in _SIG):
        u_ref = (
            flatness_uncertainty(theirs[_XYZ].to_numpy(), params, sigmas_mm=theirs[_SIG].to_numpy())
            .get()
            .u_mm
        )
    u_c = None if u_run is None else float(np.hypot(u_run, u_ref or 0.0))
    diff = mine.flatness_mm - other.flatness_mm
    d = fit.residuals_mm
    return {
        "run_id": run_id,
        "reference": str(path),
        "n_common": len(pi),
        "n_reference": len(ref),
        "n_run": len(run.points),
        "alignment": "similarity" if similar else "rigid",
        "scale": float(fit.scale),
        "rmse_mm": [float(v) for v in fit.rmse_mm],
        "rmse_3d_mm": float(np.sqrt(np.mean(np.sum(d**2, axis=1)))),
        "flatness_mm": mine.flatness_mm,
        "reference_flatness_mm": other.flatness_mm,
        "difference_mm": diff,
        "flatness_u_mm": u_run,
        "reference_flatness_u_mm": u_ref,
        "difference_u_mm": u_c,
        "en": None if not u_c else abs(diff) / (2.0 * u_c),
        "rows": [
            {
                "detection": name,
                "flatness_mm": r.flatness_mm,
                "max_dev_mm": r.max_dev_mm,
                "min_dev_mm": r.min_dev_mm,
                "lsq_flatness_mm": r.lsq_flatness_mm,
            }
            for name, r in (("IVMP", mine), ("reference", other))
        ],
        "per_target": [
            {"target_id": t, "dx_mm": float(a), "dy_mm": float(b), "dz_mm": float(c)}
            for t, (a, b, c) in zip(theirs["target_id"], d, strict=True)
        ],
    }


def _qa_gates(store: Store, run_id: str) -> dict[str, bool]:
    """gate -> passed of the run's adjust stage QA table ({} when it has none)."""
    record = store.read_run(run_id)
    if "adjust" not in record.get("stages", {}):
        return {}
    path = Path(store.ref_from_run(record, "adjust").dir) / "qa.parquet"
    if not path.is_file():
        return {}
    qa = pd.read_parquet(path)
    return {str(g): bool(p) for g, p in zip(qa["gate"], qa["passed"], strict=True)}


def changes_from_parent(store: Store, parent_id: str, run_id: str, tolerances: Any) -> list[str]:
    """What moved between a run and its rerun beyond `tolerances` (flows.nightly_config
    NightlyTolerances), one line per named item; [] when nothing did."""
    old, new = load_run(store, parent_id), load_run(store, run_id)
    flags = []
    for key in ("flatness_mm", "lsq_flatness_mm"):
        a, b = old.flatness.get(key), new.flatness.get(key)
        if a is not None and b is not None and abs(b - a) > tolerances.flatness_mm:
            flags.append(
                f"{key} {a:.6f} -> {b:.6f} mm ({b - a:+.6f}, tolerance {tolerances.flatness_mm})"
            )
    ri, pi = match_targets(
        _ids(old.points), old.points[_XYZ].to_numpy(), _ids(new.points), new.points[_XYZ].to_numpy()
    )
    lost = len(old.points) - len(ri)
    if lost or len(new.points) != len(old.points):
        flags.append(
            f"targets {len(old.points)} -> {len(new.points)} ({lost} of the parent's unmatched)"
        )
    delta = new.points[_XYZ].to_numpy()[pi] - old.points[_XYZ].to_numpy()[ri]
    worst = np.abs(delta).max(axis=0) if len(delta) else np.zeros(3)
    for axis, w in zip("xyz", worst, strict=True):
        if w > tolerances.coordinate_mm:
            k = int(np.argmax(np.abs(delta[:, "xyz".index(axis)])))
            flags.append(
                f"{axis} of target {old.points['target_id'].iloc[ri[k]]} moved {w:.6f} mm"
                f" (largest; tolerance {tolerances.coordinate_mm})"
            )
    if tolerances.qa_gates:
        gates_old, gates_new = _qa_gates(store, parent_id), _qa_gates(store, run_id)
        for gate in sorted(set(gates_old) | set(gates_new)):
            a, b = gates_old.get(gate), gates_new.get(gate)
            if a != b:
                flags.append(f"QA gate {gate}: {_gate(a)} -> {_gate(b)}")
    return flags


def _gate(passed: bool | None) -> str:
    return "absent" if passed is None else "passed" if passed else "FAILED"
