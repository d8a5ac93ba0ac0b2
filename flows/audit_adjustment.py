"""`ivmp audit RUN --recompute`: the adjustment's residuals and sigma0 from its stored inputs.

A hostile or careless edit that rewrites `residuals.parquet` (e.g. every residual set to 0)
together with its manifest passes the hash checks. The residuals are recomputed instead:

- for every used observation of a panel target, observed centre (the extract stage's
  `observations.parquet`, the row `obs_index` names) minus the stored eccentricity correction
  minus the projection of the adjusted point (`points3d`) through the adjusted station pose
  (`adjusted_poses`) and the rig the adjustment used (`adjust_summary.json`'s `rig_used`),
  with the camera of the image (acquire's `images.parquet`); must equal du, dv to 1e-6 px;
- `residual_px` must be the length of (du, dv);
- sigma0 = sqrt(sum of squared whitened residuals / redundancy) over the used observations (each
  (du, dv) over sigma_px, through the extraction's centre covariance shape when the adjustment
  used anisotropic weights, as `network.observation_shapes` does) must
  equal the summary's sigma0 and the QA table's sigma0 gate value (when the summary records
  the redundancy; runs stored before it did are checked for the first two only).

- the covariance's scale: per target, the trace of its stored 3 x 3 block against sigma0^2 x
  the trace of (J^T W J)^-1 from the target's own rays with the adjusted poses held exact; pose
  uncertainty only adds to the latter, so the median ratio must be >= COVARIANCE_RATIO_MIN.

Not covered (docs/audit.md): observations of scale-bar end targets (their points are not in
`points3d`), and the covariance itself beyond its scale (recomputing it is a second
adjustment; its diagonal is checked against the points' sigmas in flows.audit_uncertainty).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ivmp_core.geometry.camera_model import Rig
from ivmp_core.photogrammetry.network import observation_shapes
from ivmp_core.photogrammetry.rays import project_px
from tasks.storage.covariance_table import (
    covariance_variances,
    read_points_covariance,
    stored_covariance_path,
)
from tasks.storage.schemas import ADJUSTED_POSES, POINTS3D, QA, RESIDUALS
from tasks.storage.stage_outputs import stage_inputs
from tasks.storage.store import Store

RESIDUAL_TOL_PX = 1e-6
# Median over the targets of trace(stored covariance) / trace(own-rays covariance x sigma0^2):
# pose uncertainty only adds, measured 1.6-17 (median 3.1) on a rendered quick demo; a
# covariance scaled by 0.01 gives ~0.03.
COVARIANCE_RATIO_MIN = 0.5
SIGMA0_REL_TOL = 1e-6


def _rig_from_world(poses: Any) -> dict[int, np.ndarray]:
    out = {}
    for row in poses.itertuples():
        if not np.isfinite(row.qw):
            continue
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat([row.qx, row.qy, row.qz, row.qw]).as_matrix()
        m[:3, 3] = [row.tx_mm, row.ty_mm, row.tz_mm]
        out[int(row.station_id)] = m
    return out


def recomputed_residuals(
    residuals: Any, observations: Any, images: Any, poses: Any, points: Any, rig: Rig
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, (m, 2) du, dv) recomputed for the used residual rows of points3d targets."""
    point_of = {
        t: p
        for t, p in zip(
            points["target_id"].astype(str),
            points[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float),
            strict=True,
        )
    }
    img = images.set_index("image_id")
    rig_from_world = _rig_from_world(poses)
    rows, out = [], []
    for k, r in enumerate(residuals.itertuples()):
        if not r.used or str(r.target_id) not in point_of:
            continue
        station = int(img.at[r.image_id, "station_id"])
        if station not in rig_from_world:
            continue
        camera = str(img.at[r.image_id, "camera"])
        cam_from_world = rig.cam_from_rig(camera) @ rig_from_world[station]
        uv = project_px(point_of[str(r.target_id)], cam_from_world, rig.intrinsics(camera))[0]
        obs = observations.iloc[int(r.obs_index)]
        rows.append(k)
        out.append(
            (
                obs.u_px - r.eccentricity_du_px - uv[0],
                obs.v_px - r.eccentricity_dv_px - uv[1],
            )
        )
    return np.asarray(rows, dtype=int), np.asarray(out, dtype=float).reshape(-1, 2)


def weighted_chi2(used: Any, observations: Any, anisotropic: bool) -> float:
    """Sum of squared whitened residuals, as the adjustment weighs them: each (du, dv) over its
    sigma_px and, with anisotropic weights, through the extraction's centre covariance shape
    (`network.observation_shapes`)."""
    r = used[["du_px", "dv_px"]].to_numpy(dtype=float)
    sigma = used["sigma_px"].to_numpy(dtype=float)
    w = r / sigma[:, None]
    if anisotropic:
        obs = observations.iloc[used["obs_index"].to_numpy(dtype=int)]
        c = obs[["cov_uu_px2", "cov_uv_px2", "cov_vv_px2"]].to_numpy(dtype=float)
        cov = np.stack([np.stack([c[:, 0], c[:, 1]], 1), np.stack([c[:, 1], c[:, 2]], 1)], 1)
        w = np.einsum("nij,nj->ni", observation_shapes(cov, sigma), w)
    return float((w**2).sum())


def point_only_traces(
    used: Any, observations: Any, images: Any, poses: Any, points: Any, rig: Rig, aniso: bool
) -> np.ndarray:
    """(P,) trace of (J^T W J)^-1, mm^2 per unit sigma0^2, of each points3d target from its own
    used observations with the adjusted poses held exact (NaN: fewer than 2 rays)."""
    point_of = {t: i for i, t in enumerate(points["target_id"].astype(str))}
    xyz = points[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
    img = images.set_index("image_id")
    rig_from_world = _rig_from_world(poses)
    normal = np.zeros((len(xyz), 3, 3))
    rows = used[used["target_id"].astype(str).isin(point_of)]
    for image_id, g in rows.groupby("image_id"):
        station, camera = int(img.at[image_id, "station_id"]), str(img.at[image_id, "camera"])
        if station not in rig_from_world:
            continue
        cam_from_world = rig.cam_from_rig(camera) @ rig_from_world[station]
        idx = np.array([point_of[str(t)] for t in g["target_id"]])
        jac = np.zeros((len(idx), 2, 3))
        for k in range(3):  # central differences, 0.01 mm: the projection is smooth there
            d = np.eye(3)[k] * 0.01
            plus = project_px(xyz[idx] + d, cam_from_world, rig.intrinsics(camera))
            minus = project_px(xyz[idx] - d, cam_from_world, rig.intrinsics(camera))
            jac[:, :, k] = (plus - minus) / 0.02
        sigma = g["sigma_px"].to_numpy(dtype=float)
        if aniso:
            c = observations.iloc[g["obs_index"].to_numpy(dtype=int)][
                ["cov_uu_px2", "cov_uv_px2", "cov_vv_px2"]
            ].to_numpy(dtype=float)
            cov = np.stack([np.stack([c[:, 0], c[:, 1]], 1), np.stack([c[:, 1], c[:, 2]], 1)], 1)
            jac = np.einsum("nij,njk->nik", observation_shapes(cov, sigma), jac)
        jac /= sigma[:, None, None]
        np.add.at(normal, idx, np.einsum("nji,njk->nik", jac, jac))
    out = np.full(len(xyz), np.nan)
    for i, n in enumerate(normal):
        if np.isfinite(n).all() and np.linalg.cond(n) < 1e12:
            out[i] = float(np.trace(np.linalg.inv(n)))
    return out


def adjustment_problems(store: Store, run: dict[str, Any]) -> list[str]:
    if "adjust" not in run.get("stages", {}):
        return []
    ref = store.ref_from_run(run, "adjust")
    manifest = store.read_manifest(ref)
    inputs = {n: store.ref_from_run(run, n) for n in manifest.get("inputs", {})}
    res_path = Path(ref.dir) / f"{RESIDUALS.name}.parquet"
    residuals = store.read_table(ref, RESIDUALS)
    summary = json.loads((Path(ref.dir) / "adjust_summary.json").read_text())
    problems = []
    used = residuals[residuals["used"].astype(bool)]
    length = np.hypot(used["du_px"], used["dv_px"])
    bad = ~np.isclose(used["residual_px"], length, rtol=1e-9, atol=1e-12)
    if bad.any():
        problems.append(
            f"{res_path}: residual_px is not the length of (du_px, dv_px) in {int(bad.sum())} row(s)"
        )
    observations, images = stage_inputs(store, inputs)
    rows, fresh = recomputed_residuals(
        residuals,
        observations,
        images,
        store.read_table(ref, ADJUSTED_POSES),
        store.read_table(ref, POINTS3D),
        Rig.model_validate(summary["rig_used"]),
    )
    if len(rows):
        stored = residuals[["du_px", "dv_px"]].to_numpy(dtype=float)[rows]
        off = np.abs(stored - fresh).max(axis=1)
        wrong = ~(off <= RESIDUAL_TOL_PX)
        if wrong.any():
            k = int(np.flatnonzero(wrong)[0])
            r = residuals.iloc[rows[k]]
            problems.append(
                f"{res_path}: {int(wrong.sum())} of {len(rows)} residual(s) do not reproduce from "
                f"the observations, adjusted poses and points (first obs {int(r.obs_index)}, "
                f"image {r.image_id}: stored ({stored[k, 0]:.6g}, {stored[k, 1]:.6g}) px, "
                f"recomputed ({fresh[k, 0]:.6g}, {fresh[k, 1]:.6g}) px)"
            )
    cov_path = stored_covariance_path(ref.dir)
    s0 = summary.get("sigma0")
    if cov_path is not None and s0 is not None and np.isfinite(s0):
        points = store.read_table(ref, POINTS3D)
        aniso = bool(
            (manifest.get("parameters") or {}).get("adjust", {}).get("anisotropic_weights", True)
        )
        alone = s0**2 * point_only_traces(
            used, observations, images, store.read_table(ref, ADJUSTED_POSES), points,
            Rig.model_validate(summary["rig_used"]), aniso,
        )  # fmt: skip
        cov = read_points_covariance(
            ref.dir,
            lambda schema: store.read_table(ref, schema),
            points["target_id"].astype(str).tolist(),
        )
        assert cov is not None  # cov_path exists
        full = covariance_variances(cov).sum(axis=1)
        ratio = float(np.nanmedian(full / alone))
        if not ratio >= COVARIANCE_RATIO_MIN:
            problems.append(
                f"{cov_path}: the covariance is {ratio:.3g} x (median over the targets) what the "
                f"points' own rays and sigma0 imply with the poses held exact; it cannot be less "
                f"than ~1 (measured 1.6-17, median 3.1, on a rendered run): understated?"
            )
    redundancy = summary.get("redundancy")
    if redundancy and s0 is not None and np.isfinite(s0):
        anisotropic = bool(
            (manifest.get("parameters") or {}).get("adjust", {}).get("anisotropic_weights", True)
        )
        chi2 = weighted_chi2(used, observations, anisotropic)
        s0_fresh = float(np.sqrt(chi2 / redundancy))
        if abs(s0_fresh - s0) > SIGMA0_REL_TOL * max(s0, s0_fresh):
            problems.append(
                f"{Path(ref.dir) / 'adjust_summary.json'}: sigma0 {s0!r} stored, the stored "
                f"residuals give {s0_fresh!r} (redundancy {redundancy})"
            )
        qa = store.read_table(ref, QA)
        gate = qa.loc[qa["gate"] == "sigma0", "value"]
        if len(gate) and abs(float(gate.iloc[0]) - s0_fresh) > SIGMA0_REL_TOL * s0_fresh:
            problems.append(
                f"{Path(ref.dir) / 'qa.parquet'}: sigma0 gate value {float(gate.iloc[0])!r}, the "
                f"stored residuals give {s0_fresh!r}"
            )
    return problems
