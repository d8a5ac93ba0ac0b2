"""A rig calibration file (`ivmp calibrate --json`, `calibrate.rig_file`, a stored `rig.json`):
the `Rig` it holds, and what it must declare before its numbers are used.

`ivmp calibrate --json` writes the pixel convention and distortion model it used and, when it
could compute one, the (24, 24) covariance of the calibrated parameters. A file from another
tool (or an edited one) may use another convention (the corner of the first pixel at (0, 0)
shifts every principal point by half a pixel), another distortion model (fisheye, rational
k4..k6), or a covariance that is not one. Each would bias or break the measurement later and
far from its cause, so the calibrate stage refuses them here, naming the file and the field.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
from pydantic import ValidationError

from ivmp_core.calibration.binocular import PIXEL_CONVENTION
from ivmp_core.calibration.rig_quality import COVARIANCE_PARAMETERS
from ivmp_core.errors import InputError
from ivmp_core.geometry.camera_model import CameraIntrinsics, Rig
from ivmp_core.params import describe_validation_error

DISTORTION_MODEL = "OpenCV k1, k2, p1, p2, k3"
# Symmetry and eigenvalue tolerances relative to the largest eigenvalue: round-off of a JSON
# round trip is ~1e-16; a real defect (an edited or mis-assembled matrix) is far larger.
_REL_TOL = 1e-9


def _normalised(text: str) -> str:
    return re.sub(r"[^a-z0-9()]", "", text.lower().replace("center", "centre"))


def check_conventions(obj: dict[str, Any], where: str) -> list[str]:
    """Refuse a declared pixel convention or distortion model other than IVMP's.

    Returns the names of the fields the file does not declare (IVMP's are assumed for them).
    Raises InputError naming the file, the field and what IVMP implements.
    """
    assumed = []
    for key, ours in (
        ("pixel_convention", PIXEL_CONVENTION),
        ("distortion_model", DISTORTION_MODEL),
    ):
        value = obj.get(key)
        if value is None:
            assumed.append(key)
        elif not isinstance(value, str) or _normalised(value) != _normalised(ours):
            raise InputError(
                f"calibrate.rig_file {where}: {key} {value!r} is not implemented "
                f"(IVMP uses {ours!r}): convert the calibration first"
            )
    return assumed


def covariance_status(obj: dict[str, Any], where: str) -> str:
    """'present' for a valid covariance, 'absent' for none; refuses any other covariance.

    Valid: `{"parameters": COVARIANCE_PARAMETERS, "matrix": 24 x 24}`, finite, symmetric and
    positive semi-definite (to a relative 1e-9 of its largest eigenvalue).
    """
    cov = obj.get("covariance")
    if cov is None:
        return "absent"
    head = f"calibrate.rig_file {where}: covariance"
    if not isinstance(cov, dict) or list(cov.get("parameters", [])) != list(COVARIANCE_PARAMETERS):
        raise InputError(
            f"{head} needs 'parameters' in the order of `ivmp calibrate --json` "
            f"({COVARIANCE_PARAMETERS[0]} ... {COVARIANCE_PARAMETERS[-1]}) and 'matrix'"
        )
    try:
        matrix = np.asarray(cov.get("matrix"), dtype=np.float64)
    except (TypeError, ValueError):
        matrix = np.empty(0)
    n = len(COVARIANCE_PARAMETERS)
    if matrix.shape != (n, n) or not np.all(np.isfinite(matrix)):
        raise InputError(f"{head} matrix is not {n} x {n} finite numbers")
    scale = max(float(np.max(np.abs(matrix))), np.finfo(float).tiny)
    asym = float(np.max(np.abs(matrix - matrix.T)))
    if asym > _REL_TOL * scale:
        raise InputError(f"{head} matrix is not symmetric (largest difference {asym:.3g})")
    eig = np.linalg.eigvalsh(matrix)
    if eig[0] < -_REL_TOL * max(float(eig[-1]), np.finfo(float).tiny):
        raise InputError(
            f"{head} matrix is not positive semi-definite (smallest eigenvalue {eig[0]:.3g}, "
            f"largest {eig[-1]:.3g})"
        )
    return "present"


def _camera(obj: Any, name: str, where: str) -> CameraIntrinsics:
    if not isinstance(obj, dict):
        raise InputError(f"{where}: no '{name}' camera object: not an `ivmp calibrate` result")
    size = obj.get("image_size_px")
    width = obj.get("width_px", size[0] if isinstance(size, list) and len(size) == 2 else None)
    height = obj.get("height_px", size[1] if isinstance(size, list) and len(size) == 2 else None)
    try:
        return CameraIntrinsics(
            width_px=int(width),  # type: ignore[arg-type]
            height_px=int(height),  # type: ignore[arg-type]
            fx_px=float(obj["fx"]),
            fy_px=float(obj["fy"]),
            cx_px=float(obj["cx"]),
            cy_px=float(obj["cy"]),
            dist=tuple(float(d) for d in obj["dist"]),  # type: ignore[arg-type]
        )
    except ValidationError as exc:  # a value out of range: name the field, in one line
        raise InputError(f"{where}: camera '{name}': {describe_validation_error(exc)}") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"{where}: camera '{name}' lacks a valid {exc} (fx, fy, cx, cy, dist with 5 terms, "
            "image size): not an `ivmp calibrate` result"
        ) from None


def rig_from_calibration(obj: Any, where: str) -> Rig:
    """The `Rig` of an `ivmp calibrate --json` object (or of a stored `rig.json`).

    Raises InputError (naming ``where``) for anything that is not such an object.
    """
    if not isinstance(obj, dict) or not {"main", "assistant", "assistant_from_main"} <= set(obj):
        raise InputError(
            f"{where}: not a rig calibration (needs main, assistant and assistant_from_main, "
            "as `ivmp calibrate --json` writes)"
        )
    xform = obj["assistant_from_main"]
    try:
        rot = np.asarray(xform["R"], dtype=float)
        t = np.asarray(xform["t_mm"], dtype=float)
        if rot.shape != (3, 3) or t.shape != (3,) or not np.all(np.isfinite(rot)):
            raise ValueError
        return Rig(
            main=_camera(obj["main"], "main", where),
            assistant=_camera(obj["assistant"], "assistant", where),
            R=tuple(tuple(float(v) for v in row) for row in rot),  # type: ignore[arg-type]
            t_mm=tuple(float(v) for v in t),  # type: ignore[arg-type]
        )
    except ValidationError as exc:
        raise InputError(f"{where}: {describe_validation_error(exc)}") from None
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(
            f"{where}: assistant_from_main needs R (3 x 3 rotation) and t_mm (3 values)"
        ) from None
