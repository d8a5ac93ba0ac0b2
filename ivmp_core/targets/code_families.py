"""Code families of circular coded targets, as data: ring layout, code words and target numbers.

A family says how many sectors the ring has, where the ring lies (in centre-dot radii), which
ring words are valid and which target number each valid word carries. Decoding is the same for
every family (`CodeFamily.decode`): the ring is read sector by sector (sector ``k`` = bit ``k``,
counterclockwise as seen facing the target, `ivmp_core.targets.code_ring`), and since the
starting sector is unknown, words equal up to a circular shift are the same code.

Families:

- ``aicon12``, ``aicon14``: the AICON-compatible rings (`ivmp_core.targets.codes`), target
  number = rank of the smallest rotation among the valid codes, plus one.
- ``cern14``: MMVII's "CERN" circular target (``CodedTarget-Theory.tex`` of MMVII: a centre
  disk inside a ring of 14 sectors; full circular-permutation ambiguity, so the code set is
  built on rotation classes; robustness to misread bits is the minimal *quotient* Hamming
  distance ``D_H^S(V1, V2) = min_s D_H(V1, s(V2))`` between the classes). The set below is
  MMVII's 14-bit table ``14bit_lookup.txt`` (target number -> word): every rotation class of
  even weight (quotient distance >= 2 between any two codes: one misread bit never gives
  another code) with at least one pair of diametrically opposite 1 sectors and at least one 0
  sector, numbered in ascending order of its smallest rotation. That is the AICON 14-bit rule,
  which is why MMVII calls the family compatible with commercial software: the two decode to
  the same numbers (checked against the lookup file in the tests). The run-length statistic of
  the design document (longest run of equal sectors) is reported by `CodeFamily.max_run`; MMVII
  does not restrict it for this family. Bit order pinned on ``doc_images/CERN-055.jpg``: the
  counterclockwise reading gives 55, the mirror reading 61.

Decision margin (`CodeFamily.decode`): a ring is given a number only when its hard read is a
valid word *and* every other code (any rotation) would need sectors flipped whose evidence adds
up to ``min_margin`` or more; a read that is one doubtful sector pair away from another number
stays uncoded.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ivmp_core.errors import InputError
from ivmp_core.targets.codes import CodeRingGeometry

FAMILY_NAMES = ("aicon12", "aicon14", "cern14")
"""Registry order; `auto` breaks ties in this order."""


def _rotations(words: np.ndarray, n_bits: int) -> np.ndarray:
    """(len(words), n_bits) int64: every circular shift of each word."""
    w = np.asarray(words, dtype=np.int64)[:, None]
    k = np.arange(n_bits, dtype=np.int64)[None, :]
    mask = (1 << n_bits) - 1
    return ((w << k) | (w >> ((n_bits - k) % n_bits))) & mask


def _bits(words: np.ndarray, n_bits: int) -> np.ndarray:
    """(..., n_bits) bool: bit k of each word."""
    return ((np.asarray(words, dtype=np.int64)[..., None] >> np.arange(n_bits)) & 1).astype(bool)


@lru_cache(maxsize=4)
def rotation_class_table(n_bits: int) -> np.ndarray:
    """Smallest rotation of every word 0 .. 2**n_bits - 1 (int64, shape (2**n_bits,)); read-only."""
    table = _rotations(np.arange(1 << n_bits), n_bits).min(axis=1)
    table.flags.writeable = False
    return table


def quotient_hamming(a: int, b: int, n_bits: int) -> int:
    """``D_H^S(a, b)``: fewest differing sectors between ``a`` and any circular shift of ``b``."""
    shifted = _rotations(np.array([b]), n_bits)[0]
    return int(min(bin(int(a) ^ int(s)).count("1") for s in shifted))


def _aicon_rule_words(n_bits: int) -> np.ndarray:
    """Smallest rotations of the even-weight, opposite-pair, not-solid classes, ascending."""
    canon = np.unique(rotation_class_table(n_bits)[1:])
    half = n_bits // 2
    weight = _bits(canon, n_bits).sum(axis=1)
    opposite = (canon & ((1 << half) - 1)) & (canon >> half)
    keep = (weight % 2 == 0) & (opposite != 0) & (canon != (1 << n_bits) - 1)
    return canon[keep]


@dataclass(frozen=True)
class Decoded:
    """A ring's decode: ``code_id`` (None = uncoded), ``margin`` = summed evidence of the
    sectors the nearest *other* code would need flipped (inf when there is none),
    ``distance`` = quotient Hamming distance of the read to that other code, ``valid`` = the
    read itself is a code of the family."""

    code_id: int | None
    margin: float
    distance: int
    valid: bool


@dataclass(frozen=True)
class CodeFamily:
    """One family: ring layout and the target number of each valid word.

    ``words[i]`` (smallest rotation) carries target number ``numbers[i]``.
    """

    name: str
    n_bits: int
    words: tuple[int, ...]
    numbers: tuple[int, ...]
    ring: CodeRingGeometry = CodeRingGeometry()
    description: str = ""
    _by_word: dict[int, int] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.words) != len(self.numbers) or not self.words:
            raise InputError(f"code family {self.name}: words and numbers must pair up")
        canon = rotation_class_table(self.n_bits)[np.asarray(self.words, dtype=np.int64)]
        if np.any(canon != np.asarray(self.words)) or len(set(self.words)) != len(self.words):
            raise InputError(f"code family {self.name}: words must be distinct smallest rotations")
        self._by_word.update(zip(self.words, self.numbers, strict=True))

    def word(self, number: int) -> int:
        """Smallest-rotation ring word of target ``number``."""
        try:
            return self.words[self.numbers.index(int(number))]
        except ValueError:
            raise InputError(f"{self.name} has no target number {number}") from None

    def sectors(self, number: int) -> np.ndarray:
        """(n_bits,) bool: sector k (counterclockwise as seen from +x) reflective."""
        return _bits(np.array(self.word(number)), self.n_bits)

    def max_run(self, number: int) -> int:
        """Longest circular run of equal sectors of target ``number`` (the design document's
        run-length criterion)."""
        s = self.sectors(number)
        if np.all(s == s[0]):
            return self.n_bits
        twice = np.r_[s, s]
        starts = np.flatnonzero(np.r_[True, twice[1:] != twice[:-1], True])
        return int(np.diff(starts).max())

    def min_distance(self) -> int:
        """Smallest quotient Hamming distance between two codes of the family."""
        rot = _bits(_rotations(np.asarray(self.words), self.n_bits), self.n_bits)
        base = _bits(np.asarray(self.words), self.n_bits)
        d = (base[:, None, None, :] != rot[None, :, :, :]).sum(axis=3).min(axis=2)
        np.fill_diagonal(d, self.n_bits + 1)
        return int(d.min())

    def decode(self, evidence: np.ndarray, min_margin: float) -> Decoded:
        """Decode a ring from per-sector evidence.

        Args:
            evidence: (n_bits,) float in [-1, 1], sector k read from the starting sector on
                (any start): > 0 reflective, < 0 not; |evidence| is how clearly.
            min_margin: smallest summed |evidence| of the sectors that would have to be
                misread for the ring to be another code.
        """
        e = np.asarray(evidence, dtype=np.float64).ravel()
        if e.size != self.n_bits:
            raise InputError(f"{self.name} reads {self.n_bits} sectors, got {e.size}")
        hard = e > 0
        word = int(np.sum(hard.astype(np.int64) << np.arange(self.n_bits)))
        canon = int(rotation_class_table(self.n_bits)[word])
        number = self._by_word.get(canon)
        # For code rows b (0/1) and the read h: [b != h] = b + h - 2 b h, so the summed
        # evidence |e| over differing sectors, and their count, are two matrix products.
        table, ones = _family_bits(self)  # (n_codes * n_bits, n_bits) float64, row sums
        a = np.abs(e)
        h = hard.astype(np.float64)
        cost = table @ (a - 2.0 * h * a) + float(h @ a)
        hamming = np.rint(ones + h.sum() - 2.0 * (table @ h)).astype(np.int64)
        if number is not None:
            other = _family_numbers(self) != number
            cost, hamming = cost[other], hamming[other]
        i = int(np.argmin(cost)) if cost.size else -1
        margin = float(cost[i]) if i >= 0 else float("inf")
        distance = int(hamming[i]) if i >= 0 else self.n_bits
        if number is None or margin < min_margin:
            return Decoded(None, margin, distance, number is not None)
        return Decoded(number, margin, distance, True)


@lru_cache(maxsize=8)
def _family_bits(family: CodeFamily) -> tuple[np.ndarray, np.ndarray]:
    rot = _rotations(np.asarray(family.words), family.n_bits).ravel()
    table = _bits(rot, family.n_bits).astype(np.float64)
    return table, table.sum(axis=1)


@lru_cache(maxsize=8)
def _family_numbers(family: CodeFamily) -> np.ndarray:
    return np.repeat(np.asarray(family.numbers), family.n_bits)


def family_from_lookup(
    name: str,
    n_bits: int,
    rows: np.ndarray,
    ring: CodeRingGeometry | None = None,
    description: str = "",
) -> CodeFamily:
    """A family from a lookup table: ``rows`` (N, 2) int = (target number, word in any rotation),
    as MMVII's ``14bit_lookup.txt``."""
    rows = np.asarray(rows, dtype=np.int64)
    if rows.ndim != 2 or rows.shape[1] != 2 or np.any(rows[:, 1] >= 1 << n_bits):
        raise InputError(f"lookup of {name}: expected (number, {n_bits}-bit word) rows")
    canon = rotation_class_table(n_bits)[rows[:, 1]]
    return CodeFamily(
        name,
        n_bits,
        tuple(int(c) for c in canon),
        tuple(int(n) for n in rows[:, 0]),
        ring or CodeRingGeometry(),
        description,
    )


@lru_cache(maxsize=len(FAMILY_NAMES))
def code_family(name: str) -> CodeFamily:
    """The registered family ``name`` (one of `FAMILY_NAMES`)."""
    if name not in FAMILY_NAMES:
        raise InputError(f"unknown code family {name!r}; known: {', '.join(FAMILY_NAMES)}")
    n_bits = 12 if name == "aicon12" else 14
    words = _aicon_rule_words(n_bits)
    numbers = np.arange(1, words.size + 1)
    description = {
        "aicon12": "AICON-compatible 12-bit ring (Petroff 2018), ring 2-3 dot radii",
        "aicon14": "AICON-compatible 14-bit ring (Petroff 2018), ring 2-3 dot radii",
        "cern14": "MMVII CERN 14-bit circular code (14bit_lookup.txt), ring 2-3 dot radii",
    }[name]
    return CodeFamily(
        name,
        n_bits,
        tuple(int(w) for w in words),
        tuple(int(n) for n in numbers),
        CodeRingGeometry(),
        description,
    )
