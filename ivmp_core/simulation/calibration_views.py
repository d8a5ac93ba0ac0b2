"""Simulated calibration campaign: a dot plate imaged by the rig at realistic, tilted poses.

What a user does before an inspection campaign, in simulation: a flat plate carrying a plain
``cols x rows`` grid of retro-reflective dots (each on its black mask, like the panel's uncoded
targets) is held at ~10-20 poses in front of the rig, tilted about both plate axes, rolled a
little, at distances around the working standoff and spread over the field that the two
cameras share. Both cameras image it through `ivmp_core.simulation.render` with the simulation's
*true* cameras, the same noise, blur and quantisation as the panel images; the existing
calibration code (`ivmp_core.calibration.binocular.calibrate_rig`) then turns the images into the
processing rig, exactly as it would turn a real campaign's images into one.

Frames: the plate is a `Scene` whose "antenna" is the plate itself, standing in the world's
``y = 0`` plane (see `ivmp_core.simulation.scene`); the views move the rig, not the plate, which
is the same relative geometry. Plate frame: origin at the plate centre, x along the dot columns
(world +x), y along the rows downwards (world -z), z into the plate (world +y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from ivmp_core.calibration.board import Board
from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS, Rig, project
from ivmp_core.geometry.kinematics import invert, rot_x, rot_y, rot_z, transform
from ivmp_core.params import Params
from ivmp_core.simulation.deformation import DeformationParams, build_deformation
from ivmp_core.simulation.imaging import RenderParams, with_exposure
from ivmp_core.simulation.render import render_rig
from ivmp_core.simulation.scene import AntennaParams, Scene, SceneParams, TargetParams

# Columns of world_from_plate: plate x = world +x, plate y = world -z, plate z = world +y.
_WORLD_FROM_PLATE_R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class PlateParams(Params):
    """The calibration plate: a plain symmetric dot grid (no markers), seen whole in each view.

    ``cols != rows`` so that the grid's orientation is defined up to a half turn (which maps the
    grid onto itself); ``spacing_mm`` is the dot pitch, ``dot_diameter_mm`` the retro dot.
    """

    cols: int = Field(default=13, ge=3, le=60)
    rows: int = Field(default=9, ge=3, le=60)
    spacing_mm: float = Field(default=130.0, gt=0.0, le=2000.0, allow_inf_nan=False)
    dot_diameter_mm: float = Field(default=28.0, gt=0.0, le=500.0, allow_inf_nan=False)
    mask_ratio: float = Field(default=1.8, ge=1.0, le=3.0, allow_inf_nan=False)
    border_mm: float = Field(default=80.0, ge=0.0, le=2000.0, allow_inf_nan=False)
    stand_height_mm: float = Field(default=1200.0, ge=0.0, le=10000.0, allow_inf_nan=False)

    def board(self) -> Board:
        return Board(kind="circles", cols=self.cols, rows=self.rows, spacing_mm=self.spacing_mm)


class ViewParams(Params):
    """How the plate is presented: number of views, distances, tilts, roll, field coverage."""

    n_views: int = Field(default=16, ge=3, le=60)
    min_distance_mm: float = Field(default=2200.0, gt=0.0, le=50000.0, allow_inf_nan=False)
    max_distance_mm: float = Field(default=3200.0, gt=0.0, le=50000.0, allow_inf_nan=False)
    max_tilt_deg: float = Field(default=30.0, ge=0.0, le=60.0, allow_inf_nan=False)
    max_roll_deg: float = Field(default=12.0, ge=0.0, le=40.0, allow_inf_nan=False)
    field_fraction: float = Field(default=0.8, gt=0.0, le=1.0, allow_inf_nan=False)
    margin_px: float = Field(default=12.0, ge=0.0, le=500.0, allow_inf_nan=False)
    seed: int = Field(default=0, ge=0)
    max_dot_fill: float = Field(default=0.8, gt=0.0, le=1.0, allow_inf_nan=False)
    """The campaign's exposure is set, as an operator sets it, so that the brightest dot (the
    nearest, square-on) fills at most this fraction of the full well; the panel's exposure is
    kept when it already does. 28 mm dots at 2.2 m under the panel's exposure clip, and a
    clipped dot under vignetting and blur measures 0.002-0.005 px off-centre, pulling the
    focal lengths by ~0.04 px."""


@dataclass(frozen=True)
class CalibrationView:
    """One plate presentation: ``world_from_rig`` (4, 4) mm, ``distance_mm`` of the plate centre
    from the main camera, ``tilt_deg`` (angle between plate normal and the viewing ray)."""

    world_from_rig: np.ndarray
    distance_mm: float
    tilt_deg: float


def plate_scene(plate: PlateParams) -> Scene:
    """The plate as a renderable scene: one flat panel, ``cols x rows`` uncoded dots.

    Dot ``target_id`` = 1 + column + cols * row (board index (column, row) = ((id-1) % cols,
    (id-1) // cols)); centres in world mm, normals towards the rig side (-y).
    """
    width = (plate.cols - 1) * plate.spacing_mm + 2 * plate.border_mm
    height = (plate.rows - 1) * plate.spacing_mm + 2 * plate.border_mm
    jj, ii = np.divmod(np.arange(plate.cols * plate.rows), plate.cols)
    n = len(ii)
    x = plate.border_mm + ii * plate.spacing_mm
    # Row 0 at the top of the plate, so that board y (rows) runs downwards like the image's v.
    z = plate.stand_height_mm + height - plate.border_mm - jj * plate.spacing_mm
    centre = np.column_stack([x, np.zeros(n), z]).astype(float)
    normal = np.tile([0.0, -1.0, 0.0], (n, 1))
    axis_x = np.tile([1.0, 0.0, 0.0], (n, 1))
    radius = np.full(n, plate.dot_diameter_mm / 2.0)
    params = SceneParams(
        antenna=AntennaParams(
            length_mm=width, width_mm=height, panels=1, bottom_mm=plate.stand_height_mm
        ),
        targets=TargetParams(
            count=n, coded_count=0, diameter_mm=plate.dot_diameter_mm, edge_margin_mm=0.0
        ),
        deformation=DeformationParams(kind="none", amplitude_mm=0.0),
    )
    panels_uv = np.array([[0.0, width, 0.0, height]])
    arrays = dict(
        target_id=np.arange(1, n + 1, dtype=np.int64),
        code_id=np.zeros(n, dtype=np.int64),
        kind=np.full(n, "panel", dtype=object),
        centre_mm=centre,
        normal=normal,
        axis_x=axis_x,
        rotation_deg=np.zeros(n),
        radius_mm=radius,
        mask_radius_mm=radius * plate.mask_ratio,
        panel_id=np.zeros(n, dtype=np.int64),
    )
    for arr in (*arrays.values(), panels_uv):
        arr.setflags(write=False)
    return Scene(
        params=params,
        panels_uv=panels_uv,
        deformation=build_deformation(params.deformation, width, height, panels_uv),
        bars=(),
        **arrays,
    )


def _world_from_plate(plate: PlateParams) -> np.ndarray:
    width = (plate.cols - 1) * plate.spacing_mm + 2 * plate.border_mm
    height = (plate.rows - 1) * plate.spacing_mm + 2 * plate.border_mm
    centre = [width / 2.0, 0.0, plate.stand_height_mm + height / 2.0]
    return transform(_WORLD_FROM_PLATE_R, centre)


def _fits(scene: Scene, rig: Rig, rig_from_world: np.ndarray, margin_px: float) -> bool:
    """Every dot's mask lies inside both images with the margin."""
    pts = scene.centre_mm
    for cam in CAMERAS:
        intr = rig.intrinsics(cam)
        cam_from_world = rig.cam_from_rig(cam) @ rig_from_world
        uv, depth = project(pts, cam_from_world, intr)
        if not np.all(np.isfinite(uv)) or np.any(depth <= 0):
            return False
        # Mask radius in px at each dot's depth: the visible extent that must stay inside.
        r_px = intr.fx_px * scene.mask_radius_mm / depth
        lo = uv - r_px[:, None] - margin_px
        hi = uv + r_px[:, None] + margin_px
        w, h = intr.width_px - 1, intr.height_px - 1
        if lo.min() < 0 or hi[:, 0].max() > w or hi[:, 1].max() > h:
            return False
    return True


def plate_views(rig: Rig, plate: PlateParams, views: ViewParams) -> list[CalibrationView]:
    """Seeded, tilted presentations of the plate that both cameras of ``rig`` see whole.

    The plate centre is aimed along the bisector of the two optical axes, offset across the
    shared field on a spread pattern (corners, edges, centre); each view is tilted about both
    plate axes with alternating signs (tilt is what separates focal length from distance),
    rolled a little and put at a distance between the limits. A pose whose dots do not all fit
    both images is pulled towards the field centre until it does.

    Raises:
        InputError: the plate cannot be seen whole by both cameras at these distances.
    """
    if views.min_distance_mm > views.max_distance_mm:
        raise InputError("calibrate.views: min_distance_mm exceeds max_distance_mm")
    rng = np.random.default_rng(views.seed)
    scene = plate_scene(plate)
    world_from_plate = _world_from_plate(plate)
    r_am = np.asarray(rig.R, dtype=float)
    # Where the rig looks: bisector of the optical axes, from the midpoint of the two centres.
    axis = np.array([0.0, 0.0, 1.0]) + r_am.T @ [0.0, 0.0, 1.0]
    axis /= np.linalg.norm(axis)
    mid = 0.5 * (-r_am.T @ np.asarray(rig.t_mm, dtype=float))
    side = np.cross([0.0, 1.0, 0.0], axis)
    side /= np.linalg.norm(side)
    down = np.cross(axis, side)
    half_fov = np.arctan(
        [rig.main.width_px / 2 / rig.main.fx_px, rig.main.height_px / 2 / rig.main.fy_px]
    )
    pattern = [(0, 0), (-1, -1), (1, 1), (1, -1), (-1, 1), (-1, 0), (1, 0), (0, -1), (0, 1)]
    out: list[CalibrationView] = []
    for k in range(views.n_views):
        a, b = pattern[k % len(pattern)]
        offset = (
            np.array([a, b], dtype=float) + rng.uniform(-0.15, 0.15, 2)
        ) * views.field_fraction
        span = views.max_distance_mm - views.min_distance_mm
        distance = views.min_distance_mm + span * ((k * 0.618034 + rng.uniform(0, 0.2)) % 1.0)
        # Alternate tilt signs so that opposite perspectives balance; first view nearly square-on.
        sx = 1.0 if (k // 2) % 2 == 0 else -1.0
        sy = 1.0 if k % 2 == 0 else -1.0
        tilt = np.radians(views.max_tilt_deg * (0.3 if k == 0 else rng.uniform(0.6, 1.0)))
        share = rng.uniform(0.25, 0.75)
        tx, ty = tilt * np.sqrt(share) * sx, tilt * np.sqrt(1 - share) * sy
        roll = np.radians(rng.uniform(-views.max_roll_deg, views.max_roll_deg))
        for _ in range(40):
            ang = offset * half_fov * 0.5
            ray = axis + np.tan(ang[0]) * side + np.tan(ang[1]) * down
            ray /= np.linalg.norm(ray)
            centre = mid + distance * ray
            # Tilts are about the plate's own axes, from square-on to the ray that sees it.
            r_side = np.cross(down, ray)
            r_side /= np.linalg.norm(r_side)
            base = np.column_stack([r_side, np.cross(ray, r_side), ray])
            rot = base @ rot_x(tx) @ rot_y(ty) @ rot_z(roll)
            rig_from_world = transform(rot, centre) @ invert(world_from_plate)
            if _fits(scene, rig, rig_from_world, views.margin_px):
                break
            offset = offset * 0.85
            distance = min(distance * 1.03, views.max_distance_mm * 1.25)
        else:
            raise InputError(
                f"the {plate.cols} x {plate.rows} plate ({plate.spacing_mm:g} mm pitch) cannot be "
                f"seen whole by both cameras at {views.min_distance_mm:g}-"
                f"{views.max_distance_mm:g} mm: use a smaller plate or larger distances"
            )
        normal_cam = rot @ [0.0, 0.0, 1.0]
        view_dir = (centre - mid) / np.linalg.norm(centre - mid)
        out.append(
            CalibrationView(
                world_from_rig=invert(rig_from_world),
                distance_mm=float(np.linalg.norm(centre)),
                tilt_deg=float(np.degrees(np.arccos(np.clip(normal_cam @ view_dir, -1, 1)))),
            )
        )
    return out


def render_plate_view(
    rig: Rig,
    plate: PlateParams,
    view: CalibrationView,
    render: RenderParams,
    seed: int,
) -> dict[str, np.ndarray]:
    """Both cameras' images (camera name -> (H, W) uint8/uint16) of the plate at ``view``."""
    shots = render_rig(plate_scene(plate), rig, view.world_from_rig, render, seed)
    return {cam: shots[cam].image for cam in CAMERAS}


def campaign_exposure(
    rig: Rig, plate: PlateParams, views: list[CalibrationView], render: RenderParams, fill: float
) -> RenderParams:
    """``render`` exposed for the campaign: the brightest dot return (square-on, at the
    nearest dot-to-camera range over all views and both cameras) at most ``fill`` x full well.
    """
    scene = plate_scene(plate)
    nearest = np.inf
    for view in views:
        rig_from_world = invert(view.world_from_rig)
        for cam in CAMERAS:
            cam_from_world = rig.cam_from_rig(cam) @ rig_from_world
            pts = scene.centre_mm @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
            nearest = min(nearest, float(np.linalg.norm(pts, axis=1).min()))
    peak_e = render.retro_e * (render.reference_range_mm / nearest) ** 2
    return with_exposure(render, min(1.0, fill * render.full_well_e / max(peak_e, 1e-300)))
