"""AICON-compatible ring codes of circular coded targets (12 and 14 bits).

A coded target is a centre dot surrounded by a ring split into ``n_bits`` equal sectors, each
either reflective (1) or not (0). The scheme (patent DE19733466A1, published as code by
M. Petroff in 2018 and used by AICON 3D Studio compatible tools such as TU Dresden's
``marker_detection``):

- the *code* of a ring is the smallest value over all bitwise rotations of its ring word, so
  the code does not depend on where reading starts (rotation invariance);
- a code is valid when it has an even number of 1 bits (parity), at least one pair of
  diametrically opposite sectors that are both 1, and at least one 0 bit (a solid ring has no
  bit transition, so it cannot be told from a plain annulus);
- the ID is the rank of the code in the ascending list of valid codes, plus one.

This gives 147 IDs for 12 bits and 516 for 14 bits. There is no limit on the number of bit
transitions beyond excluding the solid ring: a limit of 8 or fewer transitions would drop the
codes of IDs 102, 103 and 105 and renumber IDs 106 and 107, which the real sheet contradicts. Bit order: going counterclockwise around
the target as seen by a viewer facing it, sector ``k`` carries bit ``k`` of the word (bit 0 =
least significant). Equivalently, reading clockwise as seen gives the word most significant
bit first, which is how Petroff's sheet generator draws it; the IDs decoded on the real sheet
``coded_targets_tu_dresden/in.jpg`` (1, 3, 24, 43, 44, 49, 50, 70, 71, 91, 106, 107) pin this
order down, since the mirror-image order yields different IDs.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from pydantic import Field, model_validator

from ivmp_core.errors import InputError
from ivmp_core.params import Params

SUPPORTED_BITS = (12, 14)


class CodeRingGeometry(Params):
    """Radial extent of the code ring, in multiples of the centre-dot radius.

    Petroff's and AICON's layout: ring from 2 to 3 dot radii, with a dark gap between the dot
    (radius 1) and the ring (from 2).
    """

    inner_radius_ratio: float = Field(default=2.0, gt=1.0)
    outer_radius_ratio: float = Field(default=3.0, gt=1.0)

    @model_validator(mode="after")
    def _check_order(self) -> CodeRingGeometry:
        if self.outer_radius_ratio <= self.inner_radius_ratio:
            raise ValueError("outer_radius_ratio must exceed inner_radius_ratio")
        return self

    @property
    def mid_radius_ratio(self) -> float:
        """Radius (in dot radii) of the circle through the middle of the ring."""
        return 0.5 * (self.inner_radius_ratio + self.outer_radius_ratio)


def _check_bits(n_bits: int) -> int:
    if int(n_bits) not in SUPPORTED_BITS:
        raise InputError(f"n_bits must be one of {SUPPORTED_BITS}, got {n_bits}")
    return int(n_bits)


def _rotate_left(word: int, shift: int, n_bits: int) -> int:
    mask = (1 << n_bits) - 1
    return ((word << shift) | (word >> (n_bits - shift))) & mask


def smallest_rotation(word: int, n_bits: int) -> int:
    """The smallest value among the ``n_bits`` bitwise rotations of ``word``."""
    word = int(word) & ((1 << n_bits) - 1)
    return min(_rotate_left(word, k, n_bits) for k in range(n_bits))


def _is_valid_code(code: int, n_bits: int) -> bool:
    half = n_bits // 2
    low = code & ((1 << half) - 1)
    opposite_pair = (low & (code >> half)) != 0
    even_parity = bin(code).count("1") % 2 == 0
    has_gap = code != (1 << n_bits) - 1
    return even_parity and opposite_pair and has_gap


@lru_cache(maxsize=len(SUPPORTED_BITS))
def _code_table(n_bits: int) -> tuple[int, ...]:
    codes = {smallest_rotation(w, n_bits) for w in range(1, 1 << n_bits)}
    return tuple(sorted(c for c in codes if _is_valid_code(c, n_bits)))


def valid_codes(n_bits: int) -> np.ndarray:
    """Sorted valid code words for ``n_bits`` (12 or 14); the ID of ``codes[i]`` is ``i + 1``.

    Returns:
        int64 array, shape (147,) for 12 bits or (516,) for 14 bits, ascending.
    """
    return np.array(_code_table(_check_bits(n_bits)), dtype=np.int64)


def code_word(code_id: int, n_bits: int) -> int:
    """Canonical ring word (smallest rotation) of ``code_id`` (1-based)."""
    table = _code_table(_check_bits(n_bits))
    if not 1 <= int(code_id) <= len(table):
        raise InputError(f"code_id {code_id} out of range 1..{len(table)} for {n_bits} bits")
    return table[int(code_id) - 1]


def decode_word(word: int, n_bits: int) -> int | None:
    """ID of a ring word read from any starting sector, or None when it is not a valid code.

    ``word`` must be read in the order of `ring_sectors` (sector k -> bit k, counterclockwise
    as seen facing the target); the starting sector is arbitrary.
    """
    table = _code_table(_check_bits(n_bits))
    code = smallest_rotation(int(word), n_bits)
    index = int(np.searchsorted(table, code))
    if index < len(table) and table[index] == code:
        return index + 1
    return None


def word_from_sectors(sectors: np.ndarray) -> int:
    """Ring word from per-sector bits: ``sectors[k]`` (bool/0-1, shape (n_bits,)) is bit k."""
    bits = np.asarray(sectors).astype(bool).ravel()
    return int(sum(1 << k for k, b in enumerate(bits) if b))


def ring_sectors(code_id: int, n_bits: int) -> np.ndarray:
    """Reflective sectors of the ring of ``code_id``.

    Returns:
        bool array, shape (n_bits,). Element k covers the angles
        ``[k, k + 1) * 360 / n_bits`` deg, counterclockwise from the +x axis of the target's
        local face frame (x right, y up, as seen by a viewer facing the target); True means
        reflective (same brightness as the centre dot). In image pixel coordinates (v down)
        counterclockwise-as-seen is clockwise in (u, v).
    """
    word = code_word(code_id, n_bits)
    return np.array([(word >> k) & 1 for k in range(n_bits)], dtype=bool)
