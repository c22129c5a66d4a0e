"""The block-wise helpers of cubeseg.pointcloud.arrays against their whole-array numpy forms."""

from __future__ import annotations

import numpy as np
import pytest

from cubeseg.pointcloud.arrays import finite_rows, grouped, in_threads, positions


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


@pytest.mark.parametrize("dtype", [np.int32, np.int64])
def test_grouped_with_int32_keys_and_either_item_type(dtype) -> None:
    rng = np.random.default_rng(2)
    keys = rng.integers(0, 1000, 50_000).astype(np.int32)
    items = np.arange(keys.size, dtype=np.int64)

    def blocks():
        for s in range(0, keys.size, 4096):
            yield items[s : s + 4096], keys[s : s + 4096]

    order, _ = grouped(blocks, 1000, dtype)
    assert order.dtype == dtype
    assert np.array_equal(order, np.argsort(keys, kind="stable"))


def test_grouped_refuses_a_key_out_of_range_and_blocks_that_change() -> None:
    with pytest.raises(ValueError, match="outside 0 .. 9"):
        grouped(lambda: [(np.arange(3), np.array([0, 10, 2]))], 10, np.int32)
    with pytest.raises(ValueError, match="outside 0 .. 9"):
        grouped(lambda: [(np.arange(3), np.array([0, -1, 2]))], 10, np.int32)
    calls = []

    def changing():
        calls.append(1)
        keys = np.array([1, 1, 2]) if len(calls) == 1 else np.array([1, 1, 1])
        return [(np.arange(3), keys)]

    with pytest.raises(ValueError, match="other keys the second time"):
        grouped(changing, 10, np.int64)
    calls.clear()

    def fewer():
        calls.append(1)
        return [
            (
                np.arange(3 if len(calls) == 1 else 2),
                np.array([1, 1, 2][: 3 if len(calls) == 1 else 2]),
            )
        ]

    with pytest.raises(ValueError, match="fewer items"):
        grouped(fewer, 10, np.int64)


def test_positions_and_finite_rows_match_numpy() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(3_000_000, 3))
    xyz[rng.integers(0, xyz.shape[0], 1000), rng.integers(0, 3, 1000)] = np.nan
    finite = finite_rows(xyz)
    assert np.array_equal(finite, np.isfinite(xyz).all(axis=1))
    assert np.array_equal(positions(finite), np.flatnonzero(finite))
    assert positions(finite).dtype == np.int32


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_in_threads_yields_in_order_and_bounds_what_runs_ahead(threads):
    import threading
    import time

    lock = threading.Lock()
    state = {"running": 0, "most": 0, "taken": 0, "ahead": 0}

    def fn(i):
        with lock:
            state["running"] += 1
            state["most"] = max(state["most"], state["running"])
            state["ahead"] = max(state["ahead"], i - state["taken"])
        time.sleep(0.002 * (i % 3))  # out of step, so order is not by finishing time
        with lock:
            state["running"] -= 1
        return i * i

    out = []
    for r in in_threads(fn, range(40), threads):
        out.append(r)
        state["taken"] += 1
    assert out == [i * i for i in range(40)]
    assert state["most"] <= max(threads, 1)
    assert state["ahead"] <= max(threads, 1)


def test_in_threads_raises_at_the_failing_item():
    def fn(i):
        if i == 5:
            raise ValueError("block 5 is bad")
        return i

    seen = []
    with pytest.raises(ValueError, match="block 5"):
        for r in in_threads(fn, range(20), 2):
            seen.append(r)
    assert seen == [0, 1, 2, 3, 4]
