"""Optics and sensor of the simulated camera: radiometry, vignetting, PSF, noise, quantisation.

Retro-reflective radiance is ``retro_e * g(incidence) * (reference_range / range)^2`` with
``g = ((cos i - cos i_c) / (1 - cos i_c))^p`` (zero past the cut-off angle i_c): the ring flash
sits on the lens axis, so the return falls off with the entrance angle and the flash's
inverse-square spread. Vignetting is ``cos^4`` of the field angle (raised to ``vignetting``).
The point-spread function of a target at depth d: defocus disc (thin lens, ``f_number``,
``focus_mm``), diffraction (Gaussian, sigma = 0.42 lambda N) and linear motion blur. The sensor
adds shot + read noise, clips at the full well, adds the black level and quantises to 8 or 16
bits.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from pydantic import Field
from scipy.special import ndtri

from ivmp_core.geometry.camera_model import CameraIntrinsics
from ivmp_core.params import Params

WAVELENGTH_MM = 550e-6
# The light levels that an exposure time scales (all of them: everything is lit by the flash).
LIGHT_FIELDS = ("retro_e", "panel_e", "mask_e", "bar_e", "floor_e", "far_e")


class RenderParams(Params):
    """Exposure, optics and sensor of the simulated cameras (electrons unless stated)."""

    bit_depth: Literal[8, 16] = 8
    full_well_e: float = Field(default=20000.0, gt=0.0)
    read_noise_e: float = Field(default=8.0, ge=0.0)
    black_level_dn8: float = Field(default=4.0, ge=0.0)
    noise: bool = True
    retro_e: float = Field(default=14000.0, ge=0.0)
    retro_cutoff_deg: float = Field(default=80.0, gt=0.0, le=90.0)
    retro_exponent: float = Field(default=1.0, gt=0.0)
    reference_range_mm: float = Field(default=3536.0, gt=0.0)
    panel_e: float = Field(default=800.0, ge=0.0)
    texture_contrast: float = Field(default=0.25, ge=0.0, le=1.0)
    mask_e: float = Field(default=60.0, ge=0.0)
    bar_e: float = Field(default=300.0, ge=0.0)
    floor_e: float = Field(default=350.0, ge=0.0)
    far_e: float = Field(default=150.0, ge=0.0)
    vignetting: float = Field(default=1.0, ge=0.0)
    f_number: float | None = Field(default=8.0, gt=0.0)
    focus_mm: float = Field(default=3500.0, gt=0.0)
    diffraction: bool = True
    motion_blur_px: float = Field(default=0.0, ge=0.0)
    motion_angle_deg: float = 0.0
    supersample: int = Field(default=8, ge=1, le=64)
    background_binning: int = Field(default=16, ge=1)

    def ideal(self) -> RenderParams:
        """The same exposure without noise, blur or vignetting, in 16 bits (for truth tests)."""
        return self.model_copy(
            update={
                "noise": False,
                "f_number": None,
                "diffraction": False,
                "motion_blur_px": 0.0,
                "vignetting": 0.0,
                "bit_depth": 16,
            }
        )


_NORMAL_LUT = ndtri((np.arange(65536) + 0.5) / 65536.0)
_NORMAL_LUT = ((_NORMAL_LUT - _NORMAL_LUT.mean()) / _NORMAL_LUT.std()).astype(np.float32)


def with_exposure(p: RenderParams, factor: float) -> RenderParams:
    """``p`` with every light level scaled by ``factor`` (an exposure time relative to p's)."""
    return p.model_copy(update={f: getattr(p, f) * float(factor) for f in LIGHT_FIELDS})


def retro_gain(cos_inc: np.ndarray, p: RenderParams) -> np.ndarray:
    """Relative retro-reflective return g(incidence), float64 in [0, 1], shaped like input."""
    c = np.cos(np.radians(p.retro_cutoff_deg))
    return np.clip((cos_inc - c) / (1.0 - c), 0.0, None) ** p.retro_exponent


def vignette(xy: np.ndarray, p: RenderParams) -> np.ndarray:
    """Relative illumination at undistorted normalised coordinates (..., 2) -> (...)."""
    return (1.0 / (1.0 + (xy**2).sum(axis=-1))) ** (2.0 * p.vignetting)


def point_spread(depth_mm: float, camera: CameraIntrinsics, p: RenderParams) -> np.ndarray | None:
    """Normalised float32 PSF kernel for a target at ``depth_mm``, or None when sharp."""
    pix_mm = camera.pixel_um / 1000.0
    f = camera.focal_mm
    disc = 0.0
    sigma = 0.0
    if p.f_number is not None:
        disc = (
            f * f / (p.f_number * (p.focus_mm - f)) * abs(depth_mm - p.focus_mm) / depth_mm / pix_mm
        )
        if p.diffraction:
            sigma = 0.42 * WAVELENGTH_MM * p.f_number / pix_mm
    disc = min(disc, 40.0)  # a target this far out of focus is lost anyway; bound the tile
    length = p.motion_blur_px
    if disc < 0.3 and sigma < 0.2 and length < 0.3:
        return None
    radius = int(np.ceil(disc / 2 + 3 * sigma + length / 2)) + 1
    size = 2 * radius + 1
    s = (np.arange(size * 4) + 0.5) / 4 - radius - 0.5
    gx, gy = np.meshgrid(s, s)
    k = (gx**2 + gy**2 <= max(disc / 2, 0.25) ** 2).astype(np.float32)
    k = k.reshape(size, 4, size, 4).mean(axis=(1, 3))
    if sigma >= 0.2:
        k = cv2.GaussianBlur(k, (size, size), sigma, borderType=cv2.BORDER_CONSTANT)
    if length >= 0.3:
        line = np.zeros((size, size), np.float32)
        a = np.radians(p.motion_angle_deg)
        for tt in np.linspace(-length / 2, length / 2, max(2, int(4 * length))):
            x, y = radius + tt * np.cos(a), radius + tt * np.sin(a)
            x0, y0 = int(np.floor(x)), int(np.floor(y))
            fx, fy = x - x0, y - y0
            for dx, dy, wgt in (
                (0, 0, (1 - fx) * (1 - fy)),
                (1, 0, fx * (1 - fy)),
                (0, 1, (1 - fx) * fy),
                (1, 1, fx * fy),
            ):
                if 0 <= x0 + dx < size and 0 <= y0 + dy < size:
                    line[y0 + dy, x0 + dx] += wgt
        k = cv2.filter2D(k, -1, line / line.sum(), borderType=cv2.BORDER_CONSTANT)
    return (k / k.sum()).astype(np.float32)


def expose(irradiance: np.ndarray, p: RenderParams, rng: np.random.Generator) -> np.ndarray:
    """Noise, full well, black level and quantisation, in row stripes to bound memory.

    Shot + read noise is Gaussian with variance ``signal + read^2`` (the Poisson limit; our
    darkest pixels hold ~100 e-), drawn by inverse-CDF lookup of 16-bit uniforms, which is
    several times faster than ``standard_normal`` and matches it to |z| < 4.2.
    """
    max_dn = 255 if p.bit_depth == 8 else 65535
    out = np.empty(irradiance.shape, dtype=np.uint8 if p.bit_depth == 8 else np.uint16)
    gain = max_dn / p.full_well_e
    offset = p.black_level_dn8 * max_dn / 255.0
    read2 = float(p.read_noise_e**2)
    for r0 in range(0, irradiance.shape[0], 256):
        s = irradiance[r0 : r0 + 256]
        if p.noise:
            noise = _NORMAL_LUT[rng.integers(0, 65536, size=s.shape, dtype=np.uint16)]
            # np.sqrt, not cv2.sqrt: IEEE square roots are exact, so a seed gives the same image.
            s = cv2.add(s, cv2.multiply(noise, np.sqrt(cv2.add(cv2.max(s, 0.0), read2))))
        s = cv2.max(cv2.min(s, p.full_well_e), 0.0)
        if p.bit_depth == 8:
            out[r0 : r0 + 256] = cv2.convertScaleAbs(s, alpha=gain, beta=offset)
        else:
            s = s * np.float32(gain) + np.float32(offset + 0.5)
            out[r0 : r0 + 256] = np.minimum(s, np.float32(max_dn)).astype(np.uint16)
    return out
