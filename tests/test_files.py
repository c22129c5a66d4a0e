"""cubeseg.io.files: complete outputs or none, no litter from killed runs, malloc set-up."""

from __future__ import annotations

import sys

import pytest

from cubeseg.io.files import atomic_output
from cubeseg.memory import keep_freed_memory


def test_output_appears_only_when_complete(tmp_path):
    out = tmp_path / "a.parquet"
    with atomic_output(out) as tmp:
        tmp.write_text("data")
        assert not out.exists()
    assert out.read_text() == "data"
    assert [p.name for p in tmp_path.iterdir()] == ["a.parquet"]


def test_failure_leaves_nothing(tmp_path):
    out = tmp_path / "a.zarr"
    with pytest.raises(RuntimeError), atomic_output(out, directory=True) as tmp:
        (tmp / "zarr.json").write_text("{}")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_leftovers_of_a_killed_run_are_removed_and_nothing_else(tmp_path):
    # what a SIGKILLed writer leaves: its hidden temporary sibling, possibly large
    stale = tmp_path / ".plot1.parquet.k3j2x9ab.tmp"
    stale.mkdir()
    (stale / "plot1.parquet").write_bytes(b"\0" * 1000)
    keep = [
        tmp_path / ".plot1.parquet.notes",  # a user's file
        tmp_path / ".plot10.parquet.abcdefgh.tmp",  # another output's temporary folder
    ]
    keep[0].write_text("user file")
    keep[1].mkdir()
    with atomic_output(tmp_path / "plot1.parquet") as tmp:
        tmp.write_text("new")
    assert not stale.exists()
    assert all(p.exists() for p in keep)
    assert (tmp_path / "plot1.parquet").read_text() == "new"


def test_a_sibling_outputs_live_temporary_folder_is_not_touched(tmp_path):
    """write_faces holds results/faces/plot1.zarr's temporary folder open while it starts
    the one of results/faces/plot1 (the previews): the second must not remove the first."""
    with atomic_output(tmp_path / "plot1.zarr", directory=True) as store:
        (store / "zarr.json").write_text("{}")
        with atomic_output(tmp_path / "plot1", directory=True) as previews:
            (previews / "overview.png").write_bytes(b"png")
        assert (store / "zarr.json").exists()
    assert (tmp_path / "plot1.zarr" / "zarr.json").exists()
    assert (tmp_path / "plot1" / "overview.png").exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_keep_freed_memory_applies_on_glibc():
    import platform

    applied = keep_freed_memory()
    assert applied == (platform.libc_ver()[0] == "glibc")
