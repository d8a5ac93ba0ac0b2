"""Scale bars: the certificate a user holds, the QA gate on each bar, and the bars' scale.

A scale bar is known only through its certificate: the two end-target IDs, the certified
distance between their centres and the certificate's uncertainty. The bundle adjustment never
sees a bar's true length. After the adjustment each bar's measured length is compared with the
certified one; the gate is TRITOP's acceptance for a length measurement, ``L / 50,000 + 5 um``
(``QaGateParams``; configurable). When the rig's relative pose is refined, scale is free and the
bars supply it (`bar_scale_factor`); the gate then checks the bars against each other.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np
import pandas as pd
from pydantic import Field, model_validator

from ivmp_core.errors import InputError
from ivmp_core.params import Params

SCALE_BAR_COLUMNS = (
    "bar_id",
    "target_id_a",
    "target_id_b",
    "length_mm",
    "certified_length_mm",
    "residual_mm",
    "limit_mm",
    "passed",
    "length_sigma_mm",
    "residual_z",
)


class ScaleBarSpec(Params):
    """One bar's certificate: end targets (their labels, e.g. coded ``"201"``) and length.

    ``kind`` "distance": a known distance between two targets of the surface itself
    (`adjust.scale_distances`); it scales and checks like a bar, but its ends stay panel
    targets (a bar's ends are left out of points3d)."""

    bar_id: int
    target_id_a: str
    target_id_b: str
    certified_length_mm: float = Field(gt=0.0, allow_inf_nan=False)
    certificate_u_mm: float = Field(default=0.001, ge=0.0, allow_inf_nan=False)
    kind: Literal["bar", "distance"] = "bar"

    @model_validator(mode="after")
    def _distinct_ends(self) -> ScaleBarSpec:
        if self.target_id_a == self.target_id_b:
            raise ValueError(f"scale bar {self.bar_id}: both ends are target {self.target_id_a}")
        return self


class ScaleBarGateParams(Params):
    """Acceptance of one bar's length residual: ``|residual| <= L / ppm_divisor + offset``.

    Defaults are TRITOP's acceptance (L / 50,000 + 5 um). ``min_images`` is the number of
    images in which each end must be observed for its length to count at all: an end seen in one
    image has no triangulated position and the bar fails its gate (recorded, not a crash).
    """

    length_divisor: float = Field(default=50_000.0, gt=0.0, allow_inf_nan=False)
    offset_mm: float = Field(default=0.005, ge=0.0, allow_inf_nan=False)
    min_images: int = Field(default=2, ge=2, le=1000)


def bar_limit_mm(certified_length_mm: float, gate: ScaleBarGateParams) -> float:
    """The gate's limit on ``|measured - certified|`` for a bar of this length, mm."""
    return float(certified_length_mm) / gate.length_divisor + gate.offset_mm


def check_bar_specs(bars: Sequence[ScaleBarSpec]) -> None:
    """Raise `InputError` for duplicate bar IDs or one end target shared by two bars."""
    ids = [b.bar_id for b in bars]
    if len(set(ids)) != len(ids):
        raise InputError(f"duplicate scale bar ids in {sorted(ids)}")
    ends = [t for b in bars for t in (b.target_id_a, b.target_id_b)]
    if len(set(ends)) != len(ends):
        raise InputError(f"a scale-bar end target is used by two bars: {sorted(ends)}")


def bar_target_ids(bars: Sequence[ScaleBarSpec]) -> set[str]:
    """Labels of every bar end target (they are excluded from the panel's points3d); the ends
    of known distances (kind "distance") are surface targets and not among them."""
    return {t for b in bars if b.kind == "bar" for t in (b.target_id_a, b.target_id_b)}


def scale_kind(bars: Sequence[ScaleBarSpec], refined_baseline: bool, scaled: bool) -> str:
    """What fixes the network's scale: "bars" / "distances" (or "bars+distances") when given
    ones scaled it (a refined baseline) or check it (a calibrated one), "calibration" when
    only the calibrated baseline does, "unknown" when nothing does (refined baseline, no bar
    or distance measured): lengths and flatness are then relative values."""
    kinds = sorted({b.kind for b in bars})
    named = "+".join("bars" if k == "bar" else "distances" for k in kinds)
    if refined_baseline:
        return named if scaled and named else "unknown"
    return named or "calibration"


def bar_scale_factor(
    bars: Sequence[ScaleBarSpec], ends_mm: Mapping[str, np.ndarray]
) -> tuple[float, float]:
    """Similarity scale that makes the measured bars agree with their certificates.

    Weighted least squares of ``s * measured_i = certified_i`` with weights ``1 / u_i^2``
    (``u_i`` = certificate uncertainty, floored at 1 um so a zero does not dominate).

    Args:
        bars: certificates.
        ends_mm: target label -> (3,) position, mm, of every end that was reconstructed.
    Returns:
        (scale, its 1-sigma from the certificates alone). Raises `InputError` when no bar has
        both ends reconstructed.
    """
    num = den = 0.0
    used = 0
    for b in bars:
        if b.target_id_a not in ends_mm or b.target_id_b not in ends_mm:
            continue
        m = float(np.linalg.norm(np.asarray(ends_mm[b.target_id_a]) - ends_mm[b.target_id_b]))
        w = 1.0 / max(b.certificate_u_mm, 1e-3) ** 2
        num += w * m * b.certified_length_mm
        den += w * m * m
        used += 1
    if used == 0 or den <= 0.0:
        raise InputError("no scale bar has both ends reconstructed; scale cannot come from bars")
    return num / den, 1.0 / np.sqrt(den)


def evaluate_bars(
    bars: Sequence[ScaleBarSpec],
    ends_mm: Mapping[str, np.ndarray],
    gate: ScaleBarGateParams | None = None,
    n_images: Mapping[str, int] | None = None,
    length_sigma_mm: Mapping[int, float] | None = None,
) -> pd.DataFrame:
    """Measured length, residual against the certificate and the gate verdict per bar.

    Args:
        bars: certificates.
        ends_mm: target label -> (3,) adjusted position, mm (any frame related to the adjusted
            one by a rigid transform; lengths do not depend on it).
        gate: acceptance; TRITOP's by default.
        n_images: target label -> number of images that observed it (used observations); an
            end below ``gate.min_images`` makes the bar fail with NaN length.
        length_sigma_mm: bar_id -> standard deviation of the measured length from the
            network's covariance, mm, when the bar is an independent check (not observed in
            the adjustment); missing: NaN.
    Returns:
        DataFrame with `SCALE_BAR_COLUMNS`: bar_id int64, target_id_a/b str, length_mm,
        certified_length_mm, residual_mm (measured - certified), limit_mm float64, passed bool,
        length_sigma_mm, residual_z (residual / the length's and the certificate's standard
        uncertainties in quadrature: ~N(0, 1) when the network's sigmas are honest; NaN
        without a sigma) float64, plus ``detail`` str (why a bar failed, '' when it passed).
    """
    gate = gate or ScaleBarGateParams()
    rows = []
    for b in bars:
        limit = bar_limit_mm(b.certified_length_mm, gate)
        missing = []
        for t in (b.target_id_a, b.target_id_b):
            seen = n_images.get(t, 0) if n_images is not None else (2 if t in ends_mm else 0)
            if t not in ends_mm or seen < gate.min_images:
                missing.append(f"end {t} seen in {seen} image(s), need {gate.min_images}")
        if missing:
            length = residual = float("nan")
            passed, detail = False, "; ".join(missing)
        else:
            length = float(
                np.linalg.norm(np.asarray(ends_mm[b.target_id_a]) - ends_mm[b.target_id_b])
            )
            residual = length - b.certified_length_mm
            passed = bool(abs(residual) <= limit)
            detail = "" if passed else f"|residual| {abs(residual):.4f} mm > limit {limit:.4f} mm"
        sigma = float((length_sigma_mm or {}).get(int(b.bar_id), float("nan")))
        u = float(np.hypot(sigma, b.certificate_u_mm))
        z = residual / u if np.isfinite(residual) and np.isfinite(u) and u > 0 else float("nan")
        rows.append(
            {
                "bar_id": int(b.bar_id),
                "target_id_a": b.target_id_a,
                "target_id_b": b.target_id_b,
                "length_mm": length,
                "certified_length_mm": float(b.certified_length_mm),
                "residual_mm": residual,
                "limit_mm": limit,
                "passed": passed,
                "length_sigma_mm": sigma,
                "residual_z": z,
                "detail": detail,
            }
        )
    df = pd.DataFrame(rows, columns=[*SCALE_BAR_COLUMNS, "detail"])
    return df.astype({"bar_id": "int64", "passed": bool})


def bar_distances(
    bars: Sequence[ScaleBarSpec], point_of: Mapping[str, int], n_img: Mapping[str, int]
) -> np.ndarray:
    """(k, 4) the bars whose ends were both triangulated (seen in >= 2 images) as distance
    observations: network point a, point b, certified length mm, sigma mm (the certificate's,
    floored at 1 um as in `bar_scale_factor`)."""
    rows = [
        (point_of[b.target_id_a], point_of[b.target_id_b], b.certified_length_mm,
         max(b.certificate_u_mm, 1e-3))
        for b in bars
        if all(t in point_of and n_img.get(t, 0) >= 2 for t in (b.target_id_a, b.target_id_b))
    ]  # fmt: skip
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4)
