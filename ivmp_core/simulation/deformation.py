"""Deformation of the antenna surface away from its design plane.

A deformation is a smooth deviation field ``dev(u, v)`` in mm over the antenna's 2D design
coordinates (``u`` along the length from the left end, ``v`` along the width from the lower
edge, both mm). Positive deviation points away from the measuring side (world +y, see
`ivmp_core.simulation.scene`). Every kind is a unit shape scaled so that the peak |deviation| over the
panels' surface equals ``|amplitude_mm|`` exactly; the sign of ``amplitude_mm`` sets the sign
of the deviation where the shape peaks (the centre for bow, waves and dent).

Kinds: ``none``; ``bow`` (parabolic sag along the length, zero at both ends); ``twist``
(hyperbolic paraboloid, peaks at the corners); ``waves`` (cosine along the length, and across
the width when ``wavelength_width_mm`` is set); ``dent`` (Gaussian of ``sigma_mm``); ``random``
(a seeded sum of plane waves with wavelengths between ``min_wavelength_mm`` and twice the
length, amplitude decaying with spatial frequency).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field
from scipy.optimize import minimize

from ivmp_core.errors import InputError
from ivmp_core.params import Params

DeformationKind = Literal["none", "bow", "twist", "waves", "dent", "random"]


class DeformationParams(Params):
    """``[deformation]`` section of a scene file."""

    kind: DeformationKind = "bow"
    amplitude_mm: float = 1.0
    center_u_mm: float | None = None
    center_v_mm: float | None = None
    wavelength_mm: float = Field(default=2500.0, gt=0.0)
    wavelength_width_mm: float | None = Field(default=None, gt=0.0)
    sigma_mm: float = Field(default=400.0, gt=0.0)
    min_wavelength_mm: float = Field(default=1500.0, gt=0.0)
    modes: int = Field(default=12, ge=1, le=200)
    seed: int = 0


@dataclass(frozen=True)
class Deformation:
    """A scaled deformation field; evaluate with `deviation` and `gradient`.

    ``peak_uv_mm`` is where |deviation| reaches ``|amplitude_mm|`` on the panels.
    """

    kind: str
    amplitude_mm: float
    scale: float
    center_uv_mm: tuple[float, float]
    half_size_mm: tuple[float, float]
    wavelength_mm: float
    wavelength_width_mm: float | None
    sigma_mm: float
    wave_vectors: np.ndarray  # (M, 2) rad/mm, random kind only
    wave_amplitudes: np.ndarray  # (M,)
    wave_phases: np.ndarray  # (M,) rad
    peak_uv_mm: tuple[float, float]

    def deviation(self, u_mm: np.ndarray, v_mm: np.ndarray) -> np.ndarray:
        """Deviation in mm at design coordinates (any matching shapes, mm); float64."""
        return self.scale * _shape(self, np.asarray(u_mm, float), np.asarray(v_mm, float))[0]

    def gradient(self, u_mm: np.ndarray, v_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(d dev/du, d dev/dv), dimensionless slopes, float64 arrays shaped like the input."""
        _, gu, gv = _shape(self, np.asarray(u_mm, float), np.asarray(v_mm, float))
        return self.scale * gu, self.scale * gv


def _shape(d: Deformation, u: np.ndarray | float, v: np.ndarray | float) -> tuple[np.ndarray, ...]:
    """Unit shape f and its partial derivatives at (u, v)."""
    cu, cv = d.center_uv_mm
    hu, hv = d.half_size_mm
    du, dv = np.asarray(u, float) - cu, np.asarray(v, float) - cv
    zero = np.zeros(np.broadcast(u, v).shape)
    if d.kind == "none":
        return zero, zero, zero
    if d.kind == "bow":
        return 1.0 - (du / hu) ** 2, -2.0 * du / hu**2 + zero, zero
    if d.kind == "twist":
        return du * dv / (hu * hv), dv / (hu * hv) + zero, du / (hu * hv) + zero
    if d.kind == "waves":
        ku = 2.0 * np.pi / d.wavelength_mm
        kv = 0.0 if d.wavelength_width_mm is None else 2.0 * np.pi / d.wavelength_width_mm
        cu_, su_ = np.cos(ku * du), np.sin(ku * du)
        cv_, sv_ = np.cos(kv * dv), np.sin(kv * dv)
        return cu_ * cv_, -ku * su_ * cv_, -kv * cu_ * sv_
    if d.kind == "dent":
        g = np.exp(-(du**2 + dv**2) / (2.0 * d.sigma_mm**2))
        return g, -du / d.sigma_mm**2 * g, -dv / d.sigma_mm**2 * g
    if d.kind == "random":
        k = d.wave_vectors
        phase = np.multiply.outer(du, k[:, 0]) + np.multiply.outer(dv, k[:, 1]) + d.wave_phases
        f = np.cos(phase) @ d.wave_amplitudes
        s = -np.sin(phase) * d.wave_amplitudes
        return f, s @ k[:, 0], s @ k[:, 1]
    raise InputError(f"unknown deformation kind {d.kind!r}")


def _peak_abs(d: Deformation, panels_uv: np.ndarray) -> tuple[float, tuple[float, float]]:
    """Peak |f| of the unit shape over the panel rectangles, by grid search + bounded polish."""
    feature_mm = {
        "dent": d.sigma_mm,
        "waves": min(d.wavelength_mm, d.wavelength_width_mm or np.inf),
        "random": 2.0
        * np.pi
        / max(float(np.max(np.linalg.norm(d.wave_vectors, axis=1), initial=0.0)), 1e-9),
    }.get(d.kind, 2500.0)
    best, best_uv = -1.0, (0.0, 0.0)
    for u0, u1, v0, v1 in panels_uv:
        # ~24 samples per feature puts a node within a few percent of every local extremum,
        # so the polish below starts in the right basin.
        nu = int(np.clip(24 * (u1 - u0) / feature_mm, 9, 1201))
        nv = int(np.clip(24 * (v1 - v0) / feature_mm, 9, 601))
        gu, gv = np.meshgrid(np.linspace(u0, u1, nu), np.linspace(v0, v1, nv))
        f = np.abs(_shape(d, gu, gv)[0])
        order = np.argsort(f, axis=None)[::-1][:6]
        for idx in order:
            start = np.array([gu.flat[idx], gv.flat[idx]])
            sign = 1.0 if _shape(d, start[0], start[1])[0] >= 0 else -1.0

            def neg(p: np.ndarray, sign: float = sign) -> tuple[float, np.ndarray]:
                f0, fu, fv = _shape(d, p[0], p[1])
                return -sign * float(f0), -sign * np.array([float(fu), float(fv)])

            res = minimize(
                neg,
                start,
                jac=True,
                method="L-BFGS-B",
                bounds=[(u0, u1), (v0, v1)],
                options={"ftol": 1e-16, "gtol": 1e-14, "maxiter": 200},
            )
            for cand in (res.x, start):
                val = abs(float(_shape(d, cand[0], cand[1])[0]))
                if val > best:
                    best, best_uv = val, (float(cand[0]), float(cand[1]))
    return best, best_uv


def build_deformation(
    params: DeformationParams, length_mm: float, width_mm: float, panels_uv: np.ndarray
) -> Deformation:
    """Scale the chosen shape so that its peak |deviation| on the panels is ``|amplitude_mm|``.

    Args:
        params: the ``[deformation]`` section.
        length_mm, width_mm: antenna size (the shape's natural extent).
        panels_uv: (P, 4) float, rectangles ``u0, u1, v0, v1`` (mm) where the surface exists.
    Raises:
        InputError: the shape vanishes on the panels (e.g. a dent centred far outside them).
    """
    cu = length_mm / 2.0 if params.center_u_mm is None else params.center_u_mm
    cv = width_mm / 2.0 if params.center_v_mm is None else params.center_v_mm
    rng = np.random.default_rng(params.seed)
    m = params.modes if params.kind == "random" else 0
    # Wavelengths log-uniform between the shortest allowed and twice the length, directions
    # uniform: an isotropic smooth field whose largest features span the whole panel.
    longest = 2.0 * max(length_mm, width_mm)
    lam = np.exp(rng.uniform(np.log(min(params.min_wavelength_mm, longest)), np.log(longest), m))
    theta = rng.uniform(0.0, np.pi, m)
    kvec = (2.0 * np.pi / lam)[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    amps = rng.normal(size=m) * lam / lam.max() if m else np.zeros(0)
    proto = Deformation(
        kind=params.kind,
        amplitude_mm=params.amplitude_mm,
        scale=1.0,
        center_uv_mm=(float(cu), float(cv)),
        half_size_mm=(length_mm / 2.0, width_mm / 2.0),
        wavelength_mm=params.wavelength_mm,
        wavelength_width_mm=params.wavelength_width_mm,
        sigma_mm=params.sigma_mm,
        wave_vectors=kvec.reshape(m, 2),
        wave_amplitudes=amps,
        wave_phases=rng.uniform(0.0, 2.0 * np.pi, m),
        peak_uv_mm=(float(cu), float(cv)),
    )
    if params.kind == "none" or params.amplitude_mm == 0.0:
        return Deformation(**{**proto.__dict__, "kind": "none", "scale": 0.0})
    peak, where = _peak_abs(proto, np.asarray(panels_uv, float).reshape(-1, 4))
    if peak < 1e-9:
        raise InputError(f"deformation {params.kind!r} is zero everywhere on the panels")
    sign = 1.0 if float(_shape(proto, where[0], where[1])[0]) >= 0 else -1.0
    return Deformation(
        **{**proto.__dict__, "scale": sign * params.amplitude_mm / peak, "peak_uv_mm": where}
    )
