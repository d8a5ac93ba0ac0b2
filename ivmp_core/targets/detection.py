"""Circular target extraction: sub-pixel centres with sigma, and coded target IDs.

Pipeline (paper section 3.2: retro-reflective targets give quasi-binary images; ellipse edges
come from Canny with false edges removed):

1. candidate blobs on a block-averaged copy (`ivmp_core.targets.candidates`);
2. per blob, on a full-resolution patch: Canny edge pixels refined to sub-pixel along the
   gradient (`ivmp_core.targets.subpixel_edges`), kept only where the gradient points the way the
   target's polarity requires (this drops the inner edge of hollow dots, neighbours' edges and
   much clutter), then a robust ellipse fit (`ivmp_core.targets.ellipse_fit`) whose residuals give the
   centre covariance;
3. filters: size, elongation, fit residual, edge coverage all round (cut by the border or an
   occluding edge), contrast against noise and full scale, peaked blobs without a plateau
   (glints); weak evidence (contrast below the full-scale floor, a fitted dot just under the
   minimum size) is kept, flagged ``marginal``, only where the background just outside the
   dot is clean (a retro target's black mask; not paper texture);
4. code ring read along the scaled ellipse (`ivmp_core.targets.code_ring`);
5. clean-up: blobs inside another target (the hole of a hollow dot), blobs on the ring of a
   ringed target (the code segments) and marginal blobs on the ring of a larger dot-like blob
   (the segments of a small coded target whose ring cannot be read) are dropped.

Pixel convention: the centre of the first (top-left) pixel is (0, 0), u to the right, v down.
The reported centre is the ellipse centre; see `ivmp_core.targets.centre_bias` for the (small)
difference to the projected circle centre.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, replace

import cv2
import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from ivmp_core.targets.candidates import Candidate, estimate_noise_sigma, find_candidates
from ivmp_core.targets.centre_noise import pool_centre_noise
from ivmp_core.targets.codes import CodeRingGeometry
from ivmp_core.targets.ellipse_fit import Ellipse
from ivmp_core.targets.extraction_params import ExtractionParams
from ivmp_core.targets.grey_image import grey_for_extraction
from ivmp_core.targets.measurement import (
    MeasureContext,
    MeasuredTarget,
    marginal_near_blob,
    measure_candidate,
)

__all__ = [
    "COLUMNS",
    "Extraction",
    "ExtractionParams",
    "detect_targets",
    "empty_targets_table",
    "extract_targets",
]

COLUMNS: dict[str, str] = {
    "u_px": "float64",
    "v_px": "float64",
    "semi_major_px": "float64",
    "semi_minor_px": "float64",
    "angle_deg": "float64",
    "code_id": "Int64",
    "sigma_px": "float64",
    "cov_uu_px2": "float64",
    "cov_uv_px2": "float64",
    "cov_vv_px2": "float64",
    "quality": "float64",
    "contrast": "float64",
    "snr": "float64",
    "residual_px": "float64",
    "edge_width_px": "float64",
    "peak_ratio": "float64",
    "n_edge_points": "int64",
    "polarity": "object",
    "is_donut": "bool",
    "has_ring": "bool",
    "ring_confidence": "float64",
    "saturated": "bool",
    "marginal": "bool",
}
"""Output columns and pandas dtypes of `detect_targets` (units in the names; grey levels are
in the input image's units)."""


def _full_scale(image: np.ndarray) -> float:
    if image.dtype.kind == "f":
        return 1.0
    top = int(image.max())
    bits = max(8, int(math.ceil(math.log2(top + 1)))) if top > 0 else 8
    return float(2**bits - 1)


def _suppress(
    targets: list[MeasuredTarget], ring: CodeRingGeometry, any_family: bool = False
) -> list[MeasuredTarget]:
    """Drop blobs nested in a larger target (see below), blobs on a ringed target's code
    ring, and marginal blobs within a ring's reach of a larger target (segments of a code
    ring left unread)."""
    if not targets:
        return []
    centres = np.array([t.ellipse.centre for t in targets])
    minor = np.array([t.ellipse.semi_minor_px for t in targets])
    area = np.array([t.ellipse.semi_major_px * t.ellipse.semi_minor_px for t in targets])
    marginal = np.array([t.marginal for t in targets])
    polarity = np.array([t.polarity for t in targets])
    tree = cKDTree(centres)
    dropped = np.zeros(len(targets), dtype=bool)
    reach = ring.outer_radius_ratio + 0.5
    for i in sorted(range(len(targets)), key=lambda k: -targets[k].ellipse.semi_major_px):
        if dropped[i]:
            continue
        t = targets[i]
        radius = t.ellipse.semi_major_px * (reach if t.ring.has_ring or marginal.any() else 1.0)
        near = np.array([j for j in tree.query_ball_point(t.ellipse.centre, radius) if j != i])
        if near.size == 0:
            continue
        rho = t.ellipse.normalised_radius(centres[near])
        # Inside a hollow dot: its hole. Inside any target, a blob of its own polarity: the
        # same blob measured from two overlapping candidates (or search passes). Targets of
        # the other polarity on a large uniform disc (a round plate) stay.
        nested = (rho < 1.0) & (t.is_donut | (polarity[near] == t.polarity))
        # A small coded target's ring is not read, so its segments are only caught here.
        nested |= marginal[near] & (rho < reach) & (area[near] < area[i])
        if t.ring.has_ring:
            smaller = minor[near] < 0.8 * t.ellipse.semi_minor_px
            nested |= (rho < reach) & (smaller | _decoded(t, any_family))
        dropped[near[nested]] = True
    return [t for t, d in zip(targets, dropped, strict=True) if not d]


def _decoded(t: MeasuredTarget, any_family: bool) -> bool:
    """Decoded by the first family read, or (``any_family``: under ``auto``, where the image's
    pick may be another) by any."""
    if t.ring.code_id is not None:
        return True
    return any_family and any(c is not None for _, c in t.ring.family_codes)


def empty_targets_table() -> pd.DataFrame:
    """A zero-row table with the columns and dtypes of `detect_targets`."""
    return pd.DataFrame({name: pd.Series(dtype=dtype) for name, dtype in COLUMNS.items()})


def _table(targets: list[MeasuredTarget], families: tuple[str, ...]) -> pd.DataFrame:
    """The table of `COLUMNS`, sorted, plus one ``_family:NAME`` column (Int64) per family."""
    extra = {f"_family:{n}": pd.Series(dtype="Int64") for n in families}
    if not targets:
        return empty_targets_table().assign(**extra)
    cov = np.array([t.cov for t in targets])
    rows = {
        "u_px": [t.ellipse.u_px for t in targets],
        "v_px": [t.ellipse.v_px for t in targets],
        "semi_major_px": [t.ellipse.semi_major_px for t in targets],
        "semi_minor_px": [t.ellipse.semi_minor_px for t in targets],
        "angle_deg": [math.degrees(t.ellipse.angle_rad) for t in targets],
        "code_id": pd.array([t.ring.code_id for t in targets], dtype="Int64"),
        "sigma_px": np.sqrt(0.5 * (cov[:, 0, 0] + cov[:, 1, 1])),
        "cov_uu_px2": cov[:, 0, 0],
        "cov_uv_px2": cov[:, 0, 1],
        "cov_vv_px2": cov[:, 1, 1],
        "quality": [t.quality for t in targets],
        "contrast": [t.contrast for t in targets],
        "snr": [t.snr for t in targets],
        "residual_px": [t.residual_px for t in targets],
        "edge_width_px": [t.edge_width_px for t in targets],
        "peak_ratio": [t.peak_ratio for t in targets],
        "n_edge_points": [t.n_edge_points for t in targets],
        "polarity": [t.polarity for t in targets],
        "is_donut": [t.is_donut for t in targets],
        "has_ring": [t.ring.has_ring for t in targets],
        "ring_confidence": [t.ring.confidence if t.ring.has_ring else np.nan for t in targets],
        "saturated": [t.saturated for t in targets],
        "marginal": [t.marginal for t in targets],
    }
    df = pd.DataFrame(rows).astype(COLUMNS)
    for name in families:
        df[f"_family:{name}"] = pd.array(
            [dict(t.ring.family_codes).get(name) for t in targets], dtype="Int64"
        )
    return df.sort_values(["v_px", "u_px"], ignore_index=True)


@dataclass(frozen=True)
class Extraction:
    """What `extract_targets` did with one image."""

    targets: pd.DataFrame
    """One row per target, columns `COLUMNS` (see `detect_targets`)."""
    grey_conversion: str
    """How the image became grey (`ivmp_core.targets.grey_image.grey_for_extraction`)."""
    n_too_large: int
    """Blobs and fitted dots rejected by `ExtractionParams.max_diameter_px` (0 without a cap)."""
    rejected: dict[str, int]
    """Measured blobs rejected, by reason (``"too large"``, ``"incomplete edge"``, ...)."""
    code_family: str | None = None
    """Family whose numbers ``targets.code_id`` holds (None: codes not read)."""
    family_codes: dict[str, pd.Series] | None = None
    """Every family read (``auto``): its code IDs (Int64, aligned with ``targets``' rows,
    duplicates within the image already removed)."""
    uncoded: dict[str, int] | None = None
    """Targets with a ring seen but no number, by reason, for ``code_family``: ``"sectors
    unclear"``, ``"ring surroundings not clear"``, ``"invalid word"``, ``"low margin"``,
    ``"duplicate in image"`` (the same number read on two targets: both stay uncoded)."""


def _search_passes(params: ExtractionParams, shape: tuple[int, ...]) -> list[float]:
    """Largest dot diameter (px) of each candidate pass: the first at search_diameter_px
    (or the cap), each next one twice the last, up to the cap or the frame's shorter side."""
    limit = min(params.max_diameter_px or math.inf, float(min(shape)))
    sizes = [min(params.search_diameter_px, limit)]
    while sizes[-1] < limit:
        sizes.append(min(2 * sizes[-1], limit))
    return sizes


def detect_targets(image: np.ndarray, params: ExtractionParams | None = None) -> pd.DataFrame:
    """Find circular targets in a grey (or colour, see ``params.channel``) image and measure
    their centres: the ``targets`` of `extract_targets`.

    Returns:
        One row per target, columns `COLUMNS` (u_px, v_px = ellipse centre, px, centre of the
        first pixel = (0, 0); semi-axes px; angle_deg of the major axis from +u towards +v in
        [0, 180); code_id (nullable Int64, <NA> = uncoded or unreadable); sigma_px = per-axis
        1-sigma centre uncertainty, px; covariance terms px^2; quality 0..1 = edge coverage x
        inlier fraction; ...; marginal = accepted on the clean-background test only, see
        `ExtractionParams.min_contrast_local_snr`). Zero rows when there is no target.
    """
    return extract_targets(image, params).targets


def extract_targets(image: np.ndarray, params: ExtractionParams | None = None) -> Extraction:
    """Find circular targets in an image and measure their centres; say what was rejected.

    Args:
        image: (H, W) grey image, uint8 / uint16 / float32 / float64, or (H, W, 3|4) colour in
            RGB(A) order, converted as ``params.channel`` says (see
            `ivmp_core.targets.grey_image.grey_for_extraction`; bad input raises InputError).
        params: settings; defaults when None.
    """
    params = params or ExtractionParams()
    img, conversion = grey_for_extraction(image, params.channel)
    if img.dtype == np.float64:
        img = img.astype(np.float32)
    noise = estimate_noise_sigma(img)
    full_scale = _full_scale(img)
    min_contrast = max(params.min_contrast_fraction * full_scale, params.min_contrast_snr * noise)
    min_clean = max(
        params.min_contrast_fraction_clean * full_scale, params.min_contrast_snr * noise
    )
    min_clean = min(min_clean, min_contrast)
    scale = params.candidate_scale or int(min(4, max(1, params.min_diameter_px // 2)))
    polarities = ("light", "dark") if params.polarity == "both" else (params.polarity,)
    min_area = math.pi / 4 * (0.7 * params.min_diameter_px) ** 2
    candidates: list[Candidate] = []
    n_oversize, min_size = 0, 0.0
    reduced: tuple[int, np.ndarray] | None = None
    for k, diameter in enumerate(_search_passes(params, img.shape)):
        # Each further pass looks for the blobs the last one found too large, on blocks
        # twice as coarse (the smallest of them still spans >= 8 blocks) and against a
        # background window 1.5 x its largest dot, which the dots cannot dominate.
        pass_scale = scale if k == 0 else max(scale, min(scale << k, int(min_size / 8)))
        max_size = diameter * 1.5 + 2 * pass_scale
        found, n_oversize, reduced = find_candidates(
            img,
            scale=pass_scale,
            window_px=int(max(1.5 * diameter, 31)),
            # At the lowest accepted contrast: dim dots keep enough block-mean contrast, and
            # a lower threshold only adds candidates (cost) on code-ring segments and texture.
            threshold=min_clean,
            polarities=polarities,
            min_area_px=min_area,
            max_size_px=max_size,
            min_size_px=min_size,
            reduced=reduced,
        )
        # Blobs of the full-resolution split below this pass's range are a finer pass's.
        candidates += found if k == 0 else [replace(c, min_blob_px=min_size) for c in found]
        min_size = 0.75 * max_size
    capped = params.max_diameter_px is not None and params.max_diameter_px < min(img.shape)
    families = params.code_families()
    auto = params.code_family == "auto"
    ctx = MeasureContext(
        img, params, noise, min_contrast, min_clean, full_scale, min_area, families
    )
    # Compact blobs (dots) first: once a coded target is decoded, candidates on its ring are
    # skipped unmeasured, which saves most of the work on code-ring segments.
    candidates.sort(key=lambda c: -c.area_px / max((c.u1 - c.u0) * (c.v1 - c.v0), 1))
    skip = np.zeros((img.shape[0] // _SKIP_CELL + 1, img.shape[1] // _SKIP_CELL + 1), np.uint8)
    targets: list[MeasuredTarget] = []
    rejected: Counter[str] = Counter()
    seen: dict[str, list[tuple[float, ...]]] = {pol: [] for pol in polarities}
    for cand in candidates:
        if skip[int(cand.v_px) // _SKIP_CELL, int(cand.u_px) // _SKIP_CELL]:
            continue
        for t in measure_candidate(cand, ctx, seen[cand.polarity]):
            if isinstance(t, MeasuredTarget):
                targets.append(t)
                if _decoded(t, auto):
                    _mark_ring(skip, t.ellipse, params.ring.outer_radius_ratio + 0.5)
            else:
                rejected[t] += 1
    targets = _suppress(targets, params.ring, auto)
    reach = params.ring.outer_radius_ratio + 0.5
    for pol, rows in seen.items():
        weak = [t for t in targets if t.marginal and t.polarity == pol]
        if weak and rows:
            blobs = np.array(rows)
            tree = cKDTree(blobs[:, :2])
            drop = {id(t) for t in weak if marginal_near_blob(t, blobs, tree, reach)}
            targets = [t for t in targets if id(t) not in drop]
    targets = _drop_unlike_neighbours(targets, params, rejected)
    targets = pool_centre_noise(targets, params.noise_pool_dof, params.sigma_scale)
    n_too_large = rejected["too large"] + (n_oversize if capped else 0)
    names = tuple(f.name for f in families)
    table = _table(targets, names)
    by_family = {n: _unique_codes(table.pop(f"_family:{n}")) for n in names}
    chosen = names[0] if names else None
    if auto and names:
        chosen = max(names, key=lambda n: by_family[n].notna().sum())
    uncoded: Counter[str] = Counter()
    if chosen is not None:
        duplicated = table["code_id"].notna() & by_family[chosen].isna()
        table["code_id"] = by_family[chosen]
        uncoded.update(_uncoded_reasons(targets, chosen))
        uncoded["duplicate in image"] = int(duplicated.sum())
    return Extraction(
        table,
        conversion,
        n_too_large,
        dict(sorted(rejected.items())),
        chosen,
        by_family if params.code_family is not None else None,
        {k: v for k, v in sorted(uncoded.items()) if v} if chosen else None,
    )


_NEIGHBOURS = 6


def _drop_unlike_neighbours(
    targets: list[MeasuredTarget], params: ExtractionParams, rejected: Counter[str]
) -> list[MeasuredTarget]:
    """Drop targets far smaller (semi-major, which incidence does not shrink) or far more
    elongated than their `_NEIGHBOURS` nearest targets: in a field of 16 px dots a 4 px
    speck (printed text, a glint on carbon weave) or an arc of a code ring whose dot was not
    found is not a target; neighbours on one surface share size and incidence. Counted as
    ``"unlike its neighbours"``; an edge much sharper than the neighbours' (a dot darkened
    inside a hot spot's bright rim, a glint; `ExtractionParams.min_edge_width_vs_neighbours`)
    as ``"edge unlike its neighbours"``. Needs more than `_NEIGHBOURS` targets; off when all
    three settings are 0."""
    size_ratio, elongation = params.min_size_vs_neighbours, params.max_elongation_vs_neighbours
    sharp = params.min_edge_width_vs_neighbours
    if len(targets) <= _NEIGHBOURS or (size_ratio <= 0 and elongation <= 0 and sharp <= 0):
        return targets
    centres = np.array([t.ellipse.centre for t in targets])
    major = np.array([t.ellipse.semi_major_px for t in targets])
    ratio = major / np.array([t.ellipse.semi_minor_px for t in targets])
    _, idx = cKDTree(centres).query(centres, k=_NEIGHBOURS + 1)
    near = idx[:, 1:]
    drop = np.zeros(len(targets), dtype=bool)
    if size_ratio > 0:
        drop |= major < size_ratio * np.median(major[near], axis=1)
    if elongation > 0:
        drop |= ratio > np.median(ratio[near], axis=1) + elongation
    rejected["unlike its neighbours"] += int(drop.sum())
    if sharp > 0:
        width = np.array([t.edge_width_px for t in targets])
        # Against the image's median, not the neighbours': hot-spot dots come in clusters.
        edge = ~drop & (width < sharp * np.median(width))
        if edge.any():
            rejected["edge unlike its neighbours"] += int(edge.sum())
        drop |= edge
    return [t for t, d in zip(targets, drop, strict=True) if not d]


def _unique_codes(codes: pd.Series) -> pd.Series:
    """``codes`` with every number read on more than one target of the image set to <NA>."""
    counts = codes.value_counts()
    twice = codes.isin(counts.index[counts > 1])
    return codes.mask(twice).astype("Int64")


def _uncoded_reasons(targets: list[MeasuredTarget], family: str) -> Counter[str]:
    """Why rings seen were not given a number by ``family`` (duplicates aside)."""
    out: Counter[str] = Counter()
    for t in targets:
        if not t.ring.has_ring or dict(t.ring.family_codes).get(family) is not None:
            continue
        out[t.ring.uncoded_reason or "invalid word"] += 1
    return out


_SKIP_CELL = 2


def _mark_ring(skip: np.ndarray, ellipse: Ellipse, reach: float) -> None:
    """Mark the cells of ``skip`` (one per _SKIP_CELL px) covered by the scaled ellipse."""
    k = 1.0 / _SKIP_CELL
    box = (
        ((ellipse.u_px + 0.5) * k - 0.5, (ellipse.v_px + 0.5) * k - 0.5),
        (2 * reach * ellipse.semi_major_px * k, 2 * reach * ellipse.semi_minor_px * k),
        math.degrees(ellipse.angle_rad),
    )
    cv2.ellipse(skip, box, 1, -1)
