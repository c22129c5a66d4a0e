"""Hidden points' labels from their nearest directly labelled neighbours, slab by slab
(cubeseg.projection.neighbours._borrow) against a test of every taker against every donor."""

from __future__ import annotations

import numpy as np
import pytest

import cubeseg.projection.neighbours as rp


def _brute(xyz, donors, takers, prob, k):
    """The mean over the k nearest donors and every donor tied with the k-th (float64)."""
    out = np.empty(takers.size)
    for i, t in enumerate(takers):
        d = np.sqrt(((xyz[donors] - xyz[t]) ** 2).sum(axis=1))
        dk = np.sort(d)[k - 1]
        out[i] = prob[d <= dk].astype(np.float64).mean()
    return out.astype(np.float32)


@pytest.mark.parametrize("slab", [37, 500, 10**9])
@pytest.mark.parametrize("grid", [False, True])
def test_slabs_give_the_answer_of_all_donors_at_once(monkeypatch, slab, grid):
    # integer coordinates on a grid give many exact ties at the k-th distance; slabs of 37
    # donors are narrower than the first margin and than most takers' k-th distance
    rng = np.random.default_rng(4)
    if grid:
        xyz = rng.integers(0, 12, (3000, 3)).astype(np.float64)
    else:
        xyz = np.r_[rng.normal(0, 3, (2500, 3)), rng.normal(40, 0.5, (500, 3))]
    perm = rng.permutation(xyz.shape[0])
    donors, takers = np.sort(perm[:2000]), np.sort(perm[2000:2400])
    prob = rng.random(xyz.shape[0]).astype(np.float32)
    is_donor = np.zeros(xyz.shape[0], dtype=bool)
    is_donor[donors] = True
    monkeypatch.setattr(rp, "_SLAB_DONORS", slab)
    monkeypatch.setattr(rp, "_QUERY_BLOCK", 256)  # blocks of points and of queries
    got, n_tied = rp._borrow(xyz, is_donor, takers, prob, 8)
    np.testing.assert_array_equal(got, _brute(xyz, donors, takers, prob[donors], 8))
    assert (n_tied > 50) if grid else (n_tied == 0)


def test_fewer_donors_than_neighbours_take_them_all(monkeypatch):
    monkeypatch.setattr(rp, "_SLAB_DONORS", 1)
    xyz = np.array([[0.0, 0, 0], [5.0, 0, 0], [100.0, 0, 0], [2.0, 1, 0]])
    prob = np.array([0.2, 0.6, 1.0, np.nan], np.float32)
    got, _ = rp._borrow(xyz, np.array([True, True, True, False]), np.array([3]), prob, 8)
    np.testing.assert_allclose(got, [0.6], rtol=1e-6)
