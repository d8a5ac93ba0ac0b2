import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.photogrammetric_camera import (
    INTERIOR_NAMES,
    angles_from_rotation,
    corrections,
    format_ior,
    parse_ior,
    project,
    reduced_from_measured,
    rotation_from_angles,
)
from ivmp_core.simulation.target_network import simulate, true_camera

IOR = """       1     -999   -28.78507     0.01735     0.05669 -1.09607e-004 1.49566e-007     13.488
                                               0.00000e+000
                                               5.79843e-006 -8.64454e-006
                                               -7.00801e-005 -3.12627e-005
                                                  35.96800    23.97900  8688  5792
"""


def _geometry():
    data, cam, poses, pts = simulate(seed=3, n_images=6, grid=5)
    return cam, poses[data.image_index], pts[data.point_index]


def test_jacobians_match_finite_differences():
    cam, poses, pts = _geometry()
    pr = project(cam, poses, pts)
    for arr, jac, which in ((pts, pr.d_point, "point"), (poses, pr.d_pose, "pose")):
        for j in range(arr.shape[1]):
            h = 1e-4 if (which == "point" or j < 3) else 1e-7
            plus, minus = arr.copy(), arr.copy()
            plus[:, j] += h
            minus[:, j] -= h
            if which == "pose":
                fp, fm = project(cam, plus, pts).xy_mm, project(cam, minus, pts).xy_mm
            else:
                fp, fm = project(cam, poses, plus).xy_mm, project(cam, poses, minus).xy_mm
            fd = (fp - fm) / (2 * h)
            np.testing.assert_allclose(jac[:, :, j], fd, atol=1e-7 * np.abs(fd).max() + 1e-12)
    for j, name in enumerate(INTERIOR_NAMES):
        h = 1e-4 / np.abs(pr.d_interior[:, :, j]).max()  # a 0.1 um change of the image point
        vp, vm = cam.values.copy(), cam.values.copy()
        vp[j] += h
        vm[j] -= h
        fd = (
            project(cam.with_values(vp), poses, pts).xy_mm
            - project(cam.with_values(vm), poses, pts).xy_mm
        ) / (2 * h)
        np.testing.assert_allclose(
            pr.d_interior[:, :, j], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max(), err_msg=name
        )


def test_radial_correction_is_zero_at_r0_and_inverse_round_trips():
    cam = true_camera().with_values(np.r_[true_camera().values[:6], 0, 0, 0, 0])
    ang = np.linspace(0, 2 * np.pi, 7)
    dx, dy, *_ = corrections(cam, cam.r0_mm * np.cos(ang), cam.r0_mm * np.sin(ang))
    assert np.abs(dx).max() < 1e-12 and np.abs(dy).max() < 1e-12
    cam = true_camera()
    red = np.random.default_rng(0).uniform(-17, 17, (50, 2))
    dx, dy, *_ = corrections(cam, red[:, 0], red[:, 1])
    meas = red + [cam.value("xh"), cam.value("yh")] + np.column_stack([dx, dy])
    np.testing.assert_allclose(reduced_from_measured(cam, meas), red, atol=1e-9)


def test_rotation_angles_round_trip():
    ang = np.array([[0.3, -0.7, 2.5], [-2.0, 0.1, -0.4]])
    np.testing.assert_allclose(angles_from_rotation(rotation_from_angles(ang)), ang, atol=1e-12)


def test_ior_round_trip_and_values():
    (cam,) = parse_ior(IOR, "x.ior")
    assert cam.value("c") == -28.78507 and cam.r0_mm == 13.488 and cam.width_px == 8688
    assert cam.value("c2") == -3.12627e-05
    (again,) = parse_ior(format_ior([cam]))
    np.testing.assert_allclose(again.values, cam.values, rtol=1e-12)
    assert again.sensor_height_mm == cam.sensor_height_mm and again.r0_mm == cam.r0_mm


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("\n".join(IOR.splitlines()[:3]), r"x\.ior line 3: truncated camera block"),
        (IOR.replace("0.01735", "O.01735"), r"x\.ior line 1: non-numeric field 'O.01735'"),
        ("", r"x\.ior: no camera"),
    ],
)
def test_ior_bad_input_names_file_line_problem(text, match):
    with pytest.raises(InputError, match=match):
        parse_ior(text, "x.ior")
