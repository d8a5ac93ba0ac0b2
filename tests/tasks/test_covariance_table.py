"""points3d_covariance long table: round trip, reordering, subsets, and what is rejected."""

from __future__ import annotations

import numpy as np
import pytest

from ivmp_core.errors import InputError
from tasks.covariance_table import covariance_from_table, covariance_to_table
from tasks.schemas import POINTS3D_COVARIANCE


def _random_cov(n_targets: int, seed: int = 0) -> np.ndarray:
    a = np.random.default_rng(seed).normal(size=(3 * n_targets, 3 * n_targets))
    return a @ a.T * 1e-4


def test_round_trip_is_exact_and_schema_valid() -> None:
    ids = ["17", "u0001", "3", "u0002"]
    cov = _random_cov(len(ids))
    table = covariance_to_table(ids, cov)
    assert len(table) == 12 * 13 // 2
    POINTS3D_COVARIANCE.check(POINTS3D_COVARIANCE.to_arrow(table))
    back = covariance_from_table(table, ids)
    np.testing.assert_array_equal(back, cov)
    row = table[(table.target_id_a == "3") & (table.axis_a == "y")]
    row = row[(row.target_id_b == "u0002") & (row.axis_b == "z")]
    assert row.cov_mm2.item() == cov[3 * 2 + 1, 3 * 3 + 2]


def test_reordered_and_subset_reads_place_entries_by_name() -> None:
    ids = ["a", "b", "c"]
    cov = _random_cov(3, seed=1)
    table = covariance_to_table(ids, cov)
    order = [2, 0]
    got = covariance_from_table(table, ["c", "a"])
    idx = np.concatenate([[3 * k, 3 * k + 1, 3 * k + 2] for k in order])
    np.testing.assert_array_equal(got, cov[np.ix_(idx, idx)])


def test_missing_duplicate_and_bad_shape_are_input_errors() -> None:
    ids = ["a", "b"]
    table = covariance_to_table(ids, _random_cov(2))
    with pytest.raises(InputError, match="missing"):
        covariance_from_table(table.iloc[1:], ids)
    with pytest.raises(InputError, match="twice"):
        covariance_from_table(table.iloc[[0, *range(len(table))]], ids)
    with pytest.raises(InputError, match="missing"):
        covariance_from_table(table, ["a", "b", "zz"])
    with pytest.raises(InputError, match="expected"):
        covariance_to_table(ids, np.eye(5))
