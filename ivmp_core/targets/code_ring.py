"""Reading the code ring of a circular target from the image, along its fitted ellipse.

Under the affine approximation of the projection (the ring spans a few mm), the ring images to
the dot's ellipse scaled by 2..3 about the same centre, and equal angles on the target map to
equal steps of the ellipse's parametric angle, up to an unknown offset. So the ring is sampled
on concentric scaled ellipses at equal parametric steps, counterclockwise as seen (decreasing
parametric angle in (u, v), v pointing down), binarised half-way between the dot and background
levels, and read at the sector phase that separates 0 and 1 best. A ring is accepted only when
every sector is clearly 0 or 1 on every sampled radius and the gap inside and the band outside
the ring are background, which keeps neighbouring targets crossing the ring from reading as
a (wrong) code. Which number a clear ring carries is the code family's business
(`ivmp_core.targets.code_families`); a ring may be decoded by several families at once.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ivmp_core.targets.code_families import CodeFamily, code_family
from ivmp_core.targets.codes import CodeRingGeometry
from ivmp_core.targets.ellipse_fit import Ellipse

SAMPLES_PER_SECTOR = 12


@dataclass(frozen=True)
class RingReading:
    """Outcome of reading a ring.

    ``has_ring``: reflective ring material found where a code ring would be.
    ``code_id``: decoded ID, or None (no ring, unclear sectors or an invalid word).
    ``confidence``: 0..1, the smallest margin of a sector's mean level from the 0/1 threshold,
    doubled (1 = every sector fully 0 or fully 1).
    ``sectors``: (n_bits,) bool as read, sector 0 at the chosen phase, or None.
    ``margin``: the decode's margin (`ivmp_core.targets.code_families.Decoded`), NaN unread.
    ``uncoded_reason``: why a ring that was seen got no number ("" when decoded or no ring).
    ``family_codes``: (family name, code ID or None) for every family the ring was decoded by.
    """

    has_ring: bool
    code_id: int | None
    confidence: float
    sectors: np.ndarray | None = None
    margin: float = float("nan")
    uncoded_reason: str = ""
    family_codes: tuple[tuple[str, int | None], ...] = ()


NO_RING = RingReading(False, None, 0.0)


def _sample(
    image: np.ndarray, ellipse: Ellipse, radii: np.ndarray, t: np.ndarray
) -> np.ndarray | None:
    u, v = ellipse.sample_maps(radii, t)
    h, w = image.shape
    if u.min() < 0 or v.min() < 0 or u.max() > w - 1 or v.max() > h - 1:
        return None
    values = cv2.remap(image, u[None, :], v[None, :], cv2.INTER_LINEAR)[0]
    return values.astype(np.float64).reshape(radii.size, t.size)


def _phase_index(n_bits: int) -> np.ndarray:
    """(phases, n_bits, SAMPLES_PER_SECTOR - 2) sample indices of each sector at each phase,
    without the sample nearest each sector boundary (blur across it must not decide a bit)."""
    n = n_bits * SAMPLES_PER_SECTOR
    phase = np.arange(SAMPLES_PER_SECTOR)[:, None, None]
    sector = np.arange(n_bits)[None, :, None] * SAMPLES_PER_SECTOR
    inner = np.arange(1, SAMPLES_PER_SECTOR - 1)[None, None, :]
    return (phase + sector + inner) % n


_PHASE_INDEX = {bits: _phase_index(bits) for bits in (12, 14)}


def read_code_ring(
    image: np.ndarray,
    ellipse: Ellipse,
    dot_level: float,
    background_level: float,
    n_bits: int,
    geometry: CodeRingGeometry,
    min_confidence: float = 0.4,
    families: tuple[CodeFamily, ...] | None = None,
    min_margin: float = 1.0,
    min_contrast: float = 0.0,
) -> RingReading:
    """Read the ring around a fitted dot ellipse.

    Args:
        image: (H, W) grey image, float32 (or any dtype cv2.remap accepts), pixel centres at
            integer (u, v).
        ellipse: the fitted centre-dot ellipse, px.
        dot_level, background_level: grey levels of the dot and of its surroundings.
        n_bits: 12 or 14.
        geometry: ring radii in dot radii.
        min_confidence: sectors must sit at least this (0..1, doubled margin) from the 0/1
            threshold for the ring to decode.
        families: families of ``n_bits`` sectors to decode by (the first gives ``code_id``);
            None = the AICON-compatible ring of ``n_bits``.
        min_margin: `ivmp_core.targets.code_families.CodeFamily.decode`'s decision margin.
        min_contrast: every sector's graded evidence (mean grey level, 0 = background, 1 =
            dot, mapped to -1..1) must be at least this far from 0.
    """
    families = families or (code_family(f"aicon{n_bits}"),)
    span = dot_level - background_level
    if span == 0:
        return NO_RING
    inner, outer = geometry.inner_radius_ratio, geometry.outer_radius_ratio
    width = outer - inner
    ring_radii = inner + width * np.array([0.2, 0.4, 0.6, 0.8])
    # Outside guard at least 2.5 px beyond the ring: on small targets the blurred ring edge
    # reaches further than a fixed fraction of the ring width.
    outside = outer + max(0.35 * width, 2.5 / ellipse.semi_minor_px)
    guard_radii = np.array([0.5 * (1.0 + inner), outside])
    n_samples = n_bits * SAMPLES_PER_SECTOR
    # Decreasing parametric angle = counterclockwise as seen, so sample k walks sector order.
    t = -np.arange(n_samples) * (2 * np.pi / n_samples)
    levels = _sample(image, ellipse, np.concatenate([ring_radii, guard_radii]), t)
    if levels is None:
        return NO_RING
    levels = (levels - background_level) / span
    n_ring = ring_radii.size
    on = levels[:n_ring] > 0.5
    if on.mean() < 0.5 / n_bits:
        return NO_RING
    if np.mean(levels[n_ring:] > 0.5) > 0.02:
        return RingReading(True, None, 0.0, uncoded_reason="ring surroundings not clear")
    # Material anywhere across the band counts: the dot radius of a small blurred target is
    # off by a few tenths of a pixel, which shifts the band by more than its sampling step.
    votes: np.ndarray = np.any(on, axis=0).astype(np.float64)  # (n_samples,)
    sector_means = votes[_PHASE_INDEX[n_bits]].mean(axis=2)  # (phases, n_bits)
    margins = np.abs(sector_means - 0.5).min(axis=1) * 2.0
    best = int(np.argmax(margins))
    confidence = float(margins[best])
    sectors = sector_means[best] > 0.5
    if confidence < min_confidence:
        return RingReading(True, None, confidence, sectors, uncoded_reason="sectors unclear")
    # Graded evidence: how far each sector's grey level sits from the 0/1 threshold (0 = the
    # background, 1 = the dot). Votes alone say a grey patch of tape or a hot spot over a ring
    # is clearly 0 or 1; its level says it is neither.
    level = np.clip(levels[:n_ring].max(axis=0), 0.0, 1.0)
    evidence = np.clip(2.0 * level[_PHASE_INDEX[n_bits][best]].mean(axis=1) - 1.0, -1.0, 1.0)
    agree = (evidence > 0) == sectors
    contrast = float(np.abs(evidence).min())
    if not agree.all() or contrast < min_contrast:
        return RingReading(True, None, confidence, sectors, uncoded_reason="ring contrast low")
    decoded = [(f.name, f.decode(evidence, min_margin)) for f in families]
    first = decoded[0][1]
    reason = "" if first.code_id is not None else "low margin" if first.valid else "invalid word"
    return RingReading(
        True,
        first.code_id,
        confidence,
        sectors,
        first.margin,
        reason,
        tuple((name, d.code_id) for name, d in decoded),
    )


def read_families(
    image: np.ndarray,
    ellipse: Ellipse,
    dot_level: float,
    background_level: float,
    families: tuple[CodeFamily, ...],
    geometry: CodeRingGeometry | None,
    min_confidence: float,
    min_margin: float,
    min_contrast: float = 0.0,
) -> RingReading:
    """`read_code_ring` once per ring layout (sector count and radii) of ``families``; the
    reading of the first family's layout is returned, with every family's code ID in
    ``family_codes`` (registry order of ``families``), or the first that decoded. ``geometry`` overrides the families'
    ring radii (None = each family's own)."""
    groups: dict[tuple[int, CodeRingGeometry], list[CodeFamily]] = {}
    for f in families:
        groups.setdefault((f.n_bits, geometry or f.ring), []).append(f)
    readings = [
        read_code_ring(
            image,
            ellipse,
            dot_level,
            background_level,
            n,
            ring,
            min_confidence,
            tuple(fs),
            min_margin,
        )
        for (n, ring), fs in groups.items()
    ]
    if len(readings) == 1:
        return readings[0]
    codes = dict(pair for r in readings for pair in r.family_codes)
    # The layout that decoded speaks for the target (its confidence and sectors).
    first = next((r for r in readings if r.code_id is not None), readings[0])
    return replace(
        first,
        code_id=codes.get(families[0].name),
        has_ring=any(r.has_ring for r in readings),
        family_codes=tuple((f.name, codes.get(f.name)) for f in families),
    )
