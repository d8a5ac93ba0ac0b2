"""Station registration from coded targets (paper section 3.2), planar-safe.

A coded target's ID is its correspondence across images, and the rig is calibrated, so no
essential/fundamental/homography model is needed (those degenerate on a planar field): the
station that sees the most coded targets in both cameras is triangulated from its calibrated
pair and defines the world frame (its rig frame; metric, because the baseline is; when its
coded targets do not fit the rig while at least as many stations' do, the best of those starts
instead and it is registered like any other); the station
with the most already-triangulated coded targets is registered next with pycolmap's
generalized absolute pose (both cameras at once, LO-RANSAC + refinement); its new coded
targets are triangulated; repeat. A station seeing too few coded targets for RANSAC but at
least two in both cameras is registered afterwards against every known point, uncoded ones
included (`ivmp_core.photogrammetry.guided_registration`).
Each station that stays unregistered keeps its reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pycolmap

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import Rig
from ivmp_core.photogrammetry.colmap_rig import (
    rig_to_colmap,
    rigid_from_colmap,
    rigid_to_colmap,
    to_colmap_pixels,
)
from ivmp_core.photogrammetry.rays import (
    UNCODED,
    Poses,
    Triangulated,
    Views,
    cams_from_world,
    reprojection_px,
    triangulate_robust,
)
from ivmp_core.photogrammetry.reconstruct_params import ReconstructParams


@dataclass
class Registration:
    """Registered stations and coded points (world = the first station's rig frame, mm).

    ``poses`` station -> rig_from_world 4x4; ``method`` / ``n_inliers`` per registered station;
    ``reasons`` per station that is not registered; ``coded_points`` code -> (3,) mm;
    ``coded_used`` (N,) bool coded rows that support their point; ``rejected`` row -> reason
    for coded rows that do not; ``first_station``; ``first_skipped``: the station that would
    have started (most coded targets in both cameras) when its rig fit failed and another
    started instead, with its fit RMS (px); ``rig_fit_rms_px`` of the first station;
    ``pairing_suspects`` station -> its rig fit RMS (px) for the later stations whose coded
    targets (most of them, not one misread) do not fit the rig while most stations do: their
    images may be mispaired, registered or not; ``pairing_hint`` says so in one line.
    """

    poses: Poses
    method: dict[int, str]
    n_inliers: dict[int, int]
    reasons: dict[int, str]
    coded_points: dict[int, np.ndarray]
    coded_used: np.ndarray
    rejected: dict[int, str] = field(default_factory=dict)
    first_station: int = -1
    first_skipped: dict[int, float] = field(default_factory=dict)  # station -> its rig fit px
    rig_fit_rms_px: float = float("nan")
    pairing_suspects: dict[int, float] = field(default_factory=dict)
    pairing_hint: str | None = None  # one line naming them, their RMS and what may be wrong


class PoseSolver:
    """pycolmap's generalized absolute pose for our rig (cameras built once)."""

    def __init__(self, rig: Rig, params: ReconstructParams) -> None:
        colmap = rig_to_colmap(rig)
        self.cameras = [colmap.cameras["main"], colmap.cameras["assistant"]]
        self.cams_from_rig = [pycolmap.Rigid3d(), rigid_to_colmap(rig.assistant_from_main)]
        self.params = params

    def pose(
        self, views: Views, rows: np.ndarray, points: np.ndarray, seed: int
    ) -> tuple[np.ndarray | None, np.ndarray]:
        """rig_from_world (4x4) or None, and the inlier mask (M,) of rows."""
        p = self.params
        ransac = pycolmap.RANSACOptions(
            max_error=p.ransac_max_error_px,
            confidence=p.ransac_confidence,
            min_num_trials=p.ransac_min_trials,
            max_num_trials=p.ransac_max_trials,
            random_seed=int(seed),
        )
        refine = pycolmap.AbsolutePoseRefinementOptions(
            refine_focal_length=False, refine_extra_params=False
        )
        res = pycolmap.estimate_and_refine_generalized_absolute_pose(
            to_colmap_pixels(views.uv_px[rows]),
            np.asarray(points, dtype=float),
            views.camera[rows].tolist(),
            self.cams_from_rig,
            self.cameras,
            ransac,
            refine,
        )
        if res is None:
            return None, np.zeros(len(rows), dtype=bool)
        return rigid_from_colmap(res["rig_from_world"]), np.asarray(res["inlier_mask"], bool)


def triangulate_codes(
    views: Views,
    rows: np.ndarray,
    rig: Rig,
    poses: Poses,
    min_angle_deg: float,
    limit_px: float = np.inf,
) -> tuple[dict[int, np.ndarray], Triangulated, np.ndarray]:
    """code -> point from the given coded rows (registered images only; rows above
    ``limit_px`` dropped one by one, see `triangulate_robust`), the triangulation and the
    rows it used (M,)."""
    cfw = cams_from_world(views, rig, poses)
    rows = rows[np.isin(views.image[rows], list(cfw))]
    codes, group = np.unique(views.code[rows], return_inverse=True)
    tri = triangulate_robust(views, rows, group, len(codes), rig, cfw, limit_px, min_angle_deg)
    return {int(c): tri.points[k] for k, c in enumerate(codes) if tri.ok[k]}, tri, rows


def _rms(res: np.ndarray) -> float:
    return float(np.sqrt(np.nanmean((res**2).sum(axis=1)))) if len(res) else float("nan")


@dataclass(frozen=True)
class _StereoFit:
    """One station's coded targets triangulated by the rig alone, and how well they reproject."""

    rows: np.ndarray  # (M,) observation rows used
    points: dict[int, np.ndarray]  # code -> (3,) point, mm, in the station's rig frame
    rms_px: float
    sigma_px: float
    limit_px: float
    median_px: float  # median residual length: a misread code or two leave it small


def _stereo_fit(
    views: Views, coded: np.ndarray, codes: np.ndarray, s: int, rig: Rig, params: ReconstructParams
) -> _StereoFit:
    rows = coded[(views.station[coded] == s) & np.isin(views.code[coded], codes)]
    poses: Poses = {s: np.eye(4)}
    points, _, _ = triangulate_codes(views, rows, rig, poses, 0.0)
    cfw = cams_from_world(views, rig, poses)
    res = reprojection_px(
        views, rows, np.array([points[int(c)] for c in views.code[rows]]), rig, cfw
    )
    sigma = float(np.median(views.sigma_px[rows]))
    limit = max(params.rig_fit_min_px, params.rig_fit_sigma_factor * sigma)
    median = float(np.nanmedian(np.linalg.norm(res, axis=1))) if len(res) else float("nan")
    return _StereoFit(rows, points, _rms(res), sigma, limit, median)


def register_coded(
    views: Views, rig: Rig, params: ReconstructParams, rough_rig: bool = False
) -> Registration:
    """Register every station that its coded targets alone can place (see the module doc).

    ``rough_rig``: the rig is a first estimate (a self-calibration's nominal intrinsics without
    distortion and the stations' mean relative pose), whose fits are all off by tenths of a
    pixel: a station's fit limit is then at least ``rough_rig_fit_factor`` times the stations'
    median fit RMS, and no pairing is suspected from the fits (the relative pose's own
    per-station test has judged the pairs).

    Raises InputError when there are no coded targets, when no station sees enough of them in
    both cameras, or when the rig does not fit the first station's observations.
    """
    coded = np.flatnonzero(views.code != UNCODED)
    if len(coded) == 0:
        raise InputError("no coded targets in the observations: stations cannot be registered")
    # A code read twice in one image (a doubled detection, a misread): no guess which is it.
    key = views.image[coded] * (int(views.code.max()) + 1) + views.code[coded]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    twice = coded[counts[inv] > 1]
    coded = coded[counts[inv] == 1]
    station = views.station
    both: dict[int, np.ndarray] = {}
    for s in views.stations.tolist():
        rows = coded[station[coded] == s]
        per_cam = [set(views.code[rows[views.camera[rows] == c]].tolist()) for c in (0, 1)]
        both[s] = np.array(sorted(per_cam[0] & per_cam[1]), dtype=np.int64)
    first = max(views.stations.tolist(), key=lambda s: (len(both[s]), -s))
    if len(both[first]) < params.min_first_station_targets:
        raise InputError(
            f"no station sees {params.min_first_station_targets} coded targets in both cameras "
            f"(best: station {first} with {len(both[first])})"
        )
    fits = {
        s: _stereo_fit(views, coded, both[s], s, rig, params)
        for s in views.stations.tolist()
        if len(both[s]) >= params.min_first_station_targets
    }
    if rough_rig:
        floor = params.rough_rig_fit_factor * float(np.median([f.rms_px for f in fits.values()]))
        fits = {s: replace(f, limit_px=max(f.limit_px, floor)) for s, f in fits.items()}
    fit0 = fits[first]
    bad = [s for s, f in fits.items() if not f.rms_px <= f.limit_px]
    good = [s for s in fits if s not in bad]
    # The rig fits most stations: the calibration is right; the pairs of the others are not.
    mispaired = bool(bad) and len(good) >= 2 and len(good) > len(bad) and not rough_rig
    skipped: dict[int, float] = {}
    if not fit0.rms_px <= fit0.limit_px and good and len(good) >= len(bad):
        # Its fit fails (a misread code, a hand, a mispaired image) where as many stations
        # fit the rig: another station starts the network, this one is registered later.
        skipped = {first: fit0.rms_px}
        first = max(good, key=lambda s: (len(both[s]), -s))
        fit0 = fits[first]
    if not fit0.rms_px <= fit0.limit_px:
        raise InputError(
            f"the rig does not fit the images: station {first}'s {len(both[first])} coded targets "
            f"reproject with RMS {fit0.rms_px:.2f} px (limit {fit0.limit_px:.2f} px, sigma "
            f"{fit0.sigma_px:.3f} px); is the calibration from these cameras?"
        )
    poses: Poses = {first: np.eye(4)}
    rows0, points, fit_rms = fit0.rows, fit0.points, fit0.rms_px
    reg = Registration(
        poses=poses,
        method={first: "stereo"},
        n_inliers={first: len(rows0)},
        reasons={},
        coded_points=points,
        coded_used=np.zeros(len(views.code), dtype=bool),
        first_station=first,
        first_skipped=skipped,
        rig_fit_rms_px=fit_rms,
        # Later stations: only where most of their coded targets are off (not one misread).
        pairing_suspects={s: fits[s].rms_px for s in bad if fits[s].median_px > fits[s].limit_px}
        if mispaired
        else {},
    )
    solver = PoseSolver(rig, params)
    excluded = np.zeros(len(views.code), dtype=bool)
    excluded[twice] = True
    reg.rejected.update({int(r): "code read twice in this image" for r in twice})
    while True:
        todo = [s for s in views.stations.tolist() if s not in poses and s not in reg.reasons]
        known = {
            s: coded[(station[coded] == s) & np.isin(views.code[coded], list(points))] for s in todo
        }
        n_known = {s: len(np.unique(views.code[r])) for s, r in known.items()}
        if not todo:
            break
        s = max(todo, key=lambda k: (n_known[k], -k))
        if n_known[s] < params.min_coded_targets:
            break
        rows = known[s]
        pose, inl = solver.pose(
            views, rows, np.array([points[int(c)] for c in views.code[rows]]), params.seed + s
        )
        n_in = len(np.unique(views.code[rows[inl]]))
        if pose is None or n_in < params.min_coded_targets:
            reg.reasons[s] = (
                f"RANSAC found no pose consistent with {params.min_coded_targets} of its "
                f"{n_known[s]} known coded targets ({n_in} consistent)"
            )
            continue
        if inl.mean() < params.min_inlier_ratio:
            reg.reasons[s] = (
                f"inconsistent: only {int(inl.sum())} of its {len(rows)} coded observations "
                f"agree on a pose (needs {params.min_inlier_ratio:.0%})"
            )
            continue
        trial = {s: pose}
        res = reprojection_px(
            views,
            rows[inl],
            np.array([points[int(c)] for c in views.code[rows[inl]]]),
            rig,
            cams_from_world(views, rig, trial),
        )
        if not _rms(res) <= params.max_station_rms_px:
            reg.reasons[s] = f"inconsistent: coded targets reproject with RMS {_rms(res):.2f} px"
            continue
        poses[s] = pose
        reg.method[s] = "coded"
        reg.n_inliers[s] = int(inl.sum())
        excluded[rows[~inl]] = True
        for r in rows[~inl].tolist():
            reg.rejected[r] = f"coded observation inconsistent with station {s}'s pose (RANSAC)"
        new = coded[~excluded[coded] & ~np.isin(views.code[coded], list(points))]
        found, _, _ = triangulate_codes(
            views, new, rig, poses, params.min_triangulation_angle_deg, params.ransac_max_error_px
        )
        points.update(found)
    refine_coded_points(views, rig, reg, params, excluded)
    for s in views.stations.tolist():
        if s not in poses and s not in reg.reasons:
            n = len(
                np.unique(
                    views.code[
                        coded[
                            (station[coded] == s)
                            & np.isin(views.code[coded], list(reg.coded_points))
                        ]
                    ]
                )
            )
            reg.reasons[s] = (
                f"sees {n} coded targets shared with the registered stations "
                f"(needs {params.min_coded_targets})"
                if n
                else "shares no coded targets with the registered stations"
            )
    for s in reg.pairing_suspects:
        if s in reg.reasons:
            reg.reasons[s] = f"{_pairing_hint(fits, [s], good)}; {reg.reasons[s]}"
    if reg.pairing_suspects:
        reg.pairing_hint = _pairing_hint(fits, sorted(reg.pairing_suspects), good)
    return reg


_OFF_RIG_SHARE = 0.8  # of an image's coded observations off its station's pose


def images_off_rig(views: Views, reg: Registration) -> dict[str, str]:
    """image_id -> why, for the images of registered stations whose coded observations of
    known targets are nearly all rejected while the station stands: the image was not exposed
    with its partner, or the rig moved (on the MMVII panel the assistant frames 671_0009, 0011,
    0019 and 0035, paired by name within a second, hand-held)."""
    out = {}
    coded = (views.code != UNCODED) & np.isin(views.code, list(reg.coded_points))
    for s in sorted(reg.poses):
        for k in views.images_of(s).tolist():
            mine = coded & (views.image == k)
            n, off = int(mine.sum()), int((mine & ~reg.coded_used).sum())
            if n >= 5 and off >= _OFF_RIG_SHARE * n:
                out[views.image_ids[k]] = (
                    f"{off} of its {n} coded observations do not fit station {s}'s pose, which "
                    "the other camera's fit: not exposed with it, or the rig moved; they are "
                    "left out"
                )
    return out


def _pairing_hint(fits: dict[int, _StereoFit], bad: list[int], good: list[int]) -> str:
    """'station(s) S (RMS px), ... do not fit the rig while N other stations do (...): the
    pairing of main and assistant images may be wrong there (...)'."""
    worst = ", ".join(f"{s} ({fits[s].rms_px:.1f} px)" for s in bad[:5])
    more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
    return (
        f"station(s) {worst}{more} do not fit the rig while {len(good)} other stations do"
        f" (median RMS {np.median([fits[s].rms_px for s in good]):.2f} px, limit "
        f"{max(fits[s].limit_px for s in bad):.2f} px): the pairing of main and assistant images "
        "may be wrong there (images of different stations, or a camera's files sorted differently)"
    )


def refine_coded_points(
    views: Views, rig: Rig, reg: Registration, params: ReconstructParams, excluded: np.ndarray
) -> None:
    """Retriangulate every coded point from all registered rows, twice, rejecting rows whose
    residual exceeds the outlier limit (a misread code, a merged blob); updates ``reg``."""
    coded = np.flatnonzero((views.code != UNCODED) & ~excluded)
    coded = coded[np.isin(views.station[coded], list(reg.poses))]
    angle = params.min_triangulation_angle_deg
    # Gross errors out first, then the limit from the residuals of what is left.
    _, tri, rows = triangulate_codes(
        views, coded, rig, reg.poses, angle, params.ransac_max_error_px
    )
    limit = outlier_limit_px(tri.residual_px[tri.kept], params)
    reg.coded_points, tri, rows = triangulate_codes(
        views, rows[tri.kept], rig, reg.poses, angle, limit
    )
    for r in coded[~np.isin(coded, rows)].tolist():
        reg.rejected[r] = (
            f"coded observation inconsistent: residual above {params.ransac_max_error_px:.2f} px"
        )
    for r, e in zip(rows[~tri.kept].tolist(), tri.residual_px[~tri.kept].tolist(), strict=True):
        reg.rejected[r] = f"coded observation inconsistent: residual {e:.2f} px > {limit:.2f} px"
    coded = rows[tri.kept & np.isin(views.code[rows], list(reg.coded_points))]
    reg.coded_used[:] = False
    reg.coded_used[coded] = True


def outlier_limit_px(residual_px: np.ndarray, params: ReconstructParams) -> float:
    """Residual limit (px) for an observation to belong to its point: the tolerance factor
    times the robust RMS of the residuals, bounded by the parameter range."""
    good = residual_px[np.isfinite(residual_px)]
    # The norm of a 2D Gaussian residual is Rayleigh: median = 1.1774 sigma per axis.
    sigma = float(np.median(good)) / 1.1774 if len(good) else 0.0
    k = params.tolerance_sigma_factor * sigma
    return float(np.clip(k, params.projection_min_tolerance_px, params.max_tolerance_px))
