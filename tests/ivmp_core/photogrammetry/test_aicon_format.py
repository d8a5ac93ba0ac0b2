import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.aicon_format import (
    check_observations,
    format_obc,
    format_phc,
    parse_obc,
    parse_phc,
    parse_scale,
)
from ivmp_core.photogrammetry.aicon_network import AiconProject, adjust_aicon_project
from tests.ivmp_core.photogrammetry.test_photogrammetric_camera import IOR

ROW = "{img:8d} {pt:8d} {x:.6f} {y:.6f} 0.0001 0.0001 0.0 0.0 1 {act} {cam}"


def _phc(rows):
    return (
        "\n".join(ROW.format(img=i, pt=p, x=x, y=y, act=a, cam=c) for i, p, x, y, a, c in rows)
        + "\n"
    )


def test_phc_skips_inactive_rows_and_keeps_lines():
    text = _phc([(1, 6, 1.0, 2.0, 1, 1), (1, 7, 3.0, 4.0, 0, 1), (2, 6, 5.0, 6.0, 1, 1)])
    obs = parse_phc(text, "a.phc")
    assert obs.point_id.tolist() == [6, 6] and obs.image_id.tolist() == [1, 2]
    assert obs.line.tolist() == [1, 3]
    np.testing.assert_allclose(obs.xy_mm, [[1, 2], [5, 6]])
    again = parse_phc(format_phc(obs, 0.0005, np.zeros((2, 2))), "b.phc")
    np.testing.assert_allclose(again.xy_mm, obs.xy_mm)


def test_scale_and_obc():
    (d,) = parse_scale(
        '         0 "Scalebar"        506        507   1389.6880      0.0100  1\n', "s.scale"
    )
    assert (d.point_a, d.point_b, d.length_mm, d.sigma_mm, d.label) == (
        506,
        507,
        1389.688,
        0.01,
        "Scalebar",
    )
    text = format_obc(
        np.array([5]), np.array([[1.0, 2.0, 3.0]]), np.array([[0.001, 0.002, 0.003]]), np.array([7])
    )
    np.testing.assert_allclose(parse_obc(text)[5], [1, 2, 3, 0.001, 0.002, 0.003])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (
            _phc([(1, 6, 1.0, 2.0, 1, 1)]).replace("2.000000", "2.0x0"),
            r"a\.phc line 1: non-numeric field '2\.0x0'",
        ),
        ("       1        6 7.11 3.55 0.0001\n", r"a\.phc line 1: truncated \(5 of 11 fields\)"),
        (
            _phc([(1, 6, 1.0, 2.0, 1, 1), (1, 6, 1.5, 2.5, 1, 1)]),
            r"a\.phc line 2: point 6 measured twice in image 1",
        ),
        ("", r"a\.phc: no active image point"),
    ],
)
def test_phc_bad_input(text, match):
    with pytest.raises(InputError, match=match):
        parse_phc(text, "a.phc")


def test_point_seen_once_and_distance_to_unknown_point():
    obs = parse_phc(
        _phc([(1, 6, 1.0, 2.0, 1, 1), (2, 6, 1.0, 2.0, 1, 1), (2, 8, 0.0, 0.0, 1, 1)]), "a.phc"
    )
    with pytest.raises(
        InputError, match=r"a\.phc line 3: point 8 is measured in one image only \(image 2\)"
    ):
        check_observations(obs, [], "s.scale")
    obs = parse_phc(_phc([(1, 6, 1.0, 2.0, 1, 1), (2, 6, 1.0, 2.0, 1, 1)]), "a.phc")
    dist = parse_scale('0 "bar" 6 99 100.0 0.01 1\n', "s.scale")
    with pytest.raises(
        InputError, match=r"s\.scale line 1: distance 6-99: point 99 is not measured in any image"
    ):
        check_observations(obs, dist, "s.scale")


def test_unknown_camera_names_the_line():
    text = _phc([(1, 6, 1.0, 2.0, 1, 1), (2, 6, 1.0, 2.0, 1, 3)])
    with pytest.raises(InputError, match=r"p\.phc line 2: camera 3 is not in i\.ior"):
        adjust_aicon_project(AiconProject(text, IOR, "", ("p.phc", "i.ior", "s.scale")))
