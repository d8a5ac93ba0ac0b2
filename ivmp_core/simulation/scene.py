"""The simulated antenna scene: panels, deformation, targets and invar scale bars.

World frame (mm): the floor is ``z = 0`` with ``z`` up; the antenna stands on its long edge in
the vertical design plane ``y = 0``, its length along ``x`` from ``x = 0`` (the left end as seen
from the platform) and its width along ``z`` from ``antenna.bottom_mm`` upwards. The platform
works on the ``-y`` side, so a viewer facing the antenna sees ``x`` to the right and ``z`` up.
Design coordinates ``(u, v) = (x, z - bottom_mm)``. A deformation displaces the surface along
``+y`` (away from the platform): a target's true centre is ``(u, dev(u, v), bottom_mm + v)``.

A scene file (TOML, contract 2) maps section by section onto `SceneParams`:
``[antenna] length_mm, width_mm, ...``, ``[targets] count, ...``, ``[deformation] kind,
amplitude_mm, ...``, ``[scale_bars] ...`` and a top-level ``seed``.

Target IDs: a coded target's ID is its code ID (1..147 for 12 bits, 1..516 for 14 bits, as
decoded by `ivmp_core.targets.codes`); uncoded targets are numbered from
``targets.uncoded_id_start`` (1001). Scale-bar end targets are coded, with the IDs that follow
the panel's coded targets.

Panels, deformation, targets and scale bars build one frozen `Scene` and their layouts depend on
each other (targets on the deformed panels, bars beside them): ~450 lines kept together.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd
from pydantic import Field, model_validator

from ivmp_core.errors import InputError
from ivmp_core.params import Params
from ivmp_core.simulation.deformation import Deformation, DeformationParams, build_deformation
from ivmp_core.targets.codes import CodeRingGeometry, ring_sectors, valid_codes


class AntennaParams(Params):
    """``[antenna]``: size, split into panels along the length, height above the floor."""

    length_mm: float = Field(default=10000.0, gt=0.0)
    width_mm: float = Field(default=2500.0, gt=0.0)
    panels: int = Field(default=1, ge=1, le=50)
    gap_mm: float = Field(default=20.0, ge=0.0)
    bottom_mm: float = Field(default=300.0, ge=0.0)


class TargetParams(Params):
    """``[targets]``: how many, how many coded, their size and the code-ring layout.

    ``diameter_mm`` is the retro-reflective dot; the black mask of an uncoded target has
    ``mask_ratio`` dot radii, that of a coded target ``coded_mask_ratio`` (outside the ring).
    """

    count: int = Field(default=191, ge=4)
    coded_count: int = Field(default=40, ge=0)
    code_bits: Literal[12, 14] = 12
    diameter_mm: float = Field(default=12.0, gt=0.0)
    mask_ratio: float = Field(default=1.8, ge=1.0)
    coded_mask_ratio: float = Field(default=3.4, gt=1.0)
    ring: CodeRingGeometry = CodeRingGeometry()
    rows: int | None = Field(default=None, ge=1)
    edge_margin_mm: float = Field(default=100.0, ge=0.0)
    jitter_mm: float = Field(default=0.0, ge=0.0)
    uncoded_id_start: int = Field(default=1001, ge=1)

    @model_validator(mode="after")
    def _check(self) -> TargetParams:
        if self.coded_count > self.count:
            raise ValueError("coded_count exceeds count")
        if self.coded_mask_ratio <= self.ring.outer_radius_ratio:
            raise ValueError("coded_mask_ratio must exceed ring.outer_radius_ratio")
        return self


class ScaleBarParams(Params):
    """``[scale_bars]``: invar bars lying on the panel, one horizontal and one vertical.

    ``length_mm`` is the true distance between the end-target centres; the certificate says
    ``length_mm + certificate_error_mm``. End targets sit ``height_mm`` in front of the surface.
    """

    count: int = Field(default=2, ge=0, le=2)
    length_mm: float = Field(default=1000.0, gt=0.0)
    certificate_error_mm: float = 0.0
    width_mm: float = Field(default=45.0, gt=0.0)
    height_mm: float = Field(default=12.0, ge=0.0)
    overhang_mm: float = Field(default=40.0, ge=0.0)


class SceneParams(Params):
    """A whole scene file."""

    antenna: AntennaParams = AntennaParams()
    targets: TargetParams = TargetParams()
    deformation: DeformationParams = DeformationParams()
    scale_bars: ScaleBarParams = ScaleBarParams()
    seed: int = 0


@dataclass(frozen=True)
class ScaleBar:
    """One bar: end-target IDs, lengths (mm) and its top face as a world quad (4, 3) mm."""

    bar_id: int
    target_id_a: int
    target_id_b: int
    length_mm: float
    certified_length_mm: float
    face_mm: np.ndarray


@dataclass(frozen=True)
class Scene:
    """A built scene; all arrays are read-only, world frame, mm.

    Per target (N rows): ``target_id`` int64; ``code_id`` int64 (0 = uncoded); ``kind`` str
    ('panel' or 'bar'); ``centre_mm`` (N, 3); ``normal`` (N, 3) unit, pointing to the
    platform side; ``axis_x`` (N, 3) unit, the face frame's x (its y is ``normal x axis_x``),
    rotated by ``rotation_deg`` (N,) from the panel's horizontal; ``radius_mm`` (N,) dot radius;
    ``mask_radius_mm`` (N,); ``panel_id`` (N,) int64 (-1 for bar targets).
    """

    params: SceneParams
    panels_uv: np.ndarray  # (P, 4): u0, u1, v0, v1 in mm
    deformation: Deformation
    target_id: np.ndarray
    code_id: np.ndarray
    kind: np.ndarray
    centre_mm: np.ndarray
    normal: np.ndarray
    axis_x: np.ndarray
    rotation_deg: np.ndarray
    radius_mm: np.ndarray
    mask_radius_mm: np.ndarray
    panel_id: np.ndarray
    bars: tuple[ScaleBar, ...]

    @property
    def n_bits(self) -> int:
        return int(self.params.targets.code_bits)

    @property
    def ring(self) -> CodeRingGeometry:
        return self.params.targets.ring

    def sectors(self, code_id: int) -> np.ndarray:
        """Reflective sectors, bool (n_bits,), of a coded target (see `ring_sectors`)."""
        return ring_sectors(int(code_id), self.n_bits)

    def panel_corners_mm(self) -> np.ndarray:
        """(P, 4, 3) design-plane corners of each panel (lower-left, lower-right, upper-right,
        upper-left as seen from the platform), world mm."""
        z0 = self.params.antenna.bottom_mm
        out = np.zeros((len(self.panels_uv), 4, 3))
        for i, (u0, u1, v0, v1) in enumerate(self.panels_uv):
            out[i] = [[u0, 0, z0 + v0], [u1, 0, z0 + v0], [u1, 0, z0 + v1], [u0, 0, z0 + v1]]
        return out

    def targets_table(self) -> pd.DataFrame:
        """Every target (panel and scale bar) with its geometry; columns in the module doc."""
        return pd.DataFrame(
            {
                "target_id": self.target_id.astype(np.int64),
                "code_id": pd.Series(self.code_id, dtype="Int64").mask(self.code_id == 0),
                "kind": self.kind.astype(str),
                "x_mm": self.centre_mm[:, 0],
                "y_mm": self.centre_mm[:, 1],
                "z_mm": self.centre_mm[:, 2],
                "nx": self.normal[:, 0],
                "ny": self.normal[:, 1],
                "nz": self.normal[:, 2],
                "diameter_mm": 2.0 * self.radius_mm,
                "rotation_deg": self.rotation_deg,
                "panel_id": self.panel_id.astype(np.int64),
            }
        )

    def truth_targets(self) -> pd.DataFrame:
        """Contract 3 ``truth_targets``: panel targets only (bar targets stand off the surface),
        columns ``target_id`` int64, ``x_mm, y_mm, z_mm`` float64 (designed + deformed)."""
        sel = self.kind == "panel"
        return pd.DataFrame(
            {
                "target_id": self.target_id[sel].astype(np.int64),
                "x_mm": self.centre_mm[sel, 0],
                "y_mm": self.centre_mm[sel, 1],
                "z_mm": self.centre_mm[sel, 2],
            }
        )

    def scale_bars_table(self) -> pd.DataFrame:
        """One row per bar: ``bar_id, target_id_a, target_id_b`` int64, ``length_mm``
        (true) and ``certified_length_mm`` float64."""
        return pd.DataFrame(
            {
                "bar_id": np.array([b.bar_id for b in self.bars], dtype=np.int64),
                "target_id_a": np.array([b.target_id_a for b in self.bars], dtype=np.int64),
                "target_id_b": np.array([b.target_id_b for b in self.bars], dtype=np.int64),
                "length_mm": np.array([b.length_mm for b in self.bars], dtype=float),
                "certified_length_mm": np.array(
                    [b.certified_length_mm for b in self.bars], dtype=float
                ),
            }
        )


def panel_rectangles(antenna: AntennaParams, margin_mm: float = 0.0) -> np.ndarray:
    """(P, 4) ``u0, u1, v0, v1`` of the panels (shrunk by ``margin_mm``), design mm."""
    n = antenna.panels
    panel_len = (antenna.length_mm - (n - 1) * antenna.gap_mm) / n
    if panel_len <= 2.0 * margin_mm or antenna.width_mm <= 2.0 * margin_mm:
        raise InputError(
            f"panels of {panel_len:.0f} x {antenna.width_mm:.0f} mm leave no room inside the "
            f"{margin_mm:.0f} mm edge margin"
        )
    u0 = np.arange(n) * (panel_len + antenna.gap_mm)
    return np.stack(
        [
            u0 + margin_mm,
            u0 + panel_len - margin_mm,
            np.full(n, margin_mm),
            np.full(n, antenna.width_mm - margin_mm),
        ],
        axis=1,
    )


def _layout_uv(params: SceneParams) -> tuple[np.ndarray, np.ndarray]:
    """Near-uniform rows of exactly ``count`` positions over the panels: (N, 2) uv, panel ids."""
    t = params.targets
    rects = panel_rectangles(params.antenna, t.edge_margin_mm)
    usable = rects[:, 1] - rects[:, 0]
    total_u = float(usable.sum())
    height = float(rects[0, 3] - rects[0, 2])
    rows = t.rows or max(2, round(np.sqrt(t.count * height / total_u) + 0.5))
    per_row = np.full(rows, t.count // rows)
    per_row[: t.count % rows] += 1
    if per_row.min() < 2:
        raise InputError(f"{t.count} targets cannot fill {rows} rows (fewer than 2 per row)")
    uv, pid = [], []
    edges = np.concatenate([[0.0], np.cumsum(usable)])
    for r, n in enumerate(per_row):
        v = rects[0, 2] + height * (r / (rows - 1) if rows > 1 else 0.5)
        # Positions spread over the concatenated usable length, then mapped into the panels,
        # so gaps between panels never receive a target.
        s = np.linspace(0.0, total_u, n)
        k = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(rects) - 1)
        uv.append(np.stack([rects[k, 0] + (s - edges[k]), np.full(n, v)], axis=1))
        pid.append(k)
    return np.concatenate(uv), np.concatenate(pid)


def _farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` well-spread points (greedy farthest-point sampling from a corner)."""
    if k == 0:
        return np.zeros(0, dtype=np.int64)
    chosen = [int(np.argmin(points[:, 0] + points[:, 1]))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(chosen, dtype=np.int64)


def _surface(scene_p: SceneParams, defo: Deformation, uv: np.ndarray) -> tuple[np.ndarray, ...]:
    """World centres (N, 3), front normals (N, 3) and in-plane x axes (N, 3) at design uv."""
    u, v = uv[:, 0], uv[:, 1]
    dev = defo.deviation(u, v)
    gu, gv = defo.gradient(u, v)
    centre = np.stack([u, dev, scene_p.antenna.bottom_mm + v], axis=1)
    normal = np.stack([gu, -np.ones_like(u), gv], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    ax = np.array([1.0, 0.0, 0.0]) - normal[:, :1] * normal
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    return centre, normal, ax


def _place_bars(
    params: SceneParams, uv: np.ndarray, clearance: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Start/end design uv of each bar, clear of every target's mask (mm)."""
    sb, ant = params.scale_bars, params.antenna
    rects = panel_rectangles(ant, params.targets.edge_margin_mm)
    half = sb.length_mm / 2.0 + sb.overhang_mm
    candidates: list[list[tuple[np.ndarray, np.ndarray]]] = [[], []]
    vs = np.unique(uv[:, 1])
    for rect in rects:
        # Horizontal bar: along the middle between two target rows.
        for v in 0.5 * (vs[:-1] + vs[1:]) if len(vs) > 1 else [rect[2] + 0.5 * (rect[3] - rect[2])]:
            for cu in (
                np.linspace(rect[0] + half, rect[1] - half, 25)
                if rect[1] - rect[0] > 2 * half
                else []
            ):
                candidates[0].append(
                    (np.array([cu - sb.length_mm / 2, v]), np.array([cu + sb.length_mm / 2, v]))
                )
        # Vertical bar: along the panel's width, at any clear u.
        if rect[3] - rect[2] > 2 * half:
            cv = 0.5 * (rect[2] + rect[3])
            for cu in np.linspace(rect[0], rect[1], 200):
                candidates[1].append(
                    (np.array([cu, cv - sb.length_mm / 2]), np.array([cu, cv + sb.length_mm / 2]))
                )
    placed = []
    for b in range(sb.count):
        best, best_score = None, -np.inf
        # Prefer the horizontal bar near the left quarter and the vertical one near the right.
        goal = np.array([0.25 if b == 0 else 0.75, 0.5]) * [ant.length_mm, ant.width_mm]
        for a, e in candidates[b]:
            d = e - a
            t = np.clip(
                ((uv - a) @ d) / (d @ d),
                -sb.overhang_mm / sb.length_mm,
                1 + sb.overhang_mm / sb.length_mm,
            )
            gap = np.linalg.norm(uv - (a + t[:, None] * d), axis=1) - clearance - sb.width_mm / 2
            if gap.min() < 10.0:
                continue
            score = -float(np.linalg.norm(0.5 * (a + e) - goal))
            if score > best_score:
                best, best_score = (a, e), score
        if best is None:
            raise InputError(
                f"scale bar {b + 1} ({'horizontal' if b == 0 else 'vertical'}, {sb.length_mm:.0f} mm) "
                "cannot be placed clear of the targets; use fewer targets or a shorter bar"
            )
        placed.append(best)
    return placed


def build_scene(params: SceneParams) -> Scene:
    """Build the antenna, its deformation, the targets and the scale bars (pure, seeded).

    Raises:
        InputError: the targets do not fit, the codes run out, or a bar cannot be placed.
    """
    t, ant, sb = params.targets, params.antenna, params.scale_bars
    n_codes = len(valid_codes(t.code_bits))
    if t.coded_count + 2 * sb.count > n_codes:
        raise InputError(
            f"{t.coded_count} coded targets + {2 * sb.count} bar targets exceed the "
            f"{n_codes} valid {t.code_bits}-bit codes"
        )
    if t.uncoded_id_start <= n_codes:
        raise InputError(f"targets.uncoded_id_start must exceed {n_codes} (the last code ID)")
    rng = np.random.default_rng(params.seed)
    panel_rectangles(ant, t.edge_margin_mm)  # fail early when the targets' margin leaves no room
    panels_uv = panel_rectangles(ant)
    defo = build_deformation(params.deformation, ant.length_mm, ant.width_mm, panels_uv)

    uv, pid = _layout_uv(params)
    if t.jitter_mm > 0:
        rects = panel_rectangles(ant, t.edge_margin_mm)[pid]
        uv = np.clip(
            uv + rng.uniform(-t.jitter_mm, t.jitter_mm, uv.shape),
            rects[:, [0, 2]],
            rects[:, [1, 3]],
        )
    order = np.lexsort((uv[:, 0], uv[:, 1]))
    uv, pid = uv[order], pid[order].astype(np.int64)
    coded = np.zeros(len(uv), dtype=bool)
    coded[_farthest_points(uv, t.coded_count)] = True
    code_id = np.zeros(len(uv), dtype=np.int64)
    code_id[coded] = np.arange(1, t.coded_count + 1)
    target_id = code_id.copy()
    target_id[~coded] = t.uncoded_id_start + np.arange(int((~coded).sum()))
    radius = np.full(len(uv), t.diameter_mm / 2.0)
    mask = radius * np.where(coded, t.coded_mask_ratio, t.mask_ratio)
    centre, normal, axis_x = _surface(params, defo, uv)
    kinds = np.full(len(uv), "panel", dtype=object)

    bars, bar_rows = [], []
    for b, (a_uv, e_uv) in enumerate(_place_bars(params, uv, mask)):
        c2, n2, _ = _surface(params, defo, np.stack([a_uv, e_uv]))
        base_n = n2.mean(axis=0) / np.linalg.norm(n2.mean(axis=0))
        pa = c2[0] + sb.height_mm * base_n
        d = c2[1] - c2[0]
        d = d - (d @ base_n) * base_n
        d /= np.linalg.norm(d)
        pb = pa + sb.length_mm * d
        side = np.cross(base_n, d)
        ends = np.stack([pa - sb.overhang_mm * d, pb + sb.overhang_mm * d])
        face = np.stack(
            [
                ends[0] - side * sb.width_mm / 2,
                ends[1] - side * sb.width_mm / 2,
                ends[1] + side * sb.width_mm / 2,
                ends[0] + side * sb.width_mm / 2,
            ]
        )
        ida, idb = t.coded_count + 2 * b + 1, t.coded_count + 2 * b + 2
        ax = np.array([1.0, 0.0, 0.0]) - base_n[0] * base_n
        ax /= np.linalg.norm(ax)
        bar_rows.append((ida, pa, base_n, ax))
        bar_rows.append((idb, pb, base_n, ax))
        face.setflags(write=False)
        bars.append(
            ScaleBar(b + 1, ida, idb, sb.length_mm, sb.length_mm + sb.certificate_error_mm, face)
        )
    if bar_rows:
        ids = np.array([r[0] for r in bar_rows], dtype=np.int64)
        target_id = np.concatenate([target_id, ids])
        code_id = np.concatenate([code_id, ids])
        centre = np.concatenate([centre, np.stack([r[1] for r in bar_rows])])
        normal = np.concatenate([normal, np.stack([r[2] for r in bar_rows])])
        axis_x = np.concatenate([axis_x, np.stack([r[3] for r in bar_rows])])
        radius = np.concatenate([radius, np.full(len(ids), t.diameter_mm / 2.0)])
        mask = np.concatenate([mask, np.full(len(ids), t.diameter_mm / 2.0 * t.coded_mask_ratio)])
        pid = np.concatenate([pid, np.full(len(ids), -1)])
        kinds = np.concatenate([kinds, np.full(len(ids), "bar", dtype=object)])

    # Stickers go on at random in-plane angles; only coded rings make the angle visible.
    rotation = np.where(code_id > 0, rng.uniform(0.0, 360.0, len(target_id)), 0.0)
    rot = np.radians(rotation)[:, None]
    axis_x = np.cos(rot) * axis_x + np.sin(rot) * np.cross(normal, axis_x)
    arrays = [
        target_id,
        code_id,
        kinds,
        centre,
        normal,
        axis_x,
        rotation,
        radius,
        mask,
        pid,
        panels_uv,
    ]
    for arr in arrays:
        arr.setflags(write=False)
    return Scene(
        params=params,
        panels_uv=panels_uv,
        deformation=defo,
        target_id=target_id,
        code_id=code_id,
        kind=kinds,
        centre_mm=centre,
        normal=normal,
        axis_x=axis_x,
        rotation_deg=rotation,
        radius_mm=radius,
        mask_radius_mm=mask,
        panel_id=pid,
        bars=tuple(bars),
    )
