"""The antenna datum: origin, axes and signs from the panel targets and the camera views."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.geometry.kinematics import rotation_from_rotvec
from ivmp_core.photogrammetry.datum import antenna_from_world


def _panel(rot: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    uv = rng.uniform([-4000, -1000], [4000, 1000], size=(80, 2))  # long axis = local x
    local = np.column_stack([uv, rng.normal(0, 0.5, 80)])
    world = local @ rot.T + origin
    cams = np.array([[x, 0.0, 2500.0] for x in (-3000, 0, 3000)]) @ rot.T + origin
    xaxes = np.tile(rot[:, 0], (3, 1))
    return world, cams, xaxes


def test_origin_axes_and_signs() -> None:
    rot = rotation_from_rotvec([0.3, -0.2, 1.1])
    origin = np.array([500.0, -200.0, 1300.0])
    world, cams, xaxes = _panel(rot, origin)
    a = antenna_from_world(world, cams, xaxes)
    local = world @ a[:3, :3].T + a[:3, 3]
    np.testing.assert_allclose(local.mean(axis=0), 0.0, atol=1e-9)
    r = a[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert r[2] @ rot[:, 2] > 0.9999  # z = plane normal towards the cameras
    assert r[0] @ rot[:, 0] > 0.999  # x = long axis, along the cameras' x
    assert np.ptp(local[:, 0]) > np.ptp(local[:, 1]) > 100 * np.ptp(local[:, 2])
    flipped = antenna_from_world(world, cams, -xaxes)
    assert flipped[0, :3] @ rot[:, 0] < -0.999  # sign follows the cameras
    assert flipped[2, :3] @ rot[:, 2] > 0.9999  # normal still towards the cameras


def test_degenerate_panels_raise() -> None:
    line = np.column_stack([np.linspace(0, 1000, 10), np.zeros(10), np.zeros(10)])
    cams = np.array([[0.0, -2500.0, 0.0]])
    with pytest.raises(InputError, match="collinear"):
        antenna_from_world(line, cams, np.array([[1.0, 0, 0]]))
    with pytest.raises(InputError, match=">= 3"):
        antenna_from_world(line[:2], cams, np.array([[1.0, 0, 0]]))
