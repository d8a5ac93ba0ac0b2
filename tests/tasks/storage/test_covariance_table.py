"""points3d_covariance long table: round trip, reordering, subsets, and what is rejected."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from ivmp_core.errors import InputError
from ivmp_core.photogrammetry.factored_covariance import FactoredCovariance
from tasks.storage.covariance_table import (
    covariance_from_table,
    covariance_to_table,
    factored_from_table,
    factored_to_table,
)
from tasks.storage.schemas import POINTS3D_COVARIANCE, POINTS3D_COVARIANCE_FACTOR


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


def _factored(seed: int = 0) -> FactoredCovariance:
    """A small factored covariance with every part populated (5 network points, 3 outputs)."""
    rng = np.random.default_rng(seed)
    p, m = 5, 4
    fac = np.tril(rng.normal(size=(p, 3, 3))) * 1e-3
    coupling = sp.random(3 * p, m, density=0.5, random_state=seed, format="csr") * 1e-3
    cam = np.tril(rng.normal(size=(m, m))) + 3 * np.eye(m)
    fc = FactoredCovariance(
        fac,
        coupling,
        cam,
        rng.normal(size=(3 * p, 2)) * 1e-3,
        np.zeros((3 * p, 0)),
        np.zeros((3 * p, 0)),
        np.zeros((3 * p, 0)),
        np.arange(p),
    )
    fc = fc.transformed(rng.normal(size=(3 * p, 2)) * 0.1, rng.normal(size=(3 * p, 2)) * 0.1)
    return fc.with_post(rng.normal(size=(3 * p, 1)) * 1e-3).selected([3, 0, 4])


def test_factored_round_trip_subset_and_reorder() -> None:
    fc = _factored()
    ids = ["7", "u1", "12"]
    table = factored_to_table(ids, fc)
    POINTS3D_COVARIANCE_FACTOR.check(POINTS3D_COVARIANCE_FACTOR.to_arrow(table))
    back = factored_from_table(table, ids)
    np.testing.assert_allclose(back.dense(), fc.dense(), rtol=1e-12, atol=0)
    sub = factored_from_table(table, ["12", "7"]).dense()
    full = fc.dense()
    rows = np.r_[6:9, 0:3]
    np.testing.assert_allclose(sub, full[np.ix_(rows, rows)], rtol=1e-12, atol=0)
    # The marginal blocks are the dense matrix's diagonal blocks.
    blocks = fc.blocks()
    for k in range(3):
        np.testing.assert_allclose(blocks[k], full[3 * k : 3 * k + 3, 3 * k : 3 * k + 3])


def test_factored_table_refuses_missing_targets_and_bad_entries() -> None:
    table = factored_to_table(["7", "u1", "12"], _factored())
    with pytest.raises(InputError, match="no covariance for 1 requested"):
        factored_from_table(table, ["7", "99"])
    bad = table.copy()
    bad.loc[bad["part"] == "coupling", "value"] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        factored_from_table(bad, ["7"])
    with pytest.raises(InputError, match="no shape"):
        factored_from_table(table[table["part"] != "shape"], ["7"])
