"""Which code family a run's images carry: a run-level decision from every image's decodes.

Under ``extract.code_family = "auto"`` every image is decoded by every family
(`ivmp_core.targets.detection.Extraction.family_codes`); a ring of another family can still
read as a valid word now and then (a 14-bit ring read as 12 sectors decodes to some 12-bit
number on a few targets per image), but those numbers do not come back image after image. So a
family's score is its *consistent* decodes: (image, number) pairs whose number is also decoded
in at least one other image (any decode when the run has a single image). The family with the
highest score wins (ties: registry order, `ivmp_core.targets.code_families.FAMILY_NAMES`);
families whose decodes are identical in every image are reported as equivalent (MMVII's cern14
and aicon14 share one table).

A family named explicitly is kept unless another family scores more than twice as high (and
at least 10 more): then the images carry another family and the run refuses with one line
(a wrong family forced), rather than deliver numbers that are not the targets'.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ivmp_core.errors import InputError
from ivmp_core.targets.code_families import FAMILY_NAMES


@dataclass(frozen=True)
class FamilyChoice:
    """The run's family: ``family`` (None when codes are not read), what was asked
    (``requested``), each family's consistent decodes (``scores``), the families decoding
    exactly like the chosen one (``equivalent``) and a one-line ``reason``."""

    family: str | None
    requested: str | None
    scores: dict[str, int] = field(default_factory=dict)
    equivalent: tuple[str, ...] = ()
    reason: str = ""

    def as_dict(self) -> dict[str, object]:
        return {
            "code_family": self.family,
            "requested": self.requested,
            "consistent_decodes": dict(self.scores),
            "equivalent": list(self.equivalent),
            "reason": self.reason,
        }


def _ids(codes: object) -> np.ndarray:
    values: Any = pd.array(list(codes), dtype="Int64")  # type: ignore[call-overload]
    return np.asarray(values[~values.isna()], dtype=np.int64)


def consistent_decodes(per_image: list[np.ndarray]) -> int:
    """Decodes whose number is decoded in another image too (all of them for one image).

    ``per_image``: per image, the int array of the numbers decoded there (each at most once).
    """
    if len(per_image) == 1:
        return int(per_image[0].size)
    seen = Counter(int(n) for ids in per_image for n in set(ids.tolist()))
    return int(sum(sum(1 for n in ids.tolist() if seen[int(n)] > 1) for ids in per_image))


def choose_family(
    family_codes: Sequence[Mapping[str, Any]],
    requested: str | None,
    n_images: int | None = None,
) -> FamilyChoice:
    """Decide the run's family.

    Args:
        family_codes: per processed image, {family name: that image's code IDs per target
            (None/NaN/<NA> = uncoded)}; the same family names in every image.
        requested: ``extract.code_family`` (None: the legacy single family, nothing to decide).
        n_images: images in the run (for the messages), default len(family_codes).

    Raises:
        InputError: ``auto`` and no family decodes anything; or a named family that another
            family beats more than twice over.
    """
    n_images = len(family_codes) if n_images is None else n_images
    if requested is None or not family_codes:
        return FamilyChoice(requested, requested, reason="single family, nothing to decide")
    names = [n for n in FAMILY_NAMES if n in family_codes[0]]
    ids = {n: [_ids(img[n]) for img in family_codes] for n in names}
    scores = {n: consistent_decodes(ids[n]) for n in names}
    best = max(names, key=lambda n: scores[n])  # first in registry order on ties
    if requested == "auto":
        if scores[best] == 0:
            raise InputError(
                f"no coded target decodes in any of {n_images} images "
                f"(code families tried: {', '.join(names)})"
            )
        chosen, reason = best, f"auto: {best} has the most consistent decodes"
    else:
        chosen = requested
        if scores[best] > 2 * scores[requested] and scores[best] >= scores[requested] + 10:
            raise InputError(
                f"extract.code_family={requested} decodes {scores[requested]} consistent "
                f"targets but {best} decodes {scores[best]}: the images carry another code "
                "family (use extract.code_family=auto)"
            )
        reason = f"{requested} as set"
    equivalent = tuple(
        n
        for n in names
        if n != chosen
        and all(np.array_equal(a, b) for a, b in zip(ids[n], ids[chosen], strict=True))
        and scores[n] > 0
    )
    return FamilyChoice(chosen, requested, scores, equivalent, reason)
