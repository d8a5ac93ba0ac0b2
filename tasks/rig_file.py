"""What a rig calibration file (`calibrate.rig_file`) must declare before its numbers are used.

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

from ivmp_core.calibration.binocular import PIXEL_CONVENTION
from ivmp_core.calibration.rig_quality import COVARIANCE_PARAMETERS
from ivmp_core.errors import InputError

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
