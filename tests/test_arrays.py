"""The block-wise helpers of cubeseg.pointcloud.arrays against their whole-array numpy forms."""

from __future__ import annotations

import numpy as np

from cubeseg.pointcloud.arrays import finite_rows, grouped, positions


def test_grouped_is_a_stable_sort_by_key_over_blocks() -> None:
    rng = np.random.default_rng(0)
    keys = rng.integers(0, 50, 10_000)
    items = rng.permutation(keys.size)

    def blocks():
        for s in range(0, keys.size, 777):
            yield items[s : s + 777], keys[s : s + 777]

    order, start = grouped(blocks, 60, np.int32)
    assert order.dtype == np.int32
    assert np.array_equal(order, items[np.argsort(keys, kind="stable")])
    assert np.array_equal(start, np.r_[0, np.cumsum(np.bincount(keys, minlength=60))])


def test_positions_and_finite_rows_match_numpy() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(3_000_000, 3))
    xyz[rng.integers(0, xyz.shape[0], 1000), rng.integers(0, 3, 1000)] = np.nan
    finite = finite_rows(xyz)
    assert np.array_equal(finite, np.isfinite(xyz).all(axis=1))
    assert np.array_equal(positions(finite), np.flatnonzero(finite))
    assert positions(finite).dtype == np.int32
