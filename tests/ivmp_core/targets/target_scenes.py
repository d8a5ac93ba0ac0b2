"""Analytic test images of circular (coded) targets with exact truth, for the extraction tests.

Each target is a circle (optionally with an AICON code ring) on a plane seen by a pinhole
camera; every pixel is supersampled through the exact plane-to-image homography, then the
image is blurred (Gaussian PSF), given Gaussian noise and quantised. Truth is the projection of
the circle centre (not the ellipse centre) plus the exact ellipse centre from
`ivmp_core.targets.centre_bias`, so tests can score either.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np

from ivmp_core.targets.centre_bias import ellipse_axes_px, ellipse_centres_px, projected_centres_px
from ivmp_core.targets.codes import CodeRingGeometry, ring_sectors

FOCAL_PX = 24.0 / 0.0055  # IVMP: 24 mm lens, 5.5 um pixels


@dataclass(frozen=True)
class SceneTarget:
    centre_cam_mm: np.ndarray  # (3,)
    normal_cam: np.ndarray  # (3,) unit, pointing towards the camera
    radius_mm: float
    code_id: int | None = None
    roll_deg: float = 0.0  # in-plane rotation of the code ring


def camera_matrix(width: int, height: int, focal_px: float = FOCAL_PX) -> np.ndarray:
    return np.array(
        [[focal_px, 0.0, (width - 1) / 2.0], [0.0, focal_px, (height - 1) / 2.0], [0, 0, 1.0]]
    )


def _plane_frame(target: SceneTarget) -> np.ndarray:
    """(3, 3) columns: face-frame x, face-frame y, centre. Face frame as seen facing the target.

    A viewer facing the target looks along -normal; with the camera's y axis pointing down the
    image, face-frame y up is the projection of camera -y onto the plane.
    """
    n = target.normal_cam / np.linalg.norm(target.normal_cam)
    up = np.array([0.0, -1.0, 0.0])
    y = up - (up @ n) * n
    if np.linalg.norm(y) < 1e-6:
        y = np.array([0.0, 0.0, 1.0]) - n[2] * n
    y /= np.linalg.norm(y)
    x = np.cross(y, n)  # right-handed face frame (x, y, n): n towards the viewer
    roll = np.deg2rad(target.roll_deg)
    xr = np.cos(roll) * x + np.sin(roll) * y
    yr = -np.sin(roll) * x + np.cos(roll) * y
    return np.stack([xr, yr, target.centre_cam_mm], axis=1)


def render_scene(
    width: int,
    height: int,
    targets: list[SceneTarget],
    *,
    background: float = 25.0,
    foreground: float = 220.0,
    blur_sigma_px: float = 0.7,
    noise_sigma: float = 2.0,
    supersample: int = 6,
    n_bits: int = 14,
    dtype: type = np.uint8,
    seed: int = 0,
    ring: CodeRingGeometry | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Render the targets; returns (image (H, W) ``dtype``, truth arrays).

    truth: ``uv_px`` (N, 2) projected circle centres, ``ellipse_uv_px`` (N, 2) exact ellipse
    centres, ``axes_px`` (N, 2) semi-axes, ``incidence_deg`` (N,), ``code_id`` (N,) int
    (0 = uncoded), ``visible`` (N,) bool (whole target including its ring inside the image,
    3 px margin), ``detectable`` (N,) bool (visible, >= 6 px minor diameter, <= 70 deg).
    """
    ring = ring or CodeRingGeometry()
    k = camera_matrix(width, height)
    reflect = np.zeros((height, width), np.float32)
    s = supersample
    offsets = (np.arange(s) + 0.5) / s - 0.5
    visible = []
    for target in targets:
        frame = _plane_frame(target)
        h = k @ frame
        h_inv = np.linalg.inv(h)
        outer = ring.outer_radius_ratio if target.code_id else 1.0
        rim = target.radius_mm * outer * 1.05
        t = np.linspace(0, 2 * np.pi, 64)
        rim_pts = h @ np.stack([rim * np.cos(t), rim * np.sin(t), np.ones_like(t)])
        rim_uv = rim_pts[:2] / rim_pts[2]
        u0, v0 = np.floor(rim_uv.min(axis=1)).astype(int) - 2
        u1, v1 = np.ceil(rim_uv.max(axis=1)).astype(int) + 2
        visible.append(u0 >= 3 and v0 >= 3 and u1 <= width - 4 and v1 <= height - 4)
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, width - 1), min(v1, height - 1)
        if u1 <= u0 or v1 <= v0:
            continue
        uu = np.arange(u0, u1 + 1)[None, :, None, None] + offsets[None, None, None, :]
        vv = np.arange(v0, v1 + 1)[:, None, None, None] + offsets[None, None, :, None]
        uu, vv = np.broadcast_arrays(uu, vv)
        q = h_inv @ np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
        x, y = q[0] / q[2], q[1] / q[2]
        r = np.hypot(x, y) / target.radius_mm
        on = r <= 1.0
        if target.code_id:
            sectors = ring_sectors(target.code_id, n_bits)
            phi = np.mod(np.arctan2(y, x), 2 * np.pi)
            sector = np.minimum((phi / (2 * np.pi) * n_bits).astype(int), n_bits - 1)
            in_ring = (r >= ring.inner_radius_ratio) & (r <= ring.outer_radius_ratio)
            on |= in_ring & sectors[sector]
        cover = on.reshape(uu.shape).mean(axis=(2, 3)).astype(np.float32)
        patch = reflect[v0 : v1 + 1, u0 : u1 + 1]
        np.maximum(patch, cover, out=patch)
    img = background + (foreground - background) * reflect
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    rng = np.random.default_rng(seed)
    img = img + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    top = float(np.iinfo(dtype).max) if np.issubdtype(dtype, np.integer) else np.inf
    out = np.clip(np.rint(img) if top < np.inf else img, 0, top).astype(dtype)
    centres = np.array([t.centre_cam_mm for t in targets], dtype=float)
    normals = np.array([t.normal_cam for t in targets], dtype=float)
    radii = np.array([t.radius_mm for t in targets], dtype=float)
    axes = ellipse_axes_px(k, centres, normals, radii)
    sight = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    incidence = np.degrees(np.arccos(np.abs(np.sum(sight * normals, axis=1))))
    truth = {
        "uv_px": projected_centres_px(k, centres),
        "axes_px": axes,
        "incidence_deg": incidence,
        # What an extractor must find: inside the image and not degenerate (dot >= 6 px
        # across its minor axis, seen at <= 70 deg incidence).
        "detectable": np.array(visible, dtype=bool) & (2 * axes[:, 1] >= 6.0) & (incidence <= 70.0),
        "ellipse_uv_px": ellipse_centres_px(k, centres, normals, radii),
        "code_id": np.array([t.code_id or 0 for t in targets]),
        "visible": np.array(visible, dtype=bool),
        "centres_cam_mm": centres,
        "normals_cam": normals,
        "radius_mm": radii,
    }
    return out, truth


def panel_targets(
    width: int,
    height: int,
    *,
    standoff_mm: float = 2500.0,
    tilt_deg: float = 45.0,
    spacing_mm: float = 90.0,
    radius_mm: tuple[float, float] = (5.0, 10.0),
    coded_fraction: float = 0.3,
    n_bits: int = 14,
    seed: int = 0,
) -> list[SceneTarget]:
    """A grid of targets on a plane tilted about the camera's vertical axis, jittered."""
    rng = np.random.default_rng(seed)
    tilt = np.deg2rad(tilt_deg)
    normal = np.array([np.sin(tilt), 0.0, -np.cos(tilt)])
    along = np.array([np.cos(tilt), 0.0, np.sin(tilt)])
    down = np.array([0.0, 1.0, 0.0])
    k = camera_matrix(width, height)
    origin = np.array([0.0, 0.0, standoff_mm])
    extent = 0.7 * standoff_mm * max(width, height) / k[0, 0]
    n_side = int(extent / spacing_mm) + 1
    max_id = 516 if n_bits == 14 else 147
    # IDs repeat only when a scene holds more coded targets than there are codes.
    ids = itertools.cycle(rng.permutation(np.arange(1, max_id + 1)).tolist())
    targets = []
    for i in range(-n_side, n_side + 1):
        for j in range(-n_side, n_side + 1):
            jitter = rng.uniform(-0.15, 0.15, 2) * spacing_mm
            centre = (
                origin + (i * spacing_mm + jitter[0]) * along + (j * spacing_mm + jitter[1]) * down
            )
            if centre[2] <= 100:
                continue
            p = k @ centre
            u, v = p[:2] / p[2]
            if not (-40 <= u <= width + 40 and -40 <= v <= height + 40):
                continue
            coded = rng.uniform() < coded_fraction
            targets.append(
                SceneTarget(
                    centre_cam_mm=centre,
                    normal_cam=normal,
                    radius_mm=float(rng.uniform(*radius_mm)),
                    code_id=int(next(ids)) if coded else None,
                    roll_deg=float(rng.uniform(0, 360)),
                )
            )
    return targets


def paper_texture(shape: tuple[int, ...], seed: int, sigma_levels: float = 3.0) -> np.ndarray:
    """Paper-like texture (float32, zero mean, std ``sigma_levels`` grey levels): white noise
    blurred with a 1.2 px Gaussian, so bumps are about the size of a small dot."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.normal(0, 1, shape).astype(np.float32), (0, 0), 1.2)
    return texture * np.float32(sigma_levels / texture.std())
