"""cubeseg.memory: freed pages given back, or kept for reuse within keep_freed (glibc)."""

from __future__ import annotations

import numpy as np
import pytest

from cubeseg import memory

glibc = pytest.mark.skipif(memory.heap_free() is None, reason="needs glibc >= 2.33")

MB = 1 << 20


def _rss() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmRSS:"))


def _free_a_big_array() -> None:
    a = np.ones(200 * MB // 8)  # 200 MB, above glibc's mmap threshold (32 MB at most)
    del a


@glibc
def test_outside_keep_freed_a_big_array_is_mapped_on_its_own_and_given_back():
    memory.trim()
    before = memory.heap_free()
    _free_a_big_array()
    assert memory.heap_free() - before < 50 * MB


@glibc
def test_keep_freed_keeps_what_an_array_freed_and_trim_leaves_it_under_the_budget():
    memory.trim()
    before = memory.heap_free()
    with memory.keep_freed(1 << 30):
        _free_a_big_array()
        kept = memory.heap_free()
        assert kept >= 190 * MB  # from the heap, and still there for the next array
        memory.trim()
        assert memory.heap_free() >= 190 * MB  # under the budget: left alone
        _free_a_big_array()  # reuses those pages
        assert memory.heap_free() < kept + 50 * MB
    assert memory.heap_free() < before + 50 * MB  # given back on leaving


@glibc
def test_trim_gives_back_what_exceeds_the_budget():
    memory.trim()
    with memory.keep_freed(300 * MB):
        before = _rss()
        a, b = np.ones(200 * MB // 8), np.ones(200 * MB // 8)
        c = np.ones(MB)  # 8 MB more, perhaps above them (then they are not the heap's top)
        del a, b
        memory.trim()  # 400 MB free: more than the budget, so their pages go back
        assert _rss() - before < 300 * MB
        del c


@glibc
def test_keep_freed_as_a_decorator_and_nested_restores_the_defaults():
    @memory.keep_freed(1 << 30)
    def job() -> int:
        with memory.keep_freed(1 << 20):  # the outer budget stays
            assert memory._keep == 1 << 30
            _free_a_big_array()
            return memory.heap_free()

    assert job() >= 190 * MB
    assert memory._keep == 0
    memory.trim()
    before = memory.heap_free()
    _free_a_big_array()
    assert memory.heap_free() - before < 50 * MB  # mapped on its own again


def test_keep_freed_with_no_budget_changes_nothing():
    with memory.keep_freed(0):
        assert memory._keep == 0


def test_job_environment_turns_numpy_huge_pages_off_in_a_fresh_process():
    """The variables the workflow gives its jobs have the effect it names: a fresh Python
    with them sees numpy asking no transparent huge pages (and one without, numpy's default,
    on Linux)."""
    import os
    import subprocess
    import sys

    probe = "from numpy._core import multiarray as m; print(m._get_madvise_hugepage())"
    env = {k: v for k, v in os.environ.items() if k not in memory.JOB_ENVIRONMENT}
    run = [sys.executable, "-c", probe]
    job = subprocess.run(run, env={**env, **memory.JOB_ENVIRONMENT}, capture_output=True)
    assert job.stdout.decode().strip() == "False", job.stderr.decode()
    if sys.platform.startswith("linux"):
        default = subprocess.run(run, env=env, capture_output=True, check=True)
        assert default.stdout.decode().strip() == "True"
