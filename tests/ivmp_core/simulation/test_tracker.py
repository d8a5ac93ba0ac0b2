"""Tracker-like reference: the stated uncertainty model and seeded noise of that size."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.errors import InputError
from ivmp_core.simulation.tracker import TrackerModel, tracker_reference


def test_sigma_follows_15um_plus_6um_per_m_at_k2_and_noise_has_that_size() -> None:
    rng = np.random.default_rng(0)
    n = 4000
    # Points on a sphere of 4 m radius around the station: range 4 m for all.
    d = rng.normal(size=(n, 3))
    d[:, 1] = -np.abs(d[:, 1]) - 5.0  # all on one side, towards -y
    d /= np.linalg.norm(d, axis=1)[:, None]
    station = np.array([0.0, 0.0, 0.0])
    truth = station + 4000.0 * d
    normal = -truth.mean(axis=0) / np.linalg.norm(truth.mean(axis=0))
    standoff = float(np.linalg.norm(truth.mean(axis=0)))
    model = TrackerModel(standoff_mm=standoff, seed=3)
    ref = tracker_reference([f"u{i}" for i in range(n)], truth, normal, model)
    expected = (15.0 + 6.0 * 4.0) / 2.0 / 1000.0  # k = 2 -> 1 sigma, mm
    np.testing.assert_allclose(ref["sx_mm"], expected, rtol=1e-6)
    err = ref[["x_mm", "y_mm", "z_mm"]].to_numpy() - truth
    assert err.std(axis=0) == pytest.approx([expected] * 3, rel=0.05)
    again = tracker_reference([f"u{i}" for i in range(n)], truth, normal, model)
    assert again.equals(ref)
    with pytest.raises(InputError, match="3 IDs"):
        tracker_reference(["1", "2", "3"], truth, normal, model)
