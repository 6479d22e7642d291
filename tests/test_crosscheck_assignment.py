"""The core's rectangular assignment solver against ``scipy.optimize.linear_sum_assignment``.

scipy refuses a gated matrix (``inf`` entries) that has no full matching on its finite entries
("cost matrix is infeasible"), while the core assigns as many allowed pairs as possible at minimum
cost. For gated matrices the reference is therefore scipy on the matrix with ``inf`` replaced by a
penalty larger than any sum of finite costs, minus the penalty pairs it then uses: in a complete
bipartite graph every matching extends to a full one with penalty pairs, so minimising
``P * (#penalty pairs) + cost`` maximises the number of allowed pairs first and then minimises
their cost. Integer costs keep that sum exact. Small cases are also checked by brute force.
"""

import itertools

import numpy as np
import pytest

linear_sum_assignment = pytest.importorskip("scipy.optimize").linear_sum_assignment
_core = pytest.importorskip("farnav._core", reason="the Rust extension is not built")

import farnav  # noqa: E402


def _check_matching(cost, rows, cols):
    """The pairs form a matching on allowed entries; returns (n_pairs, total cost)."""
    assert rows.dtype.kind == "i" and cols.dtype.kind == "i"
    assert len(rows) == len(cols)
    assert len(set(rows.tolist())) == len(rows), "a row is assigned twice"
    assert len(set(cols.tolist())) == len(cols), "a column is assigned twice"
    assert np.all(np.diff(rows) > 0), "pairs are sorted by row"
    vals = cost[rows, cols]
    assert np.all(np.isfinite(vals)), "a gated (inf) pair was assigned"
    return len(rows), float(vals.sum())


def _penalised_reference(cost):
    finite = np.isfinite(cost)
    penalty = 1.0 + 2.0 * np.abs(cost[finite]).sum() if finite.any() else 1.0
    r, c = linear_sum_assignment(np.where(finite, cost, penalty))
    keep = finite[r, c]
    return int(keep.sum()), float(cost[r[keep], c[keep]].sum())


def _brute_force(cost):
    """Most allowed pairs, then least cost, by enumeration (small matrices only)."""
    n, m = cost.shape
    best = (0, 0.0)
    for k in range(min(n, m), 0, -1):
        found = None
        for rs in itertools.combinations(range(n), k):
            for cs in itertools.permutations(range(m), k):
                v = cost[list(rs), list(cs)]
                if np.all(np.isfinite(v)):
                    s = float(v.sum())
                    if found is None or s < found:
                        found = s
        if found is not None:
            return k, found
    return best


@pytest.mark.parametrize("shape", [(1, 1), (5, 5), (7, 12), (12, 7), (40, 40), (30, 55), (55, 30)])
def test_solve_assignment_matches_scipy_on_dense_matrices(shape):
    rng = np.random.default_rng(sum(shape))
    for trial in range(10):
        cost = rng.uniform(-2.0, 10.0, shape)
        rows, cols = _core.solve_assignment(cost)
        n_pairs, total = _check_matching(cost, rows, cols)
        r_ref, c_ref = linear_sum_assignment(cost)
        assert n_pairs == len(r_ref) == min(shape)
        assert total == pytest.approx(cost[r_ref, c_ref].sum(), rel=1e-12, abs=1e-12), f"trial {trial}"


@pytest.mark.parametrize("shape", [(6, 6), (8, 15), (15, 8), (40, 40), (25, 60), (60, 25)])
@pytest.mark.parametrize("gate_fraction", [0.3, 0.7, 0.95])
def test_solve_assignment_matches_penalised_scipy_on_gated_matrices(shape, gate_fraction):
    rng = np.random.default_rng(int(1000 * gate_fraction) + shape[0] * 7 + shape[1])
    for trial in range(8):
        cost = rng.integers(0, 100, shape).astype(float)
        cost[rng.random(shape) < gate_fraction] = np.inf
        rows, cols = _core.solve_assignment(cost)
        got = _check_matching(cost, rows, cols)
        assert got == _penalised_reference(cost), f"trial {trial}"


def test_solve_assignment_matches_brute_force_on_small_gated_matrices():
    rng = np.random.default_rng(11)
    for trial in range(150):
        shape = (int(rng.integers(1, 5)), int(rng.integers(1, 6)))
        cost = rng.uniform(0.0, 5.0, shape)
        cost[rng.random(shape) < rng.uniform(0.0, 0.8)] = np.inf
        rows, cols = _core.solve_assignment(cost)
        n_pairs, total = _check_matching(cost, rows, cols)
        k, best = _brute_force(cost)
        assert n_pairs == k, f"trial {trial}: {cost}"
        assert total == pytest.approx(best, abs=1e-9), f"trial {trial}: {cost}"


def test_gating_keeps_more_pairs_than_a_cheap_greedy_choice():
    # Row 0's cheapest column is the only one row 1 may take: a maximum matching moves row 0.
    cost = np.array([[1.0, 5.0], [2.0, np.inf]])
    rows, cols = _core.solve_assignment(cost)
    assert rows.tolist() == [0, 1] and cols.tolist() == [1, 0]


def test_solve_assignment_edge_cases():
    rows, cols = _core.solve_assignment(np.full((3, 4), np.inf))
    assert len(rows) == 0 and len(cols) == 0
    rows, cols = _core.solve_assignment(np.zeros((0, 5)))
    assert len(rows) == 0 and len(cols) == 0
    with pytest.raises(farnav.CoreError):
        _core.solve_assignment(np.array([[1.0, np.nan], [0.0, 2.0]]))
    with pytest.raises(farnav.CoreError):
        _core.solve_assignment(np.array([[1.0, -np.inf]]))
    with pytest.raises(farnav.InputError, match="cost"):
        _core.solve_assignment(np.zeros(3))
