"""AICON 3D Studio flat files: `.phc` image points, `.scale` distances in; `.obc`/`.eor`/`.phc` out.

Pure text functions (text in, dataclasses out). Column meaning follows AICON's export as JAICOV
(applied-geodesy/bundle-adjustment) documents it:

- `.phc`: image no., point no., x mm, y mm, two per-point numbers AICON calls a-priori sigmas
  (its adjustment weighted every point with 0.0005 mm instead, see its protocol), AICON's
  residuals vx, vy (results: not read here), measuring-method code, active flag (0 = off),
  and a last number read as the camera no. (1 in every AICON file seen; the `.ior`'s camera).
- `.scale`: id, "name", point a, point b, length mm, sigma mm, active flag.
- `.obc` (results): point no., X, Y, Z mm, sX, sY, sZ mm, rays, active, two flags.
- `.eor` (results): image no., camera no., X0, Y0, Z0 mm, omega, phi, kappa rad, rotation
  order (0 = omega-phi-kappa), active, orientation state (3 = from the bundle adjustment).

Every error names the file, the line and the problem in one line.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass

import numpy as np

from ivmp_core.errors import InputError


@dataclass(frozen=True)
class ImagePoints:
    """Active measured image points: n rows.

    ``image_id``, ``point_id``, ``camera_id``: (n,) int64; ``xy_mm``: (n, 2) float64 image
    coordinates in mm (x right, y up, sensor centre); ``line``: (n,) int, the file line of each row.
    """

    image_id: np.ndarray
    point_id: np.ndarray
    camera_id: np.ndarray
    xy_mm: np.ndarray
    line: np.ndarray
    name: str = ".phc"


@dataclass(frozen=True)
class Distance:
    """One distance observation between two numbered points (a scale bar), mm."""

    distance_id: int
    label: str
    point_a: int
    point_b: int
    length_mm: float
    sigma_mm: float
    line: int


def _fields(name: str, line_no: int, line: str, count: int) -> list[str]:
    fields = line.split()
    if len(fields) < count:
        raise InputError(
            f"{name} line {line_no}: truncated ({len(fields)} of {count} fields): {line.strip()!r}"
        )
    return fields


def _number(name: str, line_no: int, text: str, kind: type = float) -> float:
    try:
        value = float(text) if kind is float else int(text)
    except ValueError:
        raise InputError(f"{name} line {line_no}: non-numeric field {text!r}") from None
    if not np.isfinite(value):
        raise InputError(f"{name} line {line_no}: field {text!r} is not finite")
    return value


def parse_phc(text: str, name: str = ".phc") -> ImagePoints:
    """`.phc` text -> the active `ImagePoints`; inactive rows (flag 0) are skipped."""
    images, points, cams, xy, lines = [], [], [], [], []
    seen: dict[tuple[int, int], int] = {}
    for i, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        f = _fields(name, i, line, 11)
        image, point = _number(name, i, f[0], int), _number(name, i, f[1], int)
        x, y = _number(name, i, f[2]), _number(name, i, f[3])
        for extra in f[4:11]:
            _number(name, i, extra)
        if _number(name, i, f[9], int) == 0:
            continue
        key = (int(image), int(point))
        if key in seen:
            raise InputError(
                f"{name} line {i}: point {point} measured twice in image {image} (first on line {seen[key]})"
            )
        seen[key] = i
        images.append(image)
        points.append(point)
        cams.append(_number(name, i, f[10], int))
        xy.append((x, y))
        lines.append(i)
    if not images:
        raise InputError(f"{name}: no active image point")
    return ImagePoints(
        np.array(images, dtype=np.int64),
        np.array(points, dtype=np.int64),
        np.array(cams, dtype=np.int64),
        np.array(xy, dtype=float).reshape(-1, 2),
        np.array(lines, dtype=int),
        name,
    )


def parse_scale(text: str, name: str = ".scale") -> list[Distance]:
    """`.scale` text -> active `Distance` list (sigma must be positive)."""
    out = []
    for i, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            f = shlex.split(line)
        except ValueError:
            raise InputError(f"{name} line {i}: unbalanced quote in {line.strip()!r}") from None
        if len(f) < 7:
            raise InputError(f"{name} line {i}: truncated ({len(f)} of 7 fields): {line.strip()!r}")
        did = _number(name, i, f[0], int)
        a, b = _number(name, i, f[2], int), _number(name, i, f[3], int)
        length, sigma = _number(name, i, f[4]), _number(name, i, f[5])
        if _number(name, i, f[6], int) == 0:
            continue
        if length <= 0 or sigma <= 0:
            raise InputError(f"{name} line {i}: length and sigma must be positive")
        if a == b:
            raise InputError(f"{name} line {i}: distance from point {a} to itself")
        out.append(Distance(int(did), f[1], int(a), int(b), length, sigma, i))
    return out


def check_observations(obs: ImagePoints, distances: list[Distance], scale_name: str) -> None:
    """Reject points seen in one image only and distances between points no image measures."""
    ids, first, counts = np.unique(obs.point_id, return_index=True, return_counts=True)
    once = counts < 2
    if once.any():
        k = int(np.flatnonzero(once)[0])
        raise InputError(
            f"{obs.name} line {obs.line[first[k]]}: point {ids[k]} is measured in one image only "
            f"(image {obs.image_id[first[k]]}); {int(once.sum())} such point(s)"
        )
    known = set(ids.tolist())
    for d in distances:
        for p in (d.point_a, d.point_b):
            if p not in known:
                raise InputError(
                    f"{scale_name} line {d.line}: distance {d.point_a}-{d.point_b}: point {p} "
                    f"is not measured in any image"
                )


def parse_obc(text: str, name: str = ".obc") -> dict[int, np.ndarray]:
    """AICON's result `.obc` -> {point no.: (6,) X, Y, Z, sX, sY, sZ mm} of active points (bench)."""
    out = {}
    for i, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        f = _fields(name, i, line, 9)
        if _number(name, i, f[8], int) == 0:
            continue
        out[int(_number(name, i, f[0], int))] = np.array([_number(name, i, v) for v in f[1:7]])
    return out


def parse_eor(text: str, name: str = ".eor") -> dict[int, np.ndarray]:
    """AICON's result `.eor` -> {image no.: (6,) X0, Y0, Z0 mm, omega, phi, kappa rad} (bench)."""
    out = {}
    for i, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        f = _fields(name, i, line, 8)
        out[int(_number(name, i, f[0], int))] = np.array([_number(name, i, v) for v in f[2:8]])
    return out


def format_obc(
    point_id: np.ndarray, xyz_mm: np.ndarray, sigma_mm: np.ndarray, rays: np.ndarray
) -> str:
    """Object points (n,), (n, 3), (n, 3), (n,) -> AICON `.obc` text."""
    rows = [
        f"{int(p):10d} {x:11.4f} {y:11.4f} {z:11.4f} {sx:11.4f} {sy:11.4f} {sz:11.4f} {int(r):2d}  1  1  0"
        for p, (x, y, z), (sx, sy, sz), r in zip(point_id, xyz_mm, sigma_mm, rays, strict=True)
    ]
    return "\n".join(rows) + "\n"


def format_eor(image_id: np.ndarray, camera_id: int, poses: np.ndarray) -> str:
    """Images (m,) and poses (m, 6) X0, Y0, Z0 mm, omega, phi, kappa rad -> AICON `.eor` text."""
    rows = [
        f"{int(i):8d} {camera_id:6d} {p[0]:12.5f} {p[1]:12.5f} {p[2]:12.5f} "
        f"{p[3]:14.8f} {p[4]:14.8f} {p[5]:14.8f} 0 1 3"
        for i, p in zip(image_id, poses, strict=True)
    ]
    return "\n".join(rows) + "\n"


def format_phc(obs: ImagePoints, sigma_mm: float, residual_mm: np.ndarray) -> str:
    """Image points with a-priori sigma and residuals (n, 2) mm -> AICON `.phc` text."""
    rows = [
        f"{int(i):8d} {int(p):8d} {x:.12f} {y:.12f} {sigma_mm:.12f} {sigma_mm:.12f} "
        f"{vx:.12f} {vy:.12f} 1 1 {int(c)}"
        for i, p, c, (x, y), (vx, vy) in zip(
            obs.image_id, obs.point_id, obs.camera_id, obs.xy_mm, residual_mm, strict=True
        )
    ]
    return "\n".join(rows) + "\n"
