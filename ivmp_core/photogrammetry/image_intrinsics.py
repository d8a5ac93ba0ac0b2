"""Per-image intrinsics (`adjust.per_image_intrinsics`): each image's own principal distance or
principal point, as offsets from its camera's values.

A hand-held camera refocuses between exposures, and its principal distance (and point) moves
with the focus; one set of intrinsics per camera then leaves a residual field per image that
the poses cannot take (`docs/real_photographs_sigma0.md`). The offsets are unknowns of the
network (`network.Network.image_terms`; their Jacobian columns in `network.jacobian`), so the
weighted steps fit them and the covariance is marginal over them. One reference image per
camera is held while solving (else a camera's value and its images' common offset would be
one degree of freedom twice); `centre_image_offsets` then moves the mean into the camera.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CAMERAS
from ivmp_core.photogrammetry.adjust_params import AdjustParams
from ivmp_core.photogrammetry.network import IMAGE_TERMS, INTRINSIC_NAMES, Network


def image_intrinsics(
    frame: np.ndarray, camera: np.ndarray, n_frames: int, terms: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Zero ``image_offsets`` (F, 2, k) and ``image_free`` (F, 2) for observations at
    ``frame``, ``camera`` (n,): every observed image free except, per camera, the one with the
    most observations (the reference, held)."""
    bad = [t for t in terms if t not in IMAGE_TERMS]
    if bad or len(set(terms)) != len(terms):
        raise InputError(f"per-image intrinsics {list(terms)}: each one of {list(IMAGE_TERMS)}")
    counts = np.zeros((n_frames, 2), dtype=np.int64)
    np.add.at(counts, (frame, camera), 1)
    free = counts > 0
    for c in range(2):
        if free[:, c].any():
            free[int(np.argmax(counts[:, c])), c] = False
    return np.zeros((n_frames, 2, len(terms))), free


def centre_image_offsets(net: Network) -> None:
    """Move the mean offset of each camera's observed images into the camera (in place): the
    same model, with a camera's value the mean of its images'."""
    if not net.image_terms or net.image_offsets is None or net.image_free is None:
        return
    observed = np.zeros(net.image_free.shape, dtype=bool)
    observed[net.frame, net.camera] = True
    for c in range(2):
        if not observed[:, c].any():
            continue
        mean = net.image_offsets[observed[:, c], c].mean(axis=0)
        net.image_offsets[:, c] -= mean
        for j, name in enumerate(net.image_terms):
            for col in (0, 1) if name == "f" else (INTRINSIC_NAMES.index(name),):
                net.intrinsics[c, col] += mean[j]


def check_image_terms(params: AdjustParams) -> None:
    """Per-image intrinsics are offsets from a camera value the adjustment refines too."""
    terms = params.per_image_intrinsics
    if len(set(terms)) != len(terms):
        raise InputError(f"adjust.per_image_intrinsics {list(terms)} names a term twice")
    if "f" in terms and not params.refine_focal_length:
        raise InputError("adjust.per_image_intrinsics 'f' needs adjust.refine_focal_length")
    if {"cx", "cy"} & set(terms) and not params.refine_principal_point:
        raise InputError("adjust.per_image_intrinsics 'cx'/'cy' need adjust.refine_principal_point")


def image_offset_summary(net: Network) -> dict[str, Any] | None:
    """Per camera and term, the images' offsets from the camera's value (px): RMS, max |.|,
    the number of images; None without per-image intrinsics."""
    if not net.image_terms or net.image_offsets is None:
        return None
    observed = np.zeros(net.image_offsets.shape[:2], dtype=bool)
    observed[net.frame, net.camera] = True
    out: dict[str, Any] = {"terms": list(net.image_terms)}
    for c, cam in enumerate(CAMERAS):
        off = net.image_offsets[observed[:, c], c]
        out[cam] = {
            name: {
                "n_images": int(len(off)),
                "rms_px": float(np.sqrt(np.mean(off[:, j] ** 2))) if len(off) else None,
                "max_abs_px": float(np.abs(off[:, j]).max()) if len(off) else None,
            }
            for j, name in enumerate(net.image_terms)
        }
    return out
