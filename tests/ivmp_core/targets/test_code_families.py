"""Code families as data: the CERN 14-bit table from MMVII's spec, decoding with margins,
synthetic CERN targets (all rotations, noise, occlusion -> uncoded, never wrong) and MMVII's
own picture of target 55."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from ivmp_core.errors import InputError
from ivmp_core.targets.code_consistency import demote_inconsistent
from ivmp_core.targets.code_families import (
    FAMILY_NAMES,
    code_family,
    family_from_lookup,
    quotient_hamming,
)
from ivmp_core.targets.detection import ExtractionParams, extract_targets
from ivmp_core.targets.family_choice import choose_family
from tests.conftest import shared_data

MMVII = ("circ_coded_panel_mmvii",)


def test_registry_sizes_distances_and_the_spec_examples() -> None:
    assert [len(code_family(n).words) for n in FAMILY_NAMES] == [147, 516, 516]
    # The design document's examples on 10 bits: 5 ~ 514 (a circular shift), D(4, 514) = 1.
    assert quotient_hamming(5, 514, 10) == 0
    assert quotient_hamming(4, 514, 10) == 1
    cern = code_family("cern14")
    assert cern.min_distance() == 2  # even weight: one misread sector never gives a code
    assert cern.word(55) == 411 and cern.max_run(55) == 5
    assert cern.word(1) == 129 and cern.word(516) == 8127
    with pytest.raises(InputError):
        code_family("aicon16")
    with pytest.raises(InputError):
        cern.word(517)


def test_cern_table_is_mmvii_lookup_file() -> None:
    rows = np.loadtxt(shared_data(*MMVII, "14bit_lookup.txt"), dtype=np.int64)
    from_file = family_from_lookup("mmvii", 14, rows)
    cern = code_family("cern14")
    assert from_file.words == cern.words and from_file.numbers == cern.numbers


def _evidence(family, number: int, shift: int, level: float = 0.9) -> np.ndarray:
    return np.roll(np.where(family.sectors(number), level, -level), shift)


def test_decode_every_number_at_every_rotation_and_refuse_doubtful_reads() -> None:
    cern = code_family("cern14")
    for number in range(1, 517):
        for shift in range(14):
            assert cern.decode(_evidence(cern, number, shift), 1.0).code_id == number
    rng = np.random.default_rng(3)
    for number in rng.integers(1, 517, 60):
        e = _evidence(cern, int(number), int(rng.integers(14)))
        one = e.copy()
        one[rng.integers(14)] *= -1  # one sector misread: odd weight, never another code
        assert cern.decode(one, 1.0).code_id is None
        # Every sector weak (0.3): another code is two sectors, 0.6 of evidence, away.
        weak = e * (0.3 / 0.9)
        assert cern.decode(weak, 1.0).code_id is None
        assert cern.decode(weak, 0.5).code_id == number


def _render_cern(
    numbers: list[int],
    rolls_deg: list[float],
    *,
    radius_px: float = 8.0,
    squash: float = 0.8,
    spacing_px: int = 72,
    occluders: list[tuple[float, float, float]] | None = None,
    noise: float = 2.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """CERN targets from the spec (centre disk of ``radius_px``, ring 2..3 radii of 14
    sectors, sector k = bit k counterclockwise as seen from the target's +x, rotated by
    ``roll``) on black squares, seen through an affine squash; returns (uint8 image, (N, 2)
    centres). ``occluders``: per target (angle deg, offset in ring radii, level 0..1): a
    half-plane beyond a chord at that angle and distance from the centre, painted that level."""
    cern = code_family("cern14")
    cols = 7
    rows = (len(numbers) + cols - 1) // cols
    h, w = rows * spacing_px + 40, cols * spacing_px + 40
    s = 4
    img = np.full((h * s, w * s), 0.12, np.float32)  # the panel around the squares
    centres = []
    a = np.array([[1.0, 0.0], [0.0, squash]])  # target (x right, y up) -> image scaled
    rot = np.deg2rad(25.0)
    r2 = np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]])
    inv = np.linalg.inv(r2 @ a)
    half = int(3.7 * radius_px * s) + s  # the square's reach, supersampled px
    for i, (number, roll) in enumerate(zip(numbers, rolls_deg, strict=True)):
        cu = 20 + spacing_px * (i % cols + 0.5) + 0.31 * i % 1
        cv = 20 + spacing_px * (i // cols + 0.5) + 0.17 * i % 1
        centres.append((cu, cv))
        x0, y0 = int((cu + 0.5) * s) - half, int((cv + 0.5) * s) - half
        yy, xx = np.mgrid[y0 : y0 + 2 * half, x0 : x0 + 2 * half]
        du, dv = (xx + 0.5) / s - 0.5 - cu, -((yy + 0.5) / s - 0.5 - cv)  # y up as seen
        x = (inv[0, 0] * du + inv[0, 1] * dv) / radius_px
        y = (inv[1, 0] * du + inv[1, 1] * dv) / radius_px
        square = (np.abs(x) < 3.6) & (np.abs(y) < 3.6)
        rr = np.hypot(x, y)
        phi = np.mod(np.arctan2(y, x) - np.deg2rad(roll), 2 * np.pi)
        sector = np.minimum((phi / (2 * np.pi) * 14).astype(int), 13)
        on = (rr <= 1.0) | ((rr >= 2.0) & (rr <= 3.0) & cern.sectors(number)[sector])
        window = img[y0 : y0 + 2 * half, x0 : x0 + 2 * half]
        window[square] = 0.02
        window[square & on] = 0.85
        if occluders and occluders[i] is not None:
            ang, off, level = occluders[i]
            t = np.deg2rad(ang)
            window[square & (x * np.cos(t) + y * np.sin(t) > off)] = level
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), 0.7) * 255
    img += np.random.default_rng(seed).normal(0, noise, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), np.array(centres)


def _codes_at(image: np.ndarray, centres: np.ndarray, family: str = "cern14") -> list:
    t = extract_targets(image, ExtractionParams(code_family=family)).targets
    out = []
    for cu, cv in centres:
        d = np.hypot(t["u_px"] - cu, t["v_px"] - cv)
        j = int(np.argmin(d)) if len(t) else -1
        out.append(None if j < 0 or d[j] > 2 else t["code_id"].iloc[j])
    return [None if c is None or pd.isna(c) else int(c) for c in out]


def test_synthetic_cern_targets_decode_at_all_rotations_with_noise() -> None:
    rng = np.random.default_rng(11)
    numbers = [int(n) for n in rng.choice(np.arange(1, 517), 28, replace=False)]
    rolls = [
        k * 360 / 14 + 360 / 14 * f for k, f in zip(range(28), rng.uniform(0, 1, 28), strict=True)
    ]
    image, centres = _render_cern(numbers, rolls, noise=4.0, seed=1)
    assert _codes_at(image, centres) == numbers


def test_partly_hidden_rings_stay_uncoded_never_wrong() -> None:
    rng = np.random.default_rng(5)
    n = 28
    numbers = [int(k) for k in rng.choice(np.arange(1, 517), n, replace=False)]
    rolls = list(rng.uniform(0, 360, n))
    # Tape and the flash's hot spot (grey, brighter than the square) over part of each ring.
    occ = [
        (float(rng.uniform(0, 360)), float(rng.uniform(1.3, 2.6)), float(lvl))
        for lvl in rng.choice([0.3, 0.5, 0.65, 0.9], n)
    ]
    image, centres = _render_cern(numbers, rolls, occluders=occ, seed=2)
    read = _codes_at(image, centres)
    wrong = [(r, k) for r, k in zip(read, numbers, strict=True) if r is not None and r != k]
    assert wrong == []
    assert sum(r is None for r in read) >= n // 2  # occlusion does leave codes unread


def test_ring_half_hidden_by_black_is_caught_across_images() -> None:
    """Something exactly as dark as the target's square hiding whole bits is invisible in one
    image (MMVII's own to-do list: target 66 read as 34); the other frames catch it."""
    rng = np.random.default_rng(8)
    n = 28
    numbers = [int(k) for k in rng.choice(np.arange(1, 517), n, replace=False)]
    rolls = list(rng.uniform(0, 360, n))
    hidden = set(rng.choice(n, 10, replace=False).tolist())
    occ = [(float(rng.uniform(0, 360)), 1.4, 0.02) if i in hidden else None for i in range(n)]
    frames = [
        _render_cern(numbers, rolls, seed=1, squash=0.8)[0],
        _render_cern(numbers, rolls, seed=2, squash=0.8)[0],
        _render_cern(numbers, rolls, seed=3, squash=0.8, occluders=occ)[0],
    ]
    tables = []
    for k, image in enumerate(frames):
        t = extract_targets(image, ExtractionParams(code_family="cern14")).targets
        tables.append(t.assign(image_id=f"f{k}"))
    obs = pd.concat(tables, ignore_index=True)
    truth = _truth_numbers(obs, numbers)
    wrong_before = (obs["code_id"].notna() & (obs["code_id"] != truth)).sum()
    assert wrong_before >= 1  # the black occluder does fool a single image here
    checked, check = demote_inconsistent(obs)
    wrong_after = (checked["code_id"].notna() & (checked["code_id"] != truth)).sum()
    assert wrong_after == 0
    clean = checked["image_id"] != "f2"
    assert checked.loc[clean, "code_id"].notna().sum() == 2 * n  # nothing right is lost
    assert check.off_plane == ()


def _truth_numbers(obs: pd.DataFrame, numbers: list[int]) -> pd.Series:
    """The rendered number at each observation's position (grid of `_render_cern`)."""
    cols, spacing = 7, 72
    col = np.floor((obs["u_px"] - 20) / spacing).astype(int)
    row = np.floor((obs["v_px"] - 20) / spacing).astype(int)
    index = row * cols + col
    return pd.Series([numbers[i] for i in index], index=obs.index, dtype="Int64")


def test_auto_picks_the_family_that_decodes_and_a_forced_wrong_family_is_refused() -> None:
    rng = np.random.default_rng(7)
    numbers = [int(k) for k in rng.choice(np.arange(1, 517), 21, replace=False)]
    images = [
        _render_cern(numbers, list(rng.uniform(0, 360, 21)), seed=s, squash=0.7 + 0.1 * s)[0]
        for s in range(2)
    ]
    found = [extract_targets(im, ExtractionParams(code_family="auto")) for im in images]
    choice = choose_family([f.family_codes for f in found], "auto")
    assert choice.family in ("aicon14", "cern14") and "cern14" in (
        choice.family,
        *choice.equivalent,
    )
    assert choice.scores["aicon14"] == choice.scores["cern14"] >= 40 > choice.scores["aicon12"]
    with pytest.raises(InputError, match="another code family"):
        choose_family([f.family_codes for f in found], "aicon12")
    assert choose_family([f.family_codes for f in found], "cern14").family == "cern14"


def test_mmvii_picture_of_target_55_decodes_as_55_and_its_mirror_as_61() -> None:
    grey = cv2.imread(str(shared_data(*MMVII, "doc_images", "CERN-055.jpg")), cv2.IMREAD_GRAYSCALE)
    # The picture is cropped at 3.2 dot radii: give it the black margin the ring's outer
    # guard samples (at 3.35 radii) need, as on a printed sheet.
    grey = cv2.copyMakeBorder(grey, 80, 80, 80, 80, cv2.BORDER_CONSTANT, value=0)
    params = ExtractionParams(code_family="cern14")
    coded = extract_targets(grey, params).targets.dropna(subset=["code_id"])
    assert coded["code_id"].tolist() == [55]
    mirrored = extract_targets(np.ascontiguousarray(grey[:, ::-1]), params).targets
    assert mirrored.dropna(subset=["code_id"])["code_id"].tolist() == [61]
