"""Predicted peak memory of processing a network, from its size, before anything is started.

The photogrammetry's memory grows with the number of observations (the Jacobian, its consider
columns, the normal-equation blocks, pycolmap's model) and the covariance's with the points
(`factored_covariance`: O(N)); the Monte Carlo's with the points times its block of draws. The
model is linear in the targets, with the observations per target the planner's networks have,
and its constants are measured by bench/scale.py (peak RSS of the whole chain, observation level,
191 / 1,000 / 5,000 targets on the 20 m x 4 m reflector) with a margin: a prediction, not a bound.
"""

from __future__ import annotations

from ivmp_core.errors import InputError

# Observations (target x image) per target on the planner's networks: bench/scale.py measured
# 33.0, 33.5 and 34.0 at 191, 1,000 and 5,000 targets on the 20 m x 4 m reflector.
RAYS_PER_TARGET = 34.0
# Peak RSS measured by bench/scale.py: 321, 444, 1,082 MB at 6,414, 33,631, 169,917 observations,
# i.e. ~290 MB for the process with its libraries and 4.6-4.8 kB per observation. The constants
# keep a margin over that line (predicted 1,396 MB at 5,000 targets, measured 1,082 MB).
BASE_MB = 400.0
KB_PER_OBSERVATION = 6.0
# The previous dense path's peak: the bordered (3P + m)^2 matrix, its inverse, the check.
DENSE_COPIES = 3


def predicted_peak_mb(n_targets: int) -> float:
    """Predicted peak resident memory of reconstruct + adjust + covariance + flatness, MB."""
    return BASE_MB + KB_PER_OBSERVATION * RAYS_PER_TARGET * n_targets / 1024.0


def dense_covariance_mb(n_targets: int, n_camera_unknowns: int) -> float:
    """What the dense covariance path would have needed, MB (for the message and the bench)."""
    m = 3 * n_targets + n_camera_unknowns
    return DENSE_COPIES * 8.0 * m * m / 1e6


def check_network_memory(n_targets: int, limit_mb: float, what: str) -> None:
    """InputError (one line, with the predicted size) when ``what`` will not fit ``limit_mb``."""
    need = predicted_peak_mb(n_targets)
    if need > limit_mb:
        raise InputError(
            f"{what}: {n_targets} targets need about {need:,.0f} MB (predicted: "
            f"{BASE_MB:.0f} MB + {KB_PER_OBSERVATION:g} kB x ~{RAYS_PER_TARGET:g} observations per "
            f"target), above the memory limit of {limit_mb:,.0f} MB (memory_limit_mb); use "
            "fewer targets or a larger limit"
        )
