"""Do decoded numbers name the same physical target in every image? A check without truth.

For a nearly flat object, the images of its targets in two frames are related by a plane
homography. For each pair of images sharing enough decoded numbers, a RANSAC homography
(OpenCV) maps one frame's decoded targets onto the other's; a number whose mapped position
lands far from the target of that number in the other frame is inconsistent in that pair.

Two kinds of inconsistency are told apart:

- a target off the plane (a raised target on a fixture) is off in (nearly) every pair: its
  parallax, not a decoding error; such numbers are listed as ``off_plane``;
- a wrong number in one image is off in the pairs of *that* image only, while the same number
  fits elsewhere: counted as ``suspect`` observations (each a candidate misread);
- a number that no other image paired with this one shows (a misread into a number that is
  not on the object) cannot be confirmed: ``unconfirmed``, when the image itself took part in
  a tested pair (an image with too few numbers to pair with any other is left as it is).

Lens distortion bends the mapping by up to some px near the frame corners, so the tolerance
(``tolerance_px``) must be well below the target spacing but above the distortion residual.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import cv2
import numpy as np
import pandas as pd


@dataclass(frozen=True)
class Consistency:
    """Outcome of `check_consistency`.

    ``pairs``: image pairs tested; ``residual_px``: per tested (pair, number) the distance
    between mapped and observed centre, px; ``off_plane``: numbers off in most pairs;
    ``suspect``: (image_id, number) observations off in most of their image's pairs while the
    number fits in other images; ``duplicates``: (image_id, number) read on more than one
    target of one image; ``unconfirmed``: (image_id, number) in no tested pair while the image
    is in one; ``n_numbers``: distinct numbers decoded; ``n_observations``: decodes.
    """

    pairs: int
    residual_px: np.ndarray
    residual_code_id: np.ndarray
    """(M,) int: the number of each ``residual_px`` entry."""
    off_plane: tuple[int, ...]
    suspect: tuple[tuple[str, int], ...]
    duplicates: tuple[tuple[str, int], ...]
    unconfirmed: tuple[tuple[str, int], ...]
    n_numbers: int
    n_observations: int
    per_observation: pd.DataFrame = field(repr=False, default_factory=pd.DataFrame)


def check_consistency(
    observations: pd.DataFrame,
    tolerance_px: float = 12.0,
    min_common: int = 12,
    off_fraction: float = 0.5,
) -> Consistency:
    """Check decoded numbers across images.

    Args:
        observations: rows with ``image_id``, ``code_id`` (nullable; uncoded rows ignored),
            ``u_px``, ``v_px`` (px).
        tolerance_px: largest mapped-vs-observed distance of a consistent decode.
        min_common: numbers two images must share for their homography to be fitted.
        off_fraction: share of an observation's (or number's) pairs it must be off in to be
            called suspect (off-plane).
    """
    coded = observations[observations["code_id"].notna()]
    coded = coded.assign(code_id=coded["code_id"].astype(np.int64))
    counts = coded.groupby(["image_id", "code_id"]).size()
    duplicates = tuple((str(i), int(c)) for i, c in counts[counts > 1].index.tolist())
    unique = coded.drop_duplicates(["image_id", "code_id"], keep=False)
    by_image = {
        str(i): g.set_index("code_id")[["u_px", "v_px"]] for i, g in unique.groupby("image_id")
    }
    rows: list[tuple[str, str, int, float]] = []
    n_pairs = 0
    for a, b in combinations(sorted(by_image), 2):
        common = by_image[a].index.intersection(by_image[b].index)
        if common.size < min_common:
            continue
        src = by_image[a].loc[common].to_numpy(np.float64)
        dst = by_image[b].loc[common].to_numpy(np.float64)
        h, _ = cv2.findHomography(
            src, dst, cv2.RANSAC, tolerance_px, maxIters=2000, confidence=0.999
        )
        if h is None:
            continue
        n_pairs += 1
        mapped = cv2.perspectiveTransform(src[None], h)[0]
        res = np.hypot(*(mapped - dst).T)
        for code, r in zip(common, res, strict=True):
            rows.append((a, b, int(code), float(r)))
    table = pd.DataFrame(rows, columns=["image_a", "image_b", "code_id", "residual_px"])
    off = table["residual_px"] > tolerance_px
    off_by_number = off.groupby(table["code_id"]).mean() if len(table) else pd.Series()
    off_plane = tuple(
        int(c)
        for c, f in zip(off_by_number.index.tolist(), off_by_number.tolist(), strict=True)
        if f >= off_fraction
    )
    per_obs = pd.concat(
        [
            table.rename(columns={"image_a": "image_id"})[["image_id", "code_id"]].assign(off=off),
            table.rename(columns={"image_b": "image_id"})[["image_id", "code_id"]].assign(off=off),
        ],
        ignore_index=True,
    )
    suspect: list[tuple[str, int]] = []
    if len(per_obs):
        share = per_obs.groupby(["image_id", "code_id"])["off"].mean()
        for (image, code), f in zip(share.index.tolist(), share.tolist(), strict=True):
            if f >= off_fraction and int(code) not in off_plane:
                suspect.append((str(image), int(code)))
    tested = set(per_obs[["image_id", "code_id"]].itertuples(index=False, name=None))
    paired = {i for i, _ in tested}
    unconfirmed = tuple(
        (str(i), int(c))
        for i, c in unique[["image_id", "code_id"]].itertuples(index=False, name=None)
        if str(i) in paired and (str(i), int(c)) not in tested
    )
    return Consistency(
        n_pairs,
        table["residual_px"].to_numpy(),
        table["code_id"].to_numpy(np.int64),
        off_plane,
        tuple(suspect),
        duplicates,
        unconfirmed,
        int(coded["code_id"].nunique()),
        len(coded),
        per_obs,
    )


def tolerance_for(observations: pd.DataFrame) -> float:
    """Default tolerance, px: the median coded dot's ring reach (3 x its semi-major axis), at
    least 12 px. A wrong number lands on another target, at least two ring radii away (the
    rings of neighbours do not overlap); lens distortion bends a plane homography by less."""
    coded = observations[observations["code_id"].notna()]
    if not len(coded) or "semi_major_px" not in coded:
        return 12.0
    return max(12.0, 3.0 * float(coded["semi_major_px"].median()))


def demote_inconsistent(
    observations: pd.DataFrame, tolerance_px: float | None = None
) -> tuple[pd.DataFrame, Consistency]:
    """``observations`` with the code_id of every suspect or unconfirmed observation
    (`check_consistency`) and of every number read twice in one image set to <NA> (they stay as uncoded targets),
    and the check itself. Rows, order and every other column are unchanged."""
    tol = tolerance_for(observations) if tolerance_px is None else tolerance_px
    check = check_consistency(observations, tolerance_px=tol)
    bad = set(check.suspect) | set(check.duplicates) | set(check.unconfirmed)
    if not bad:
        return observations, check
    codes = observations["code_id"].astype("Int64")
    keys = list(zip(observations["image_id"].astype(str), codes, strict=True))
    drop = np.array([(i, int(c)) in bad if c is not pd.NA else False for i, c in keys])
    return observations.assign(code_id=codes.mask(drop)), check
