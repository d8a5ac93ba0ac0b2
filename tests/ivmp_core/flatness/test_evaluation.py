from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from flatness_cases import (
    brute_force_flatness,
    deformed_panel,
    pose,
    random_rotation,
    slab_2_plus_2,
    slab_3_plus_1,
    tilt,
)

from ivmp_core.errors import InputError
from ivmp_core.flatness.evaluation import (
    DePsoParams,
    FlatnessParams,
    evaluate_flatness,
    validate_points,
)

SHARED_DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data"
LSST = SHARED_DATA / "flatness_lsst"
# One measured coordinate per line: "ImagePoint X Position   1.34988  M". The report's closing
# statistics rows ("ImagePoint X Position 1600  20.849902 ...") carry more fields and do not match.
_ROW = re.compile(r"^ImagePoint ([XYZ]) Position\s+(-?\d+\.\d+)\s+M\s*$")


def read_lsst_points(path: Path) -> np.ndarray:
    """(n, 3) mm from an OGP SmartScope report's ImagePoint X/Y/Z rows (in that order)."""
    values: dict[str, list[float]] = {"X": [], "Y": [], "Z": []}
    expected = "X"
    for line in path.read_text().splitlines():
        m = _ROW.match(line.strip())
        if m is None:
            continue
        axis, value = m.groups()
        assert axis == expected, f"{path.name}: {axis} row where {expected} was expected"
        values[axis].append(float(value))
        expected = {"X": "Y", "Y": "Z", "Z": "X"}[axis]
    return np.column_stack([values["X"], values["Y"], values["Z"]])


@pytest.mark.parametrize(
    ("name", "n", "reported_mm"),
    [
        ("ITL_vendor_metrology_data.txt", 1600, 0.006464),
        ("WFS_vendor_metrology_data.txt", 800, 0.004406),
    ],
)
def test_lsst_sensor_reports(name: str, n: int, reported_mm: float) -> None:
    if not LSST.is_dir():
        pytest.skip(f"real data folder {LSST} not present")
    pts = read_lsst_points(LSST / name)
    assert pts.shape == (n, 3)
    r = evaluate_flatness(pts, FlatnessParams(method="exact"))
    # The instrument's figure is the LSQ peak-to-valley of unrounded points; these are rounded.
    assert r.lsq_flatness_mm == pytest.approx(reported_mm, abs=1e-5)
    assert r.flatness_mm < r.lsq_flatness_mm
    assert r.lp_agrees is True and r.lp_disagreement_mm is not None
    assert r.lp_disagreement_mm <= 1e-9


def test_result_fields_on_a_known_zone() -> None:
    case = slab_3_plus_1(2, rotation=tilt(30.0), shift_mm=np.array([1e4, 1e4, 1e4]))
    r = evaluate_flatness(case.points_mm)
    assert r.n_points == len(case.points_mm)
    assert r.flatness_mm == pytest.approx(case.flatness_mm, abs=1e-10)
    assert r.max_dev_mm - r.min_dev_mm == r.flatness_mm
    assert r.max_dev_mm == pytest.approx(case.flatness_mm / 2, abs=1e-10)
    assert r.deviations_mm.shape == (len(case.points_mm),) and r.deviations_mm.dtype == np.float64
    assert r.rms_mm == pytest.approx(float(np.sqrt(np.mean(r.deviations_mm**2))), abs=0.0)
    assert float(r.normal @ case.normal) == pytest.approx(1.0, abs=1e-12)  # +z side
    # The mid plane: normal . p - offset == deviation, in the input frame.
    assert case.points_mm @ r.normal - r.offset_mm == pytest.approx(r.deviations_mm, abs=1e-9)
    assert set(r.contact_upper) == set(case.upper) and set(r.contact_lower) == set(case.lower)
    assert r.contact_indices == r.contact_upper + r.contact_lower
    assert r.deviations_mm[list(r.contact_upper)] == pytest.approx(r.max_dev_mm, abs=1e-10)
    assert r.deviations_mm[list(r.contact_lower)] == pytest.approx(r.min_dev_mm, abs=1e-10)
    assert r.lsq_deviations_mm.shape == r.deviations_mm.shape
    assert r.lsq_flatness_mm >= r.flatness_mm
    assert r.lp_agrees is True
    assert r.de_pso_flatness_mm is not None and r.de_pso_gap_mm is not None
    assert 0.0 <= r.de_pso_gap_mm <= 1e-6
    assert r.de_pso_history is not None and r.de_pso_history.shape == (r.de_pso_iterations,)
    assert r.per_panel is None and r.point_indices is None


def test_summary_is_plain_json() -> None:
    r = evaluate_flatness(deformed_panel("twist"))
    s = r.to_summary()
    back = json.loads(json.dumps(s))
    assert back == s
    for key in (
        "n_points",
        "flatness_mm",
        "lsq_flatness_mm",
        "de_pso_flatness_mm",
        "de_pso_gap_mm",
        "normal",
        "max_dev_mm",
        "min_dev_mm",
        "rms_mm",
        "lp_flatness_mm",
        "lp_agrees",
    ):
        assert key in s
    assert s["flatness_mm"] == r.flatness_mm and len(s["normal"]) == 3
    assert s["contact_kind"] == "edge-edge"


def test_methods_select_what_runs() -> None:
    pts = deformed_panel("waves", seed=1)
    lsq = evaluate_flatness(pts, FlatnessParams(method="lsq"))
    exact = evaluate_flatness(pts, FlatnessParams(method="exact"))
    de = evaluate_flatness(pts, FlatnessParams(method="de-pso", de_pso=DePsoParams(seed=3)))
    assert lsq.flatness_mm == exact.flatness_mm == de.flatness_mm
    assert lsq.lp_flatness_mm is None and lsq.de_pso_flatness_mm is None
    assert exact.lp_flatness_mm is not None and exact.de_pso_flatness_mm is None
    assert de.lp_flatness_mm is None and de.de_pso_flatness_mm is not None
    assert de.de_pso_flatness_mm - de.flatness_mm <= 1e-6
    with pytest.raises(ValueError):
        FlatnessParams(method="pso")  # type: ignore[arg-type]


def test_permutation_moves_deviations_with_their_points() -> None:
    pts = deformed_panel("bow", seed=3)
    ref = evaluate_flatness(pts, FlatnessParams(method="lsq"))
    perm = np.random.default_rng(0).permutation(len(pts))
    r = evaluate_flatness(pts[perm], FlatnessParams(method="lsq"))
    assert r.deviations_mm == pytest.approx(ref.deviations_mm[perm], abs=1e-12)
    assert r.lsq_deviations_mm == pytest.approx(ref.lsq_deviations_mm[perm], abs=1e-12)


@pytest.mark.parametrize("angle_deg", [30.0, 89.99, 90.0])
def test_orientation_offsets_and_duplicates(angle_deg: float) -> None:
    case = slab_2_plus_2(4)
    rot = tilt(angle_deg, "y") @ random_rotation(1) if angle_deg == 30.0 else tilt(angle_deg, "y")
    pts = pose(case.points_mm, rot, np.array([1e4, -1e4, 1e4]))
    pts = np.vstack([pts, pts[:20], pts[list(case.upper)]])
    r = evaluate_flatness(pts, FlatnessParams(method="exact"))
    assert r.flatness_mm == pytest.approx(case.flatness_mm, abs=1e-10)
    assert r.lp_agrees is True
    assert abs(float(r.normal @ (rot @ [0.0, 0.0, 1.0]))) == pytest.approx(1.0, abs=1e-12)


def test_steps_between_panels_and_per_panel_results() -> None:
    a = slab_3_plus_1(1, n=60, w=0.4)
    b = slab_2_plus_2(2, n=80, w=0.9)
    # Panel B sits 3 mm higher than panel A and beside it: a discontinuous surface.
    pb = b.points_mm + np.array([0.0, 3000.0, 3.0])
    pts = np.vstack([a.points_mm, pb])
    labels = np.array(["A"] * 60 + ["B"] * 80)
    r = evaluate_flatness(pts, FlatnessParams(method="exact"), panel=labels)
    assert r.per_panel is not None and set(r.per_panel) == {"A", "B"}
    ra, rb = r.per_panel["A"], r.per_panel["B"]
    assert ra.flatness_mm == pytest.approx(0.4, abs=1e-10)
    assert rb.flatness_mm == pytest.approx(0.9, abs=1e-10)
    assert rb.contact_kind == "edge-edge"
    # The whole set spans the step (its zone may tilt across the gap between the panels).
    assert r.flatness_mm == pytest.approx(brute_force_flatness(pts), abs=1e-10)
    assert r.flatness_mm > 2.0 * rb.flatness_mm
    assert ra.point_indices is not None and rb.point_indices is not None
    assert np.array_equal(rb.point_indices, np.arange(60, 140))
    assert set(rb.contact_upper) == {60 + i for i in b.upper}  # indices into the whole input
    assert rb.deviations_mm.shape == (80,)
    assert json.loads(json.dumps(r.to_summary()))["per_panel"]["B"]["flatness_mm"] == (
        rb.flatness_mm
    )
    ints = evaluate_flatness(pts, FlatnessParams(method="lsq"), panel=np.repeat([1, 2], [60, 80]))
    assert ints.per_panel is not None and set(ints.per_panel) == {"1", "2"}


def test_exactly_coplanar_is_fine() -> None:
    xx, yy = np.meshgrid(np.linspace(0, 1000, 11), np.linspace(0, 500, 6))
    pts = np.column_stack([xx.ravel(), yy.ravel(), 0.25 * xx.ravel() + 7.0])
    r = evaluate_flatness(pts, FlatnessParams(method="all"))
    assert r.flatness_mm < 1e-12 and r.lsq_flatness_mm < 1e-12
    assert r.de_pso_flatness_mm is not None and r.de_pso_flatness_mm < 1e-9


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((5, 2)), r"shape \(n, 3\); got \(5, 2\)"),
        (np.zeros(12), r"shape \(n, 3\); got \(12,\)"),
        ([["a", "b", "c"]] * 5, r"must be numeric"),
        (np.vstack([np.eye(3), [[1.0, np.nan, 2.0]], np.ones((2, 3))]), r"row 4 is not finite"),
        (np.vstack([np.eye(3), [[np.inf, 0, 0]], [[0, 0, -np.inf]]]), r"2 non-finite row"),
        (np.eye(3), r"at least 4 points; got 3"),
        (np.full((6, 3), 1e4), r"all 6 points coincide"),
        (np.outer(np.arange(7.0), [1.0, 2.0, 3.0]) + 1e4, r"all 7 points are collinear"),
    ],
)
def test_bad_input_messages(points: object, message: str) -> None:
    with pytest.raises(InputError, match=message) as err:
        validate_points(points)  # type: ignore[arg-type]
    assert "\n" not in str(err.value)
    with pytest.raises(InputError, match=message):
        evaluate_flatness(points)  # type: ignore[arg-type]


def test_bad_panel_labels_name_the_panel() -> None:
    pts = deformed_panel("bow", n=40)
    small = np.array(["left"] * 37 + ["right"] * 3)
    with pytest.raises(InputError, match=r"panel 'right': flatness needs at least 4 points; got 3"):
        evaluate_flatness(pts, panel=small)
    line = pts.copy()
    line[:10] = np.outer(np.arange(10.0), [1.0, 0.0, 0.0])
    with pytest.raises(InputError, match=r"panel '0': all 10 points are collinear"):
        evaluate_flatness(line, panel=np.repeat([0, 1], [10, 30]))
    with pytest.raises(InputError, match=r"panel labels must have shape \(40,\)"):
        evaluate_flatness(pts, panel=np.zeros(39))


def test_validate_returns_float64_copy() -> None:
    raw = np.arange(12, dtype=np.int32).reshape(4, 3) ** 2
    out = validate_points(raw)
    assert out.dtype == np.float64 and out.shape == (4, 3)
    out[0, 0] = 99.0
    assert raw[0, 0] == 0
