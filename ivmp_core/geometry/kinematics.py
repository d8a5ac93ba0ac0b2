"""Rigid transforms and the platform kinematics chain of the IVMP.

Frames (all right-handed, lengths in mm):

- ``world``: the site. Floor is ``z = 0``, ``z`` up; the antenna's design plane is ``y = 0``
  with ``x`` along its length; the platform works on the ``-y`` side (see `ivmp_core.simulation.scene`).
- ``agv``: origin on the floor at the AGV reference point, ``x`` forward, ``y`` left, ``z`` up.
  ``world_from_agv`` = rotation by the heading about ``z`` + translation on the floor.
- ``lift``: the carriage of the lifting slide: ``agv`` translated to the mast position and up
  by the lift height (the height of the platform's rotation centre above the floor).
- ``platform``: the 3-axis rotating platform, ``lift`` rotated by yaw (about ``z``), then
  pitch (about the new ``y``; positive pitch raises the forward axis), then roll (about the
  new forward ``x``). At zero attitude the platform looks along the AGV's heading.
- ``rig``: the binocular rig, which *is* the main camera frame (OpenCV camera axes: ``x``
  right, ``y`` down, ``z`` along the optical axis). ``platform_from_rig`` is the mounting.
- ``assistant``: the second camera; ``assistant_from_main`` comes from stereo calibration.

Transforms are 4x4 float64 matrices named ``b_from_a`` (maps points in ``a`` to ``b``),
composed right to left: ``world_from_rig = world_from_platform @ platform_from_rig``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic import Field

from ivmp_core.params import Params


def rot_x(angle_rad: float) -> np.ndarray:
    """3x3 rotation by ``angle_rad`` about +x (right-handed)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """3x3 rotation by ``angle_rad`` about +y (right-handed)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """3x3 rotation by ``angle_rad`` about +z (right-handed)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_rotvec(rotvec: Sequence[float] | np.ndarray) -> np.ndarray:
    """3x3 rotation matrix from a rotation vector (axis * angle, radians), Rodrigues."""
    w = np.asarray(rotvec, dtype=float).reshape(3)
    theta = float(np.linalg.norm(w))
    if theta < 1e-15:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * kx + (1.0 - np.cos(theta)) * (kx @ kx)


def transform(
    rotation: np.ndarray | None = None, t_mm: Sequence[float] | None = None
) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a translation in mm."""
    m = np.eye(4)
    if rotation is not None:
        m[:3, :3] = np.asarray(rotation, dtype=float).reshape(3, 3)
    if t_mm is not None:
        m[:3, 3] = np.asarray(t_mm, dtype=float).reshape(3)
    return m


def invert(b_from_a: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (``a_from_b``)."""
    r = b_from_a[:3, :3]
    t = b_from_a[:3, 3]
    return transform(r.T, -r.T @ t)


def apply(b_from_a: np.ndarray, points_a: np.ndarray) -> np.ndarray:
    """Map points: ``points_a`` (N, 3) float mm in frame a -> (N, 3) in frame b."""
    p = np.asarray(points_a, dtype=float).reshape(-1, 3)
    return p @ b_from_a[:3, :3].T + b_from_a[:3, 3]


def quaternion_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a 3x3 rotation (COLMAP/Hamilton order)."""
    r = np.asarray(rotation, dtype=float)
    trace = float(np.trace(r))
    if trace > 0.0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array(
            [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        )
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = np.empty(4)
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0.0 else -q


def pose_record(cam_from_world: np.ndarray) -> dict[str, float]:
    """A camera pose as table columns, COLMAP convention (``cam_from_world``): ``qw, qx, qy,
    qz`` (unit quaternion, qw >= 0) and ``tx_mm, ty_mm, tz_mm`` (float)."""
    q = quaternion_from_rotation(cam_from_world[:3, :3])
    t = cam_from_world[:3, 3]
    return {
        "qw": float(q[0]),
        "qx": float(q[1]),
        "qy": float(q[2]),
        "qz": float(q[3]),
        "tx_mm": float(t[0]),
        "ty_mm": float(t[1]),
        "tz_mm": float(t[2]),
    }


class PlatformMount(Params):
    """Where the lift mast and the rig sit on the AGV and the platform.

    ``mast_x_mm, mast_y_mm``: mast position in the AGV frame. ``rig_offset_mm``: position of
    the main camera centre in the platform frame (x forward, y left, z up); the default puts
    the platform's rotation centre midway along a 1000 mm baseline, so the main (left)
    camera sits 500 mm to the left. ``rig_yaw_deg``: toe-in of the main camera towards the
    rig's bisector (positive turns it to the right, towards the assistant camera).
    """

    mast_x_mm: float = 0.0
    mast_y_mm: float = 0.0
    rig_offset_mm: tuple[float, float, float] = (0.0, 500.0, 0.0)
    rig_yaw_deg: float = Field(default=8.0, ge=-45.0, le=45.0)


# Camera axes (x right, y down, z forward) expressed in the platform frame (x fwd, y left, z up).
_PLATFORM_FROM_CAMERA_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def world_from_agv(x_mm: float, y_mm: float, heading_deg: float) -> np.ndarray:
    """AGV pose on the floor: position (x, y) in world mm, heading about +z in deg (0 = +x)."""
    return transform(rot_z(np.radians(heading_deg)), (x_mm, y_mm, 0.0))


def agv_from_lift(lift_mm: float, mount: PlatformMount) -> np.ndarray:
    """Lift carriage at ``lift_mm`` (rotation-centre height above the floor) on the mast."""
    return transform(None, (mount.mast_x_mm, mount.mast_y_mm, lift_mm))


def lift_from_platform(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Platform attitude: yaw about z, then pitch (positive = forward axis up), then roll."""
    r = rot_z(np.radians(yaw_deg)) @ rot_y(-np.radians(pitch_deg)) @ rot_x(np.radians(roll_deg))
    return transform(r)


def platform_from_rig(mount: PlatformMount) -> np.ndarray:
    """Mounting of the rig (= main camera frame) on the platform."""
    toe_in = rot_z(-np.radians(mount.rig_yaw_deg))
    return transform(toe_in @ _PLATFORM_FROM_CAMERA_AXES, mount.rig_offset_mm)


def world_from_rig(
    agv_x_mm: float,
    agv_y_mm: float,
    agv_heading_deg: float,
    lift_mm: float,
    yaw_deg: float,
    pitch_deg: float,
    roll_deg: float,
    mount: PlatformMount,
) -> np.ndarray:
    """The whole chain ``world <- agv <- lift <- platform <- rig`` for one (achieved) pose.

    Returns:
        4x4 float64 ``world_from_rig``; its inverse is the main camera's ``cam_from_world``.
    """
    return (
        world_from_agv(agv_x_mm, agv_y_mm, agv_heading_deg)
        @ agv_from_lift(lift_mm, mount)
        @ lift_from_platform(yaw_deg, pitch_deg, roll_deg)
        @ platform_from_rig(mount)
    )
