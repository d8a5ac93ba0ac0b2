"""The adjustment's audit tables: per-observation residuals, rejected observations, QA gates.

QA gates (``qa`` rows: gate, value, limit, unit, passed, detail) — each a check a metrology
engineer signs off, recorded rather than raised so that a failed run is still inspectable:
sigma0 (a posteriori, against the stated sigma_px), RMS reprojection, rejected fraction, each
scale bar against its certificate, the weakest point's ray count, targets that could not be
adjusted, unregistered stations, and the rig tie (the assistant's relative pose unchanged when
the rig is not refined).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pandas as pd

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, Rig
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.network import Network, residuals_px

RESIDUAL_COLUMNS = (
    "obs_index",
    "image_id",
    "target_id",
    "du_px",
    "dv_px",
    "residual_px",
    "sigma_px",
    "used",
    "eccentricity_du_px",
    "eccentricity_dv_px",
)
REJECTED_COLUMNS = (
    "obs_index",
    "image_id",
    "target_id",
    "u_px",
    "v_px",
    "residual_px",
    "sigma_px",
    "iteration",
    "reason",
)
QA_COLUMNS = ("gate", "value", "limit", "unit", "passed", "detail")


def check_rig_fits_images(rig: Rig, images: pd.DataFrame) -> None:
    """Raise `InputError` when the calibration's image size differs from the images'."""
    if not {"width_px", "height_px", "camera"} <= set(images.columns):
        return
    for cam in CAMERAS:
        intr = rig.intrinsics(cam)
        sizes = images.loc[images["camera"] == cam, ["width_px", "height_px"]].drop_duplicates()
        for w, h in sizes.itertuples(index=False):
            if (int(w), int(h)) != (intr.width_px, intr.height_px):
                raise InputError(
                    f"the calibration's {cam} camera is {intr.width_px} x {intr.height_px} px "
                    f"but its images are {int(w)} x {int(h)} px: a calibration of another camera?"
                )


def surface_min_rays(
    qa: pd.DataFrame, points3d: pd.DataFrame, on_surface: np.ndarray, params: AdjustParams
) -> pd.DataFrame:
    """``qa`` with the min-rays gate counted over the surface targets only, and the targets off
    the surface (a raised fixture, left out of the flatness) in a row of their own that says
    their fewest rays and does not fail the run: a 2-ray fixture target is weakly determined,
    but it measures nothing the result uses.

    ``on_surface``: (N,) bool in ``points3d`` row order (`surface_membership.select_surface`)."""
    on = np.asarray(on_surface, dtype=bool)
    n_obs = points3d["n_obs"].to_numpy()
    rows = qa.to_dict("records")
    at = next((i for i, r in enumerate(rows) if r["gate"] == "min_rays_per_point"), len(rows))
    rows = rows[:at] + rows[at + 1 :]
    gate = params.min_rays_gate
    least = int(n_obs[on].min()) if on.any() else 0
    new = [
        dict(
            gate="min_rays_per_point",
            value=float(least),
            limit=float(gate),
            unit="rays",
            passed=least >= gate,
            detail="fewest observations of a target on the surface (limit is a minimum)",
        )
    ]
    if (~on).any():
        off = points3d.loc[~on, ["target_id", "n_obs"]].sort_values("n_obs")
        weak = off[off["n_obs"] < gate]["target_id"].astype(str).tolist()
        new.append(
            dict(
                gate="min_rays_off_surface",
                value=float(off["n_obs"].iloc[0]),
                limit=float(gate),
                unit="rays",
                passed=True,
                detail=f"{len(off)} target(s) off the surface, not in the flatness, not gated"
                + (f"; below {gate} rays: {', '.join(weak)}" if weak else ""),
            )
        )
    return pd.DataFrame(rows[:at] + new + rows[at:], columns=list(QA_COLUMNS))


def residual_table(
    net: Network,
    model_obs: pd.DataFrame,
    observations: pd.DataFrame,
    tracks: pd.DataFrame,
    excluded: dict[int, dict[str, Any]],
    targets: list[str],
    stations: list[int],
    images: pd.DataFrame,
    eccentricity_px: np.ndarray | None = None,
) -> pd.DataFrame:
    """RESIDUAL_COLUMNS for every used observation and every rejected one whose target and
    station are in the final network (residual at the final state; NaN otherwise).

    ``eccentricity_px``: (n, 2) correction subtracted from each used observation (None: none);
    a rejected observation's residual is of its point as measured."""
    r = residuals_px(net)
    ecc = np.zeros((len(r), 2)) if eccentricity_px is None else eccentricity_px
    used = pd.DataFrame(
        {
            "obs_index": model_obs["obs_index"].to_numpy(dtype=np.int64),
            "image_id": model_obs["image_id"].to_numpy(),
            "target_id": model_obs["target_id"].to_numpy(),
            "du_px": r[:, 0],
            "dv_px": r[:, 1],
            "sigma_px": net.sigma,
            "used": True,
            "eccentricity_du_px": ecc[:, 0],
            "eccentricity_dv_px": ecc[:, 1],
        }
    )
    ex = np.array(sorted(excluded), dtype=np.int64)
    target_of = dict(zip(tracks["obs_index"], tracks["target_id"].astype(str), strict=True))
    img = images.set_index("image_id")
    rows = observations.iloc[ex]
    rej = pd.DataFrame(
        {
            "obs_index": ex,
            "image_id": rows["image_id"].to_numpy(),
            "target_id": [target_of[int(i)] for i in ex],
            "du_px": np.nan,
            "dv_px": np.nan,
            "sigma_px": rows["sigma_px"].to_numpy(dtype=float),
            "used": False,
            "eccentricity_du_px": np.nan,
            "eccentricity_dv_px": np.nan,
        }
    )
    point_of = {t: i for i, t in enumerate(targets)}
    frame_of = {s: i for i, s in enumerate(stations)}
    st = img.loc[rej["image_id"], "station_id"].to_numpy(dtype=np.int64) if len(rej) else []
    ok = np.array(
        [t in point_of and int(s) in frame_of for t, s in zip(rej["target_id"], st, strict=True)],
        dtype=bool,
    )
    if ok.any():
        cams = img.loc[rej["image_id"][ok], "camera"].to_numpy()
        sub = replace(
            net,
            frame=np.array([frame_of[int(s)] for s in np.asarray(st)[ok]], dtype=np.int64),
            camera=(cams == "assistant").astype(np.int64),
            point=np.array([point_of[t] for t in rej["target_id"][ok]], dtype=np.int64),
            uv=rows[["u_px", "v_px"]].to_numpy(dtype=float)[ok],
            sigma=rej["sigma_px"].to_numpy()[ok],
        )
        d = residuals_px(sub)
        rej.loc[ok, "du_px"] = d[:, 0]
        rej.loc[ok, "dv_px"] = d[:, 1]
    out = pd.concat([used, rej], ignore_index=True) if len(rej) else used
    out["residual_px"] = np.hypot(out["du_px"], out["dv_px"])
    out = out.sort_values("obs_index").reset_index(drop=True)
    return out[list(RESIDUAL_COLUMNS)].astype({"used": bool})


def rejected_table(
    observations: pd.DataFrame, excluded: dict[int, dict[str, Any]], residuals: pd.DataFrame
) -> pd.DataFrame:
    """REJECTED_COLUMNS, one row per rejected observation with the round and reason."""
    if not excluded:
        return pd.DataFrame(
            {
                c: pd.Series(dtype=t)
                for c, t in zip(
                    REJECTED_COLUMNS,
                    (
                        "int64",
                        "str",
                        "str",
                        "float64",
                        "float64",
                        "float64",
                        "float64",
                        "int64",
                        "str",
                    ),
                    strict=True,
                )
            }
        )
    ex = pd.DataFrame(list(excluded.values()))
    res = residuals.set_index("obs_index")
    rows = observations.iloc[ex["obs_index"].to_numpy()]
    out = pd.DataFrame(
        {
            "obs_index": ex["obs_index"].to_numpy(dtype=np.int64),
            "image_id": rows["image_id"].to_numpy(),
            "target_id": res.loc[ex["obs_index"], "target_id"].to_numpy(),
            "u_px": rows["u_px"].to_numpy(dtype=float),
            "v_px": rows["v_px"].to_numpy(dtype=float),
            "residual_px": res.loc[ex["obs_index"], "residual_px"].to_numpy(dtype=float),
            "sigma_px": rows["sigma_px"].to_numpy(dtype=float),
            "iteration": ex["iteration"].to_numpy(dtype=np.int64),
            "reason": ex["reason"].astype(str).to_numpy(),
        }
    )
    return out.sort_values("obs_index").reset_index(drop=True)


def _rig_tie(calibrated: Rig, final: Rig) -> tuple[float, float]:
    """Change of ``assistant_from_main``: translation (mm) and rotation angle (deg)."""
    d = final.assistant_from_main @ np.linalg.inv(calibrated.assistant_from_main)
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    return float(np.linalg.norm(d[:3, 3])), float(angle)


def qa_table(
    params: AdjustParams,
    summary: dict[str, Any],
    net: Network,
    residuals: pd.DataFrame,
    bars: pd.DataFrame,
    points3d: pd.DataFrame,
    poses: pd.DataFrame,
    points: pd.DataFrame,
    calibrated: Rig,
    final: Rig,
) -> pd.DataFrame:
    """QA_COLUMNS rows; see the module docstring."""
    rows: list[tuple[str, float, float, str, bool, str]] = []
    s0 = float(summary["sigma0"])
    rows.append(
        (
            "sigma0",
            s0,
            params.sigma0_max,
            "1",
            bool(params.sigma0_min <= s0 <= params.sigma0_max),
            f"a posteriori over the stated sigma_px; accepted {params.sigma0_min:g}-"
            f"{params.sigma0_max:g}",
        )
    )
    used = residuals[residuals["used"]]
    rms = float(np.sqrt(np.mean(used["du_px"] ** 2 + used["dv_px"] ** 2) / 2.0))
    rows.append(
        ("rms_reprojection_px", rms, params.max_rms_px, "px", rms <= params.max_rms_px, "per axis")
    )
    n_rej = int(summary["n_rejected"])
    frac = n_rej / max(n_rej + len(used), 1)
    rows.append(
        (
            "rejected_fraction",
            frac,
            params.max_rejected_fraction,
            "1",
            frac <= params.max_rejected_fraction,
            f"{n_rej} of {n_rej + len(used)} matched observations",
        )
    )
    if bars.empty and params.refine_sensor_from_rig:
        # Nothing fixes the scale and nothing claims to: said, not failed (lengths are relative).
        rows.append(
            (
                "scale",
                float("nan"),
                float("nan"),
                "",
                True,
                "scale unknown: no scale bar or known distance given; lengths and flatness are "
                "scale-free relative values",
            )
        )
    elif bars.empty:
        rows.append(("scale_bars", 0.0, 1.0, "bars", False, "no scale-bar certificate given"))
    for b in bars.to_dict("records"):
        detail = str(b["detail"]) or (
            f"length {b['length_mm']:.4f} vs certified {b['certified_length_mm']:.4f} mm"
        )
        rows.append(
            (
                f"bar_{b['bar_id']}_residual_mm",
                float(b["residual_mm"]),
                float(b["limit_mm"]),
                "mm",
                bool(b["passed"]),
                detail,
            )
        )
    if params.refine_sensor_from_rig and not bars.empty:
        ok = not str(summary["scale_source"]).startswith("NONE")
        rows.append(
            (
                "scale_from_bars_ppm",
                (float(summary["scale_factor"]) - 1.0) * 1e6,
                float("nan"),
                "ppm",
                ok,
                str(summary["scale_source"]),
            )
        )
    min_rays = int(points3d["n_obs"].min()) if len(points3d) else 0
    rows.append(
        (
            "min_rays_per_point",
            float(min_rays),
            float(params.min_rays_gate),
            "rays",
            min_rays >= params.min_rays_gate,
            "fewest observations of a panel target (limit is a minimum)",
        )
    )
    bar_ends = set(bars["target_id_a"]) | set(bars["target_id_b"])
    wanted = [t for t in points["target_id"].astype(str) if t not in bar_ends]
    missing = sorted(set(wanted) - set(points3d["target_id"]))
    rows.append(
        (
            "targets_not_adjusted",
            float(len(missing)),
            0.0,
            "targets",
            not missing,
            ", ".join(missing[:20]) + (" ..." if len(missing) > 20 else ""),
        )
    )
    reg = (
        poses["registered"].astype(bool) if "registered" in poses else pd.Series(True, poses.index)
    )
    lost = sorted(
        set(poses["station_id"].astype(int)) - set(int(s) for s in poses["station_id"][reg])
    )
    rows.append(
        (
            "unregistered_stations",
            float(len(lost)),
            0.0,
            "stations",
            not lost,
            ", ".join(str(s) for s in lost),
        )
    )
    dt, dr = _rig_tie(calibrated, final)
    refined = params.refine_sensor_from_rig
    rows.append(
        (
            "rig_tie_mm",
            dt,
            float("nan") if refined else 1e-6,
            "mm",
            True if refined else dt <= 1e-6,
            "assistant_from_main refined (free)" if refined else "calibrated relative pose held",
        )
    )
    rows.append(
        (
            "rig_tie_deg",
            dr,
            float("nan") if refined else 1e-6,
            "deg",
            True if refined else dr <= 1e-6,
            "",
        )
    )
    df = pd.DataFrame(rows, columns=list(QA_COLUMNS))
    return df.astype({"value": float, "limit": float, "passed": bool})
