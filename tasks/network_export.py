"""Export of a `network` run to AICON's formats (`.obc`, `.eor`, `.ior`, `.phc`).

COLMAP's camera models cannot express AICON's corrections (radial about r0 on the projected
reduced coordinates, affinity/shear), so a network run has no COLMAP export; the rig runs keep
theirs (`ivmp_core.photogrammetry.colmap_model`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.aicon_format import ImagePoints, format_eor, format_obc, format_phc
from ivmp_core.photogrammetry.photogrammetric_camera import format_ior
from tasks.storage.network_tables import camera_from_table
from tasks.storage.schemas import (
    NETWORK_IMAGE_POINTS,
    NETWORK_INTERIOR,
    NETWORK_POSES,
    NETWORK_RESIDUALS,
    POINTS3D,
)
from tasks.storage.store import Store


def export_aicon(store: Store, record: dict[str, Any], out: Path) -> list[Path]:
    """Write `<stem>.obc/.eor/.ior/.phc` of the run's `network_adjust` stage into ``out``."""
    if "network_adjust" not in record.get("stages", {}):
        raise InputError(f"run {record.get('run_id')}: no network_adjust stage to export")
    if out.exists() and not out.is_dir():
        raise InputError(f"--export {out}: is a file, not a directory")
    out.mkdir(parents=True, exist_ok=True)
    ref = store.ref_from_run(record, "network_adjust")
    imp = store.ref_from_run(record, "network_import")
    stem = Path(json.loads((Path(imp.dir) / "files.json").read_text())["phc"]).stem
    pts = store.read_table(ref, POINTS3D)
    res = store.read_table(ref, NETWORK_RESIDUALS)
    rays = res[res["used"]].groupby("point_id").size()
    obc = format_obc(
        pts["target_id"].astype(int).to_numpy(),
        pts[["x_mm", "y_mm", "z_mm"]].to_numpy(float),
        pts[["sx_mm", "sy_mm", "sz_mm"]].to_numpy(float),
        rays.reindex(pts["target_id"].astype(int)).fillna(0).to_numpy(int),
    )
    interior = store.read_table(ref, NETWORK_INTERIOR)
    free = tuple(interior.loc[interior["free"], "parameter"])
    camera = camera_from_table(interior, free)
    poses = store.read_table(ref, NETWORK_POSES)
    poses = poses[poses["oriented"]]
    p6 = poses[["x0_mm", "y0_mm", "z0_mm", "omega_deg", "phi_deg", "kappa_deg"]].to_numpy(
        float, copy=True
    )
    p6[:, 3:] = np.deg2rad(p6[:, 3:])
    eor = format_eor(poses["image_id"].to_numpy(), camera.camera_id, p6)
    obs_df = store.read_table(imp, NETWORK_IMAGE_POINTS)
    merged = res.merge(obs_df, on=["image_id", "point_id"], how="left")
    obs = ImagePoints(
        merged["image_id"].to_numpy(np.int64),
        merged["point_id"].to_numpy(np.int64),
        merged["camera_id"].to_numpy(np.int64),
        merged[["x_mm", "y_mm"]].to_numpy(float),
        merged["line"].to_numpy(int),
    )
    summary = json.loads((Path(ref.dir) / "summary.json").read_text())
    phc = format_phc(obs, summary["sigma_image_mm"], merged[["vx_mm", "vy_mm"]].to_numpy(float))
    written = []
    for ext, text in (("obc", obc), ("eor", eor), ("ior", format_ior([camera])), ("phc", phc)):
        path = out / f"{stem}.{ext}"
        path.write_text(text)
        written.append(path)
    return written
