"""Ring codes: table size, known words, rotation invariance, sector order, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.targets.codes import (
    CodeRingGeometry,
    code_word,
    decode_word,
    ring_sectors,
    smallest_rotation,
    valid_codes,
    word_from_sectors,
)


def _rotate(word: int, k: int, n: int) -> int:
    return ((word << k) | (word >> (n - k))) & ((1 << n) - 1)


@pytest.mark.parametrize(("n_bits", "count"), [(12, 147), (14, 516)])
def test_table_size_matches_petroff_generator(n_bits: int, count: int) -> None:
    codes = valid_codes(n_bits)
    assert codes.shape == (count,)
    assert np.all(np.diff(codes) > 0)


def test_first_codes_are_pinned() -> None:
    # Values from the AICON-compatible tables (Petroff 2018; TU Dresden marker_detection).
    assert valid_codes(14)[:8].tolist() == [129, 135, 139, 141, 147, 149, 153, 159]
    assert valid_codes(12)[:8].tolist() == [65, 71, 75, 77, 83, 85, 89, 95]
    assert code_word(1, 14) == 0b00000010000001
    assert code_word(516, 14) == int(valid_codes(14)[-1])


@pytest.mark.parametrize("n_bits", [12, 14])
def test_every_code_is_canonical_parity_even_and_has_opposite_pair(n_bits: int) -> None:
    half = n_bits // 2
    for code in valid_codes(n_bits).tolist():
        assert smallest_rotation(code, n_bits) == code
        assert bin(code).count("1") % 2 == 0
        assert (code & ((1 << half) - 1)) & (code >> half)
        assert code != (1 << n_bits) - 1


@pytest.mark.parametrize("n_bits", [12, 14])
def test_decode_is_rotation_invariant(n_bits: int) -> None:
    for code_id in range(1, len(valid_codes(n_bits)) + 1):
        word = code_word(code_id, n_bits)
        for k in range(n_bits):
            assert decode_word(_rotate(word, k, n_bits), n_bits) == code_id


def test_invalid_words_are_rejected() -> None:
    assert decode_word(0, 14) is None
    assert decode_word((1 << 14) - 1, 14) is None  # solid ring
    assert decode_word(0b1, 14) is None  # odd parity
    assert decode_word(0b11, 14) is None  # even parity but no opposite pair


def test_sectors_are_counterclockwise_lsb_first() -> None:
    sectors = ring_sectors(1, 14)
    assert sectors.dtype == bool and sectors.shape == (14,)
    # ID 1 = bits 0 and 7: two opposite sectors starting at 0 deg and 180 deg.
    assert np.flatnonzero(sectors).tolist() == [0, 7]
    for code_id in (24, 43, 106, 516):
        assert decode_word(word_from_sectors(ring_sectors(code_id, 14)), 14) == code_id


def test_mirrored_reading_gives_another_id() -> None:
    # Reading the ring the wrong way round must not silently give the same ID (ID 106 on the
    # real sheet decodes as 92 mirrored), which is why the order is pinned.
    mirrored = word_from_sectors(ring_sectors(106, 14)[::-1])
    assert decode_word(mirrored, 14) == 92


def test_bad_arguments_raise_input_error() -> None:
    with pytest.raises(InputError):
        valid_codes(13)
    with pytest.raises(InputError):
        code_word(0, 14)
    with pytest.raises(InputError):
        code_word(148, 12)


def test_ring_geometry_defaults_and_validation() -> None:
    geometry = CodeRingGeometry()
    assert geometry.inner_radius_ratio == 2.0 and geometry.outer_radius_ratio == 3.0
    assert geometry.mid_radius_ratio == 2.5
    with pytest.raises(ValueError):
        CodeRingGeometry(inner_radius_ratio=3.0, outer_radius_ratio=2.5)
