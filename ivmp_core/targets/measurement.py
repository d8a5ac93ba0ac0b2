"""Measuring one candidate blob: full-resolution split, sub-pixel edges, robust ellipse, filters.

Called by `ivmp_core.targets.detection.detect_targets` for each candidate from
`ivmp_core.targets.candidates`; see that module's docstring for the whole pipeline.
Pixel convention: the centre of the first pixel is (0, 0), u right, v down.

The per-candidate measurement is one pipeline of small steps, applied in order (~420 lines);
splitting it would scatter one candidate's state over modules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import special
from scipy.spatial import cKDTree

from ivmp_core.targets.candidates import Candidate
from ivmp_core.targets.code_families import CodeFamily
from ivmp_core.targets.code_ring import NO_RING, RingReading, read_families
from ivmp_core.targets.ellipse_fit import Ellipse, fit_ellipse_robust, geometric_distances
from ivmp_core.targets.extraction_params import ExtractionParams
from ivmp_core.targets.patch_blobs import PatchBlob, edge_zone, patch_blobs
from ivmp_core.targets.subpixel_edges import EdgePoints, subpixel_edge_points


@dataclass(frozen=True)
class MeasureContext:
    """What every candidate's measurement shares: the image, settings, noise and limits."""

    image: np.ndarray
    params: ExtractionParams
    noise_sigma: float
    min_contrast: float
    """Contrast floor on any background: the SNR and the full-scale floors."""
    min_contrast_clean: float
    """Lower floor for targets on a clean background (`ExtractionParams.min_contrast_local_snr`)."""
    full_scale: float
    min_area: float
    families: tuple[CodeFamily, ...] = ()
    """Code families to decode rings by (`ExtractionParams.code_families`); empty: no rings."""


@dataclass(frozen=True)
class MeasuredTarget:
    """One accepted target, before it becomes a table row."""

    ellipse: Ellipse
    cov: np.ndarray
    quality: float
    contrast: float
    snr: float
    residual_px: float
    edge_width_px: float
    peak_ratio: float
    n_edge_points: int
    polarity: str
    is_donut: bool
    ring: RingReading
    saturated: bool
    marginal: bool
    """Accepted on the clean-background test only (see `ExtractionParams.min_contrast_local_snr`)."""
    edge_var_px2: float = 0.0
    """The fit's own per-edge-point variance (`EllipseFit.edge_var_px2`), before sigma_scale."""
    edge_var_dof: float = 0.0
    cov_unit: np.ndarray | None = None
    """(2, 2) centre covariance per unit edge-point variance (`EllipseFit.centre_cov_unit`)."""


def _median(x: np.ndarray) -> float:
    # np.median's generality costs ~20 us a call, several times per target.
    xs = np.sort(x)
    n = xs.size
    return float(xs[n // 2]) if n % 2 else 0.5 * float(xs[n // 2 - 1] + xs[n // 2])


_LEVEL_T = np.linspace(0.0, 2 * np.pi, 32, endpoint=False)


def _levels(image: np.ndarray, ellipse: Ellipse, radii: np.ndarray) -> np.ndarray:
    """Grey levels (len(radii), 32) on concentric scaled ellipses (clamped to the image)."""
    u, v = ellipse.sample_maps(radii, _LEVEL_T)
    h, w = image.shape
    np.clip(u, 0, w - 1, out=u)
    np.clip(v, 0, h - 1, out=v)
    values = cv2.remap(image, u[None, :], v[None, :], cv2.INTER_LINEAR)[0]
    return values.astype(np.float64).reshape(radii.size, _LEVEL_T.size)


def _inside_image(ellipse: Ellipse, shape: tuple[int, ...], margin: float) -> bool:
    c, s = math.cos(ellipse.angle_rad), math.sin(ellipse.angle_rad)
    a, b = ellipse.semi_major_px, ellipse.semi_minor_px
    half_u = math.hypot(a * c, b * s)
    half_v = math.hypot(a * s, b * c)
    h, w = shape
    return (
        ellipse.u_px - half_u >= margin
        and ellipse.v_px - half_v >= margin
        and ellipse.u_px + half_u <= w - 1 - margin
        and ellipse.v_px + half_v <= h - 1 - margin
    )


# Canny edges of a blurred dot a few px across lie inside its outline: on rendered 4-5 px
# dots (PSF sigma ~0.7 px) the fitted minor axis comes out up to 8 % short. Such dots are
# let through as marginal (below).
_FIT_MINOR_SHRINK = 0.8


def measure_candidate(
    cand: Candidate, ctx: MeasureContext, seen: list[tuple[float, ...]] | None = None
) -> list[MeasuredTarget | str]:
    """Measure the blobs of one candidate; a string names why a blob was rejected.

    ``seen``, when given, collects every full-resolution blob of the patch, measured or not:
    centroid (u_px, v_px) in image pixels, then `_moment_ellipse` (see `marginal_near_blob`).
    """
    img, p = ctx.image, ctx.params
    h, w = img.shape
    # No border test on the coarse box: it may have merged with dark vignetting at the edge;
    # blobs cut by the image border touch the clipped patch border and are dropped there.
    pad = int(0.35 * cand.size_px) + 3
    u0, v0 = max(cand.u0 - pad, 0), max(cand.v0 - pad, 0)
    u1, v1 = min(cand.u1 + pad, w), min(cand.v1 + pad, h)
    raw = img[v0:v1, u0:u1]
    patch = raw.astype(np.float32)
    counts = np.bincount(raw.ravel(), minlength=256) if raw.dtype == np.uint8 else None
    # Cheap early exit (most candidates on paper texture or print): too faint to pass the
    # full-scale floor and not even 0.6 x as far above the patch's background texture as the
    # clean-background test later asks (that test's spread, nearer the dot and with the dot's
    # blur modelled out, comes out lower).
    all_blobs = patch_blobs(
        patch,
        cand.polarity,
        ctx.min_area,
        ctx.min_contrast,
        0.6 * p.min_contrast_local_snr,
        cand.min_blob_px,
        counts,
    )
    if all_blobs is None:
        return ["weak on a textured background"]
    if seen is not None:
        for b in all_blobs:
            bx, by, bw, bh = b.box  # central moments: the blob's box is enough
            box = b.mask[by : by + bh, bx : bx + bw]
            seen.append((b.u_px + u0, b.v_px + v0, *_moment_ellipse(box)))
    blobs = [
        b
        for b in all_blobs
        if cand.u0 - 1 <= b.u_px + u0 <= cand.u1 and cand.v0 - 1 <= b.v_px + v0 <= cand.v1
    ]
    if not blobs:
        return ["no blob"]
    edges = subpixel_edge_points(patch, smoothing_px=p.edge_smoothing_px)
    if edges.points.shape[0] < p.ellipse_fit.min_points:
        return ["few edges"]
    pix = np.rint(edges.points).astype(np.intp)
    return [_measure_blob(cand, blob, edges, pix, (u0, v0), ctx) for blob in blobs]


def _measure_blob(
    cand: Candidate,
    blob: PatchBlob,
    all_edges: EdgePoints,
    pix: np.ndarray,
    origin: tuple[int, int],
    ctx: MeasureContext,
) -> MeasuredTarget | str:
    img, p = ctx.image, ctx.params
    u0, v0 = origin
    near = edge_zone(blob)
    keep = near[pix[:, 1], pix[:, 0]] > 0
    edges = all_edges.select(keep)
    radial = edges.points - np.array([blob.u_px, blob.v_px])
    dist = np.maximum(np.hypot(radial[:, 0], radial[:, 1]), 1e-9)
    cos_out = np.einsum("ij,ij->i", edges.directions, radial) / dist
    # Light targets: gradient (dark -> bright) points inwards; dark targets: outwards.
    toward = -cos_out if cand.polarity == "light" else cos_out
    edges = edges.select(toward > 0.5).offset(u0, v0)
    if edges.points.shape[0] < p.ellipse_fit.min_points:
        return "few edges"
    fit = fit_ellipse_robust(edges.points, p.ellipse_fit)
    if fit is None:
        return "fit failed"
    e = fit.ellipse
    a, b = e.semi_major_px, e.semi_minor_px
    if p.max_diameter_px is not None and 2 * a > p.max_diameter_px:
        return "too large"
    if 2 * b < _FIT_MINOR_SHRINK * p.min_diameter_px or a > p.max_axis_ratio * b:
        return "size or elongation"
    if fit.coverage < p.min_coverage or fit.inlier_fraction < p.min_inlier_fraction:
        return "incomplete edge"
    if fit.residual_rms_px > p.max_residual_px + p.max_residual_fraction * a:
        return "not elliptical"
    bx, by, bw, bh = blob.box
    if not (bx - 1 <= e.u_px - u0 <= bx + bw and by - 1 <= e.v_px - v0 <= by + bh):
        return "centre off blob"

    gap = p.ring.inner_radius_ratio - 1.0
    radii = np.array([0.08, 0.16, 0.6, 0.75, 1.0 + 0.3 * gap, 1.0 + 0.6 * gap])
    levels = _levels(img, e, radii)
    dot_samples = levels[2:4].ravel()
    bg_samples = levels[4:6].ravel()
    dot_level = _median(dot_samples)
    bg_level = _median(bg_samples)
    sign = 1.0 if cand.polarity == "light" else -1.0
    contrast = sign * (dot_level - bg_level)
    # Sobel's 3 x 3 kernel gains 8 x the derivative; the edge width of a blurred step is
    # contrast / peak slope (sqrt(2 pi) sigma for a Gaussian edge).
    slope = _median(edges.magnitudes[fit.inliers]) / 8.0
    edge_width = contrast / max(slope, 1e-12)
    # Weak evidence (below the full-scale contrast floor, or a fitted dot just under the
    # minimum size) is accepted only on a clean background: a dim retro target at steep
    # incidence sits on its uniform black mask, while bumps of paper texture or print are not
    # far above their textured surroundings. Both are judged with the dot's own blur taken out
    # of the background samples (on a 4 px dot they all lie within its blur).
    marginal = contrast < ctx.min_contrast or 2 * b < p.min_diameter_px
    if marginal:
        bg_clean, spread = _background_without_spill(
            e, radii[4:6], levels[4:6], dot_level, edge_width
        )
        contrast_clean = sign * (dot_level - bg_clean)
        if contrast_clean < ctx.min_contrast_clean:
            return "low contrast"
        if contrast_clean < p.min_contrast_local_snr * max(spread, ctx.noise_sigma):
            return "weak on a textured background"
    snr = contrast / max(ctx.noise_sigma, 1e-12)
    if edge_width > p.max_edge_width_ratio * b and edge_width > 2.5:
        return "no plateau"
    # The whole blurred edge profile (about one edge width either side of the fitted
    # ellipse) must be inside the image, or the border has clipped part of the edge.
    if not _inside_image(e, img.shape, p.border_margin_px + edge_width):
        return "border"
    centre_level = _median(levels[0:2].ravel())
    peak_ratio = sign * (centre_level - bg_level) / contrast
    is_donut = peak_ratio < p.donut_level
    # A target has a plateau: its centre is as bright as 0.6-0.75 of the way out. A glint or
    # a Gaussian spot peaks in the middle. Too small a dot (< 3 px semi-minor) has no
    # measurable plateau, so it is let through.
    if peak_ratio > p.max_peak_ratio and b >= 3.0:
        return "no plateau"
    saturated = False
    if img.dtype.kind in "ui" and cand.polarity == "light":
        saturated = bool(np.mean(dot_samples >= ctx.full_scale) > 0.25)

    ring = NO_RING
    if ctx.families and not is_donut:
        ring = read_families(
            img,
            e,
            dot_level,
            bg_level,
            ctx.families,
            p.ring if "ring" in p.model_fields_set else None,
            p.min_ring_confidence,
            p.min_code_margin,
            p.min_ring_contrast if p.code_family is not None else 0.0,
        )
    return MeasuredTarget(
        ellipse=e,
        cov=fit.centre_cov_px2 * p.sigma_scale**2,
        quality=float(fit.coverage * fit.inlier_fraction),
        contrast=contrast,
        snr=snr,
        residual_px=fit.residual_rms_px,
        edge_width_px=edge_width,
        peak_ratio=peak_ratio,
        n_edge_points=int(fit.inliers.sum()),
        polarity=cand.polarity,
        is_donut=bool(is_donut),
        ring=ring,
        saturated=saturated,
        marginal=bool(marginal),
        edge_var_px2=fit.edge_var_px2,
        edge_var_dof=fit.edge_var_dof,
        cov_unit=fit.centre_cov_unit,
    )


def _background_without_spill(
    e: Ellipse, radii: np.ndarray, samples: np.ndarray, dot_level: float, edge_width_px: float
) -> tuple[float, float]:
    """Background level and spread (1.2533 x mean absolute deviation) from ``samples``
    (len(radii), 32) taken just outside the dot, with the dot's own blurred edge removed.

    Close to a small dot the samples lie inside its blur: modelled as a Gaussian-blurred step
    (sigma = edge width / sqrt(2 pi)), each sample is bg + (dot - bg) Phi(-d / sigma) at
    distance d outside the ellipse, so bg = (sample - dot Phi) / (1 - Phi). Texture is not
    in the model and stays in the spread (slightly amplified), so the test stays strict.
    """
    u, v = e.sample_maps(radii, _LEVEL_T)
    d = geometric_distances(e, np.stack([u, v], axis=1)).reshape(samples.shape)
    sigma = max(edge_width_px / math.sqrt(2 * math.pi), 0.3)
    phi = np.minimum(0.5 * special.erfc(d / (sigma * math.sqrt(2.0))), 0.5)
    bg = (samples - dot_level * phi) / (1.0 - phi)
    level = _median(bg.ravel())
    return level, 1.2533 * float(np.mean(np.abs(bg - level)))


def _moment_ellipse(mask: np.ndarray) -> tuple[float, float, float, float, float]:
    """(area_px, semi_major_px, w_uu, w_uv, w_vv) of a blob mask: pixel count, and the
    ellipse of equal second moments as the quadratic form w (px^-2) with d^T w d = 1 on it."""
    m = cv2.moments(mask.view(np.uint8), binaryImage=True)
    area = float(m["m00"])
    # A uniform ellipse has semi-axes 2 sigma; +1/12 px^2 for the pixel's own extent.
    # Closed-form 2 x 2 inverse and largest eigenvalue: called for every blob of every patch.
    cuu = 4.0 * m["mu20"] / area + 1.0 / 3.0
    cuv = 4.0 * m["mu11"] / area
    cvv = 4.0 * m["mu02"] / area + 1.0 / 3.0
    det = cuu * cvv - cuv * cuv
    top = 0.5 * (cuu + cvv) + math.sqrt(0.25 * (cuu - cvv) ** 2 + cuv * cuv)
    return area, math.sqrt(top), cvv / det, -cuv / det, cuu / det


def marginal_near_blob(
    target: MeasuredTarget, blobs: np.ndarray, tree: cKDTree, reach: float
) -> bool:
    """Does a marginal target sit on the code ring of a clearly larger blob?

    ``blobs``: (N, 7) rows (u_px, v_px, area_px, semi_major_px, w_uu, w_uv, w_vv) of the
    same polarity, as collected by `measure_candidate`. The segments of a small coded
    target's ring look like small dim dots on a clean background; the target's dot, measured
    or not (it is often just below the minimum size), is a larger blob whose moment ellipse,
    scaled by ``reach``, holds them. A small coded dot itself is not caught by its ring's
    arcs: they are thin, so the dot lies many of their semi-minor axes away.
    """
    e = target.ellipse
    near = tree.query_ball_point(e.centre, reach * float(blobs[:, 3].max()))
    dist = np.hypot(blobs[near, 0] - e.u_px, blobs[near, 1] - e.v_px)
    # Compare pixel counts of the same threshold: the target's own blob is the one at its centre.
    own_area = (
        float(blobs[near[int(np.argmin(dist))], 2])
        if near and dist.min() < 1.0
        else math.pi * e.semi_major_px * e.semi_minor_px
    )
    for j in near:
        u, v, area, _, wuu, wuv, wvv = blobs[j]
        # Filled like an ellipse (a dot; arcs of a ring fill ~0.8 of their moment ellipse).
        fill = area * math.sqrt(max(wuu * wvv - wuv * wuv, 0.0)) / math.pi
        if area <= own_area or fill < 0.9:
            continue
        du, dv = e.u_px - u, e.v_px - v
        rho = math.sqrt(max(wuu * du * du + 2 * wuv * du * dv + wvv * dv * dv, 0.0))
        if 1.2 < rho < reach:
            return True
    return False
