"""Faults: every writing stage on a full disk (or past a file-size limit) fails at once, clearly.

Each stage runs in a child process with its output on a small tmpfs that cannot hold it (a
full disk: ENOSPC) or under ``RLIMIT_FSIZE`` (a write past the limit: EFBIG; no root
needed), so that a hang fails the test (the child's timeout) instead of hanging the suite.
The child reports the error it got; the test checks that it is an ``OSError`` naming the
output, that a full disk says so and where, and that nothing is left at the output path.
The inputs are a real chain built once: a small synthetic scan, its spherical Parquet,
faces store, ground Parquet, a tiny trained U-Net, its predictions and labelled LAZ.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import laspy
import numpy as np
import pytest

TESTS = Path(__file__).resolve().parent
PAGE = 4096
#: Seconds a stage may take in its child before it counts as hung (they take 2-10 s).
HANG_S = 120


# ------------------------------------------------------------------------------ the inputs


def _settings_train() -> dict[str, Any]:
    return {
        "encoder": "resnet18",
        "decoder_channels": [16, 8, 8, 4, 4],
        "train_size": 64,
        "epochs": 1,
        "batch_size": 4,
        "val_fraction": 0.0,
        "seed": 0,
    }


def run_stage(stage: str, inputs: dict[str, str], out: str) -> dict[str, Any]:
    """Run one writing stage of the library on ``inputs``, writing ``out``; its summary."""
    if stage == "spherical":
        from cubeseg.projection.spherical import write_spherical

        return write_spherical(inputs["scan"], out, scan_name="scan")
    if stage == "cubemap":
        from cubeseg.projection.cubemap import write_faces

        return write_faces(inputs["spherical"], out, face_size=64, faces=["px", "py", "nx", "ny"])
    if stage == "cubemap_previews":
        from cubeseg.projection.cubemap import write_faces

        side = Path(inputs["side"]) / f"faces-{uuid.uuid4().hex}.zarr"  # store on a good disk
        return write_faces(inputs["spherical"], side, preview_dir=out, face_size=64)
    if stage == "ground":
        from cubeseg.pointcloud.ground import write_ground

        return write_ground(inputs["spherical"], out)
    if stage == "train":
        from cubeseg.segmentation.train import TrainSettings, train_model

        return train_model(inputs["dataset"], out, TrainSettings(**_settings_train()))
    if stage == "infer":
        from cubeseg.segmentation.infer import predict_faces

        return predict_faces(inputs["model"], inputs["faces"], out)
    if stage == "reproject":
        from cubeseg.projection.reproject import label_scan

        return label_scan(
            inputs["spherical"], inputs["faces"], inputs["predictions"], inputs["scan"], out,
            ground_parquet=inputs["ground"],
        )  # fmt: skip
    if stage in ("inventory_csv", "inventory_gpkg"):
        from cubeseg.inventory.inventory import write_inventory

        side = Path(inputs["side"]) / f"inv-{uuid.uuid4().hex}"
        csv, gpkg = (out, side.with_suffix(".gpkg"))
        if stage == "inventory_gpkg":
            csv, gpkg = side.with_suffix(".csv"), out
        return write_inventory(inputs["labeled"], inputs["ground"], inputs["spherical"], csv, gpkg)
    raise ValueError(stage)


def _build_inputs(d: Path) -> dict[str, str]:
    """The real chain every fault case reads from (about 20 s on one core)."""
    from segmentation_helpers import write_photo_set

    from cubeseg.io.lasout import write_labeled_las
    from cubeseg.io.stores import read_ground
    from cubeseg.segmentation.dataset import build_dataset
    from cubeseg.synthetic.scanner import write_synthetic_scan

    scan = d / "scan.laz"
    write_synthetic_scan(
        scan, seed=5, angular_step_deg=0.5, plot_radius_m=12.0, max_range_m=16.0,
        camera_shots=0, vertical_fov_deg=[-40, 20],
    )  # fmt: skip
    p: dict[str, str] = {"scan": str(scan), "side": str(d / "side")}
    for stage, name in (
        ("spherical", "scan.parquet"),
        ("cubemap", "scan.zarr"),
        ("ground", "scan.ground.parquet"),
    ):
        run_stage(stage, p, str(d / name))
        p["faces" if stage == "cubemap" else stage] = str(d / name)
    build_dataset(write_photo_set(d / "photos", n=4, seed=2), d / "dset")
    p["dataset"] = str(d / "dset")
    run_stage("train", p, str(d / "dset.pt"))
    p["model"] = str(d / "dset.pt")
    run_stage("infer", p, str(d / "pred.zarr"))
    p["predictions"] = str(d / "pred.zarr")
    # the inventory's input: the true stems as instances, so that it has rows to write
    pts = laspy.read(scan)
    n = len(pts)
    ground, _ = read_ground(p["ground"], n)
    stem = (np.asarray(pts["gt_label"]) == 1) & ~ground
    inst = np.where(stem, np.asarray(pts["tree_id"]), 0).astype(np.uint32)
    write_labeled_las(
        scan, d / "lab.laz",
        {"stem_prob": np.where(stem, 0.9, 0.1).astype(np.float32),
         "stem_label": stem.astype(np.uint8), "n_views": np.ones(n, np.uint8),
         "stem_instance": inst},
    )  # fmt: skip
    p["labeled"] = str(d / "lab.laz")
    return p


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("faults")
    (d / "side").mkdir()
    return _build_inputs(d)


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return path.stat().st_size


# ------------------------------------------------------------------------------ the child


_CHILD = textwrap.dedent(
    """
    import json, resource, signal, sys
    sys.path.insert(0, {tests!r})
    stage, inputs, out, fsize = json.loads(sys.argv[1])
    if fsize is not None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit: EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, resource.RLIM_INFINITY))
    import test_faults
    try:
        test_faults.run_stage(stage, inputs, out)
        print(json.dumps({{"ok": True}}))
    except BaseException as exc:
        print(json.dumps({{"ok": False, "type": type(exc).__name__,
                           "oserror": isinstance(exc, OSError),
                           "errno": getattr(exc, "errno", None), "message": str(exc)}}))
    """
)


def run_child(stage: str, inputs: dict[str, str], out: Path, fsize: int | None = None) -> dict:
    """Run ``stage`` in a child process; its report. A child still running after HANG_S fails."""
    code = _CHILD.format(tests=str(TESTS))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    try:
        done = subprocess.run(
            [sys.executable, "-c", code, json.dumps([stage, inputs, str(out), fsize])],
            capture_output=True, text=True, timeout=HANG_S, env=env,
        )  # fmt: skip
    except subprocess.TimeoutExpired:
        pytest.fail(f"{stage}: still running {HANG_S} s after a write error (a hang)")
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"{stage}: the child died (rc {done.returncode}): {done.stderr[-3000:]}"
    return json.loads(lines[-1])


# ------------------------------------------------------------------------------ the disks


def _mount_tmpfs(where: Path, size: int) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    if shutil.which("mount") is None:
        return False
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
        capture_output=True,
    )
    return done.returncode == 0


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Any]:
    """``small_disk(pages)``: a tmpfs with that many 4 kB pages free (skips without root)."""
    mounted: list[Path] = []

    def make(free_pages: int) -> Path:
        where = tmp_path / f"disk{len(mounted)}"
        size = (free_pages + 16) * PAGE
        if not _mount_tmpfs(where, size):
            pytest.skip("cannot mount a tmpfs here (needs root); the EFBIG cases still run")
        mounted.append(where)
        fd = os.open(where / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            os.posix_fallocate(fd, 0, 16 * PAGE)
        finally:
            os.close(fd)
        assert shutil.disk_usage(where).free <= free_pages * PAGE
        return where

    yield make
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], check=False)


#: stage -> the output the fault case writes (name only; it lands on the small disk)
STAGES = {
    "spherical": "scan.parquet",
    "cubemap": "scan.zarr",
    "cubemap_previews": "previews",
    "ground": "scan.ground.parquet",
    "train": "dset.pt",
    "infer": "pred.zarr",
    "reproject": "labeled.laz",
    "inventory_csv": "inv.csv",
    "inventory_gpkg": "inv.gpkg",
}


@pytest.fixture(scope="module")
def reference(chain: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> Any:
    """``reference(stage)``: (pages of 4 kB, largest file in bytes) of its output, written once."""
    root = tmp_path_factory.mktemp("reference")
    sizes: dict[str, tuple[int, int]] = {}

    def get(stage: str) -> tuple[int, int]:
        if stage not in sizes:
            if stage in _CHAIN_OUTPUT:  # written already by the chain
                out = Path(chain[_CHAIN_OUTPUT[stage]])
            else:
                out = root / STAGES[stage]
                report = run_child(stage, chain, out)
                assert report["ok"], report
            files = (
                [f.stat().st_size for f in out.rglob("*") if f.is_file()] if out.is_dir() else []
            )
            files = files or [out.stat().st_size]
            sizes[stage] = (sum(-(-n // PAGE) for n in files), max(files))
        return sizes[stage]

    return get


#: stage -> the chain's input that is that stage's output
_CHAIN_OUTPUT = {
    "spherical": "spherical",
    "cubemap": "faces",
    "ground": "ground",
    "train": "model",
    "infer": "predictions",
}


def _assert_nothing_left(out: Path) -> None:
    assert not out.exists(), f"{out} was left behind"
    left = [p.name for p in out.parent.glob(f".{out.name}.*")]
    assert not left, f"temporary outputs left beside {out}: {left}"


@pytest.mark.parametrize("stage", list(STAGES))
def test_full_disk_fails_at_once_and_says_so(
    stage: str, chain: dict[str, str], reference: Any, small_disk: Any
) -> None:
    # a disk with room for half the output: the write fails part-way (for the spherical
    # Parquet of this scan, in its one final row group: the case that used to hang)
    pages, _ = reference(stage)
    disk = small_disk(pages // 2)
    out = disk / "results" / STAGES[stage]
    report = run_child(stage, chain, out)
    assert not report["ok"], f"{stage} wrote {pages} pages onto a disk with {pages // 2} free"
    assert report["oserror"] and report["type"] == "OutputWriteError", report
    assert report["errno"] == errno.ENOSPC, report
    msg = report["message"]
    assert msg.startswith(f"{out}: cannot be written: the disk is full"), msg
    assert f"mounted at {disk}" in msg and "nothing was left" in msg, msg
    _assert_nothing_left(out)


@pytest.mark.parametrize("stage", list(STAGES))
def test_write_past_file_size_limit_fails_at_once(
    stage: str, chain: dict[str, str], reference: Any, tmp_path: Path
) -> None:
    # RLIMIT_FSIZE at half the output's largest file makes a write past it fail with EFBIG,
    # as an I/O error would, on any machine (no root needed)
    _, largest = reference(stage)
    out = tmp_path / "results" / STAGES[stage]
    report = run_child(stage, chain, out, fsize=largest // 2)
    assert not report["ok"], stage
    assert report["oserror"] and report["type"] == "OutputWriteError", report
    assert report["errno"] in (errno.EFBIG, errno.EIO), report
    msg = report["message"]
    assert msg.startswith(f"{out}: cannot be written ("), msg
    assert "File too large" in msg or "disk I/O error" in msg, msg
    _assert_nothing_left(out)


# ------------------------------------------------------------------ params in another key order

_KEY_ORDER_CONFIG = {
    "scans": {"tiny": {"synthetic": {"seed": 7, "angular_step_deg": 2.0, "plot_radius_m": 8.0}}},
    "photos": {"p": {"synthetic": {"seed": 500, "count": 2, "width": 48, "height": 32}}},
    "datasets": {"d": {"photos": "p", "augment": False}},
    "projection": {"face_size": 32, "faces": ["px", "py"], "yaw_offsets_deg": [0]},
    "peers": {"threedfin": {"enabled": False}},
}


def _reversed_keys(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _reversed_keys(value[k]) for k in reversed(list(value))}
    return value


def _snakemake(workdir: Path, config: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "snakemake", "-s", str(TESTS.parent / "Snakefile"),
         "-d", str(workdir), "--configfile", str(config), "--replace-workflow-config",
         "-c1", *args],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def test_config_in_another_key_order_reruns_nothing(tmp_path: Path) -> None:
    # the dry run is what decides: Snakemake 9.27's --list-changes params lists the last
    # output of every job with recorded params, changed or not (ParamsChange.__or__ keeps
    # the files of an empty change), so it cannot tell here
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text(json.dumps(_KEY_ORDER_CONFIG))  # JSON is YAML
    b.write_text(json.dumps(_reversed_keys(_KEY_ORDER_CONFIG)))
    assert a.read_text() != b.read_text()
    targets = ["results/photos/p", "results/scans/tiny.laz"]
    done = _snakemake(tmp_path, a, *targets)
    assert done.returncode == 0, done.stderr[-3000:]
    dry = _snakemake(tmp_path, b, "-n", *targets)
    assert dry.returncode == 0, dry.stderr[-3000:]
    assert "Nothing to be done" in dry.stdout + dry.stderr, dry.stdout + dry.stderr
    # while a value that does change is seen
    c = tmp_path / "c.yaml"
    cfg = json.loads(b.read_text())
    cfg["photos"]["p"]["synthetic"]["count"] = 3
    c.write_text(json.dumps(cfg))
    dry = _snakemake(tmp_path, c, "-n", *targets)
    out = dry.stdout + dry.stderr
    assert dry.returncode == 0 and "synthetic_photos" in out and "synthetic_scan" not in out, out


# ------------------------------------------------------------------ damaged points in a scan


def _rgb(n: int) -> np.ndarray:
    return np.random.default_rng(3).integers(0, 65535, (n, 3))


def _patch_max_z(path: Path, value: float) -> None:
    """Overwrite the LAS header's max z (offset 211, a double) as a damaged file would."""
    import struct

    with open(path, "r+b") as fh:
        fh.seek(211)
        fh.write(struct.pack("<d", value))


def _ptx_with_lines(tmp_path: Path, replace: dict[int, str]) -> Path:
    from spherical_fixtures import ptx_scan0, ptx_text

    lines = ptx_text([ptx_scan0()]).split("\n")
    for k, text in replace.items():
        lines[10 + k] = text  # point k (after the 10 header lines)
    path = tmp_path / "scan.ptx"
    path.write_text("\n".join(lines))
    return path


def test_las_points_outside_the_header_box_are_refused_with_their_count(tmp_path: Path) -> None:
    from spherical_fixtures import sphere_points, write_las

    from cubeseg.errors import ScanReadError
    from cubeseg.projection.spherical import write_spherical

    xyz = sphere_points(5000)
    path = write_las(tmp_path / "s.laz", xyz, rgb=_rgb(5000))
    n_out = int(np.count_nonzero(np.round(xyz[:, 2], 3) > 20.0))
    _patch_max_z(path, 20.0)
    out = tmp_path / "s.parquet"
    with pytest.raises(ScanReadError, match=rf"{path}: scan 0: {n_out} of 5000 points are damaged: "
                       rf"{n_out} outside the header's bounding box .*z -?[0-9.]+\.\.20\) by more "
                       "than half a scale step.*set `bad_points: invalid`"):  # fmt: skip
        write_spherical(path, out, scan_name="s")
    assert not out.exists()


def test_a_point_half_a_scale_step_off_the_box_is_accepted(tmp_path: Path) -> None:
    from spherical_fixtures import sphere_points, write_las

    from cubeseg.projection.spherical import write_spherical

    xyz = sphere_points(200)
    path = write_las(tmp_path / "s.las", xyz, rgb=_rgb(200))
    top = float(np.round(xyz[:, 2], 3).max())
    _patch_max_z(path, top - 0.0004)  # a writer that kept the unrounded maximum
    summary = write_spherical(path, tmp_path / "s.parquet", scan_name="s")
    assert summary["n_valid"] == 200 and sum(summary["n_damaged"].values()) == 0


def _e57_data(xyz: np.ndarray) -> dict[str, np.ndarray]:
    data = {"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2]}
    rgb = _rgb(len(xyz)) >> 8
    for i, c in enumerate(("colorRed", "colorGreen", "colorBlue")):
        data[c] = rgb[:, i].astype(np.uint8)
    return data


def test_e57_points_outside_the_cartesian_bounds_are_refused_or_marked_invalid(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from spherical_fixtures import sphere_points, write_e57

    from cubeseg.errors import ScanReadError
    from cubeseg.projection.spherical import SphericalSettings, write_spherical

    xyz = sphere_points(5000)
    xyz = xyz[np.abs(xyz[:, 2] - 20.0) > 0.01]  # none within the slack of the box's top
    n, n_out = len(xyz), int(np.count_nonzero(xyz[:, 2] > 20.0))
    box = (xyz.min(axis=0), [*xyz.max(axis=0)[:2], 20.0])  # a damaged header's z maximum
    path = write_e57(tmp_path / "s.e57", [{"data": _e57_data(xyz), "box": box}])
    out = tmp_path / "s.parquet"
    with pytest.raises(ScanReadError, match=rf"{path}: scan 0: {n_out} of {n} points are damaged: "
                       rf"{n_out} outside the scan's cartesianBounds .*z -?[0-9.]+\.\.20\) by more "
                       r"than half a scale step or 1e-06 of the box's largest coordinate.*"
                       "set `bad_points: invalid`"):  # fmt: skip
        write_spherical(path, out, scan_name="s")
    assert not out.exists()
    caplog.set_level("WARNING")
    summary = write_spherical(path, out, SphericalSettings(bad_points="invalid"), scan_name="s")
    assert summary["n_points"] == n and summary["n_valid"] == n - n_out
    assert summary["n_damaged"]["outside_bounds"] == n_out
    assert f"{n_out} of {n} points are damaged" in caplog.text and "marked invalid" in caplog.text


def _posed(n: int = 2000) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scanner coordinates of a scan, its pose (40 degrees about z, then moved) and its
    points in file coordinates."""
    from spherical_fixtures import sphere_points

    from cubeseg.io.pose import quaternion_to_matrix

    xyz = sphere_points(n, seed=4, r_max=10.0)
    q = np.array([np.cos(0.35), 0.0, 0.0, np.sin(0.35)])
    t = np.array([100.0, -20.0, 3.0])
    return xyz, q, t, xyz @ quaternion_to_matrix(q).T + t


@pytest.mark.parametrize("reading", ["standard", "file", "pye57", "pye57 default"])
def test_e57_bounds_of_a_posed_scan_in_each_writers_reading(tmp_path: Path, reading: str) -> None:
    """The standard's box is in scanner coordinates; CloudCompare (until 2020) wrote the box
    of the posed points, pye57 writes its corners posed (cubeseg.io.e57._read_bounds): the
    good points of each are accepted, in both frames, and a point gone wild is not."""
    from spherical_fixtures import write_e57

    from cubeseg.errors import ScanReadError
    from cubeseg.io.pose import quaternion_to_matrix
    from cubeseg.io.source import open_scan

    xyz, q, t, world = _posed()
    r = quaternion_to_matrix(q)
    box = {
        "standard": (xyz.min(axis=0), xyz.max(axis=0)),
        "file": (world.min(axis=0), world.max(axis=0)),
        "pye57": (r @ xyz.min(axis=0) + t, r @ xyz.max(axis=0) + t),
        "pye57 default": None,
    }[reading]
    scan = {"data": _e57_data(xyz), "rotation": q, "translation": t}
    good = write_e57(tmp_path / "good.e57", [scan | ({"box": box} if box else {})])
    for frame in ("scanner", "file"):
        src = open_scan(good)
        assert len(src.reader.bounds) == 3
        assert sum(len(c["x"]) for c in src.chunks(frame=frame)) == len(xyz)
        assert sum(src.damaged.values()) == 0
    if box is None:
        return  # pye57's own box holds every point written, the wild one too
    wild = xyz.copy()
    wild[7] = [500.0, 0.0, 0.0]  # 500 m from the scanner: within range, outside every box
    bad = write_e57(tmp_path / "bad.e57", [scan | {"data": _e57_data(wild), "box": box}])
    for frame in ("scanner", "file"):
        with pytest.raises(ScanReadError, match=rf"{bad}: scan 0: 1 of 2000 points are damaged: "
                           r"1 outside the scan's cartesianBounds \(in scanner or file "
                           r"coordinates, or its corners posed\)"):  # fmt: skip
            list(open_scan(bad).chunks(frame=frame))


def test_the_real_e57_scan_lies_within_its_cartesian_bounds() -> None:
    from spherical_fixtures import PUMP_E57

    from cubeseg.io.source import open_scan

    src = open_scan(PUMP_E57)
    (box,) = src.reader.bounds  # no pose: one reading, the scanner's coordinates
    assert box.frame == "scanner" and box.hi[2] == pytest.approx(1.843003)
    assert np.all(box.tol < 1e-5)  # half its 1e-6 m scale step, 1e-6 of its 5.3 m
    for frame in ("scanner", "file"):
        assert sum(len(c["x"]) for c in src.chunks(frame=frame)) == 155_201
        assert sum(src.damaged.values()) == 0


def test_e57_spherical_bounds_limit_the_range(tmp_path: Path) -> None:
    from spherical_fixtures import write_e57_spherical

    from cubeseg.errors import ScanReadError
    from cubeseg.io.source import open_scan

    rng = np.random.default_rng(8)
    n = 400
    rae = np.stack([rng.uniform(1, 20, n), rng.uniform(-np.pi, np.pi, n),
                    rng.uniform(-1, 1, n)], axis=1)  # fmt: skip
    rgb16, state = rng.integers(0, 65536, (n, 3)), np.zeros(n, dtype=np.int8)
    fine = write_e57_spherical(tmp_path / "fine.e57", rae, rgb16, state, range_max=20.0)
    assert sum(len(c["x"]) for c in open_scan(fine).chunks()) == n
    rae[[5, 9], 0] = [800.0, 5000.0]  # ranges beyond the header's, within any scanner's
    state[9] = 1  # no return: not checked
    bad = write_e57_spherical(tmp_path / "bad.e57", rae, rgb16, state, range_max=20.0)
    with pytest.raises(ScanReadError, match=rf"{bad}: scan 0: 1 of {n} points are damaged: 1 "
                       "outside the cube of the scan's sphericalBounds rangeMaximum"):  # fmt: skip
        list(open_scan(bad).chunks(frame="scanner"))
    unbounded = write_e57_spherical(tmp_path / "none.e57", rae, rgb16, state)
    src = open_scan(unbounded)
    assert src.reader.bounds == ()  # no bounds in the header: not checked
    assert sum(len(c["x"]) for c in src.chunks()) == n


def test_far_points_are_refused_or_marked_invalid_and_kept(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import pyarrow.parquet as pq
    from spherical_fixtures import sphere_points, write_las

    from cubeseg.errors import ScanReadError
    from cubeseg.projection.spherical import SphericalSettings, write_spherical

    xyz = sphere_points(3000)
    xyz[[10, 20, 30]] = [[2.0e6, 0, 0], [0, -3.0e5, 5], [0, 0, 12_000.0]]  # 12 km up
    path = write_las(tmp_path / "far.las", xyz, rgb=_rgb(3000))
    with pytest.raises(ScanReadError, match=r"3 of 3000 points are damaged: 3 farther than "
                       r"10000 m from the scanner.*the farthest 2e\+06 m"):  # fmt: skip
        write_spherical(path, tmp_path / "a.parquet", scan_name="s")
    # points 15 km from the file's origin around a scanner there are fine: ranges count
    moved = write_las(tmp_path / "moved.las", sphere_points(3000) + [15_000, 0, 0], rgb=_rgb(3000))
    write_spherical(
        moved, tmp_path / "m.parquet", SphericalSettings(origin=(15_000, 0, 0)), scan_name="m"
    )
    caplog.set_level("WARNING")
    summary = write_spherical(
        path, tmp_path / "b.parquet", SphericalSettings(bad_points="invalid"), scan_name="s"
    )
    assert summary["n_points"] == 3000 and summary["n_valid"] == 2997
    assert summary["n_damaged"]["out_of_range"] == 3
    assert "3 of 3000 points are damaged" in caplog.text and "marked invalid" in caplog.text
    t = pq.read_table(tmp_path / "b.parquet", columns=["point_id", "valid", "x"])
    valid = t["valid"].to_numpy(zero_copy_only=False)
    assert len(valid) == 3000 and not valid[[10, 20, 30]].any() and valid.sum() == 2997
    assert np.isnan(t["x"].to_numpy()[[10, 20, 30]]).all()  # no measurement: NaN, not 2e6


def test_ptx_nan_and_huge_coordinates(tmp_path: Path) -> None:
    import laspy

    from cubeseg.errors import ScanReadError
    from cubeseg.io.lasout import write_labeled_las
    from cubeseg.projection.spherical import SphericalSettings, write_spherical

    path = _ptx_with_lines(tmp_path, {0: "nan 1 2 0.5 1 2 3", 3: "1e300 0 0 0.5 1 2 3"})
    with pytest.raises(ScanReadError, match=r"2 of 12 points are damaged: 1 with a coordinate "
                       r"that is not a finite number; 1 farther than 10000 m"):  # fmt: skip
        write_spherical(path, tmp_path / "a.parquet", scan_name="p")
    summary = write_spherical(
        path, tmp_path / "b.parquet", SphericalSettings(bad_points="invalid"), scan_name="p"
    )
    assert summary["n_valid"] == 12 - 2 - 2  # and the fixture's two no-return points
    # the labelled LAZ keeps all 12 points, the damaged ones invalid (was laspy's OverflowError)
    out = tmp_path / "p.laz"
    write_labeled_las(path, out, {"stem_label": np.zeros(12, np.uint8)})
    las = laspy.read(out)
    assert len(las) == 12 and las["valid"][[0, 3]].tolist() == [0, 0]


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (
            "1 2 3 0.5",
            r"point line 2 \('1 2 3 0.5'\) holds 4 values; the scan's lines hold 7 numbers",
        ),
        ("1 2 3 nan 1 2 3", r"point line 2 \('1 2 3 nan 1 2 3'\): its intensity is 'nan', not "),
        ("1 2 3 0.5 1 nan 3", r"its green is 'nan', not a number"),
    ],
)
def test_ptx_line_messages_say_what_is_wrong(tmp_path: Path, line: str, message: str) -> None:
    from cubeseg.errors import ScanReadError
    from cubeseg.projection.spherical import write_spherical

    path = _ptx_with_lines(tmp_path, {1: line})
    with pytest.raises(ScanReadError, match=message):
        write_spherical(path, tmp_path / "a.parquet", scan_name="p")


# ------------------------------------------------------------------ a colour source that says nothing


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("rgb", r"every one of its 2000 valid points has the colour \(12, 12, 12\): the colour "
                r"carries no information.*set `color: intensity` in its config entry: its "
                r"intensity varies \(0 to 1999\)"),
        ("intensity", r"every one of its 2000 valid points has the intensity 0: `color: "
                      r"intensity` would make faces of one flat grey.*export the scan"),
        ("rgb_no_intensity", r".*has the colour \(0, 0, 0\).*no intensity that varies either"),
    ],
)  # fmt: skip
def test_a_colour_source_without_information_is_refused(
    tmp_path: Path, case: str, message: str
) -> None:
    from spherical_fixtures import sphere_points, write_las

    from cubeseg.errors import MissingColorError
    from cubeseg.projection.spherical import SphericalSettings, write_spherical

    xyz = sphere_points(2000)
    if case == "rgb":  # one colour for every point (12 in 8-bit LAS values), intensity varies
        path = write_las(tmp_path / "s.las", xyz, rgb=np.full((2000, 3), 12),
                         intensity=np.arange(2000), point_format=7)  # fmt: skip
    elif case == "intensity":  # a RIEGL export without intensity: point format 1, all 0
        path = write_las(tmp_path / "s.las", xyz, intensity=np.zeros(2000), point_format=1)
    else:
        path = write_las(tmp_path / "s.las", xyz, rgb=np.zeros((2000, 3)), point_format=2)
    color = "intensity" if case == "intensity" else "rgb"
    out = tmp_path / "s.parquet"
    with pytest.raises(MissingColorError, match=rf"{path}: scan 0: {message}"):
        write_spherical(path, out, SphericalSettings(color=color), scan_name="s")
    assert not out.exists()


# ------------------------------------------------------------------ a damaged scan in the DAG


def test_a_damaged_scan_fails_only_its_own_jobs(tmp_path: Path) -> None:
    from spherical_fixtures import PUMP_E57

    res = tmp_path / "resources"
    res.mkdir()
    data = bytearray(PUMP_E57.read_bytes())
    data[-5000:-4000] = bytes(b ^ 0x5A for b in data[-5000:-4000])  # a checksum page broken
    (res / "bad.e57").write_bytes(bytes(data))
    (res / "bad.ptx").write_text("10\n10\n0 0 0\n")  # a header cut short
    cfg = dict(_KEY_ORDER_CONFIG)
    cfg["scans"] = {
        **_KEY_ORDER_CONFIG["scans"],
        "bad": {"path": "resources/bad.e57"},  # scan_index null: its scans are counted
        "badptx": {"path": "resources/bad.ptx", "scan_index": 0},
    }
    config = tmp_path / "cfg.yaml"
    config.write_text(json.dumps(cfg))
    dry = _snakemake(tmp_path, config, "-n", "results/spherical/tiny.parquet")
    assert dry.returncode == 0, dry.stdout[-2000:] + dry.stderr[-2000:]
    assert "bad.e57 cannot be counted" in dry.stdout + dry.stderr  # said, not fatal
    run = _snakemake(tmp_path, config, "-k", "results/spherical/bad.parquet",
                     "results/spherical/badptx.parquet")  # fmt: skip
    assert run.returncode != 0
    logs = {s: (tmp_path / "results/logs/spherical" / f"{s}.log").read_text() for s in cfg["scans"]
            if s.startswith("bad")}  # fmt: skip
    assert "ScanReadError: resources/bad.e57: not a readable E57 file (E57Exception: checksum " \
           "mismatch, file is corrupted (ErrorBadChecksum))" in logs["bad"]  # fmt: skip
    assert "resources/bad.ptx: truncated PTX file: scan 0 has an incomplete" in logs["badptx"]
    for text in (*logs.values(), run.stdout, run.stderr, dry.stdout, dry.stderr):
        assert "Got an e57 exception" not in text and ".cpp(" not in text  # no C++ trace
    assert not list((tmp_path / "results" / "spherical").glob("bad*"))


# ------------------------------------------------------------------ kill -9 of Snakemake

#: The tiny DAG of the kill tests: config/test.yaml's stages at a size where each long rule's
#: job runs for seconds (the scan at 0.4 degrees: 3 s to render, 6 s of CSF), with one
#: dataset and no colour baseline so that each kill's rerun stays short. The whole run takes
#: about 35 s on 2 cores; the eight kills below about 3 minutes together.
_KILL_CONFIG = {
    "scans": {"tiny": {"synthetic": {"seed": 7, "angular_step_deg": 0.4, "plot_radius_m": 25.0}}},
    "photos": {"p": {"synthetic": {"seed": 500, "count": 8, "width": 96, "height": 64}}},
    "datasets": {"d": {"photos": "p", "augment": False}},
    "projection": {"face_size": 64, "faces": ["px", "py"], "yaw_offsets_deg": [0]},
    "model": {"encoder": "resnet18", "encoder_weights": None, "decoder_channels": [16, 16, 8, 8, 8],
              "train_size": 64, "epochs": 2, "batch_size": 4},
    "evaluation": {"color_baseline": False},
}  # fmt: skip
_KILL_TARGETS = ["results/metrics.csv", "results/inventory_metrics.csv"]

#: rule -> whether its job is frozen at the kill. A job that runs for less than about a
#: second after its watcher starts (reproject, inventory, evaluate at this size) is stopped
#: (SIGSTOP) at the moment Snakemake is killed, so that it is still mid-way when its
#: watcher looks (every 0.5 s) instead of finishing in between; the watcher's SIGKILL ends
#: a stopped process as well. The others run on freely. Left out: spherical, cubemap and
#: dataset (under 0.5 s here, and a kill there reruns nearly the whole DAG),
#: inventory_metrics (a small table), and the rules outside this DAG: overlays, runtimes,
#: inventory_figures (report only), color_baseline_* (off) and threedfin (a peer, off in
#: config/test.yaml).
_KILLED_RULES = {
    "synthetic_scan": False, "synthetic_photos": False, "ground": False, "train": False,
    "infer": False, "reproject": True, "inventory": True, "evaluate": True,
}  # fmt: skip


def _from_rule_on(workdir: Path, rule: str) -> tuple[list[str], list[str], Path]:
    """The outputs of ``rule`` and of every job after it, ``rule``'s own, and its log."""
    summary = _snakemake(workdir, workdir / "cfg.yaml", "--forcerun", rule, "--summary",
                         *_KILL_TARGETS)  # fmt: skip
    assert summary.returncode == 0, summary.stderr[-3000:]
    rows = [line.split("\t") for line in summary.stdout.splitlines()[1:] if "\t" in line]
    after = [r[0] for r in rows if r[5] == "update pending"]
    own = [r for r in rows if r[2] == rule]
    assert own and {r[0] for r in own} <= set(after), summary.stdout
    return after, [r[0] for r in own], workdir / own[0][3]


def _procs() -> dict[int, tuple[int, list[str]]]:
    """Every process: id -> (parent id, argv)."""
    found = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().decode("utf-8", "replace")
            argv = argv.removesuffix("\0").split("\0")
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[-1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        found[int(proc.name)] = (ppid, argv)
    return found


def _job_processes(workdir: Path, rule: str) -> list[int]:
    """Process ids of the running job scripts of ``rule`` under ``workdir``."""
    return [pid for pid, (_, argv) in _procs().items()
            if any(f"{workdir}/.snakemake/scripts/" in a and f".{rule}.py" in a for a in argv)]  # fmt: skip


def _descendants(pid: int) -> list[int]:
    procs = _procs()
    found, todo = [], [pid]
    while todo:
        parent = todo.pop()
        kids = [c for c, (pp, _) in procs.items() if pp == parent]
        found += kids
        todo += kids
    return found


def _watcher_of(job: int, workdir: Path, log: Path) -> int | None:
    """The watcher process of :func:`cubeseg.io.files.exit_with_snakemake` (argv ends in
    ``JOB LOG INTERVAL``, the log as the rule names it), once the job has started it."""
    for pid, (ppid, argv) in _procs().items():
        if ppid == job and len(argv) > 3 and argv[-3] == str(job) and workdir / argv[-2] == log:
            return pid
    return None


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"


_TIME_STAMP = re.compile(rb"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z")


def _stable_bytes(path: Path) -> bytes:
    """What two runs of the same config have in common, byte for byte (README, "The default
    run"): every file but a training log's wall times, a GeoPackage's ``last_change`` time
    stamp and, in an inventory table, the diagnostics ``arc_deg``/``dbh_reason`` of a tree
    with no DBH (SciPy's least_squares moves those nearly singular fits between runs)."""
    data = path.read_bytes()
    if path.name.endswith(".log.csv"):
        rows = [line.split(",") for line in data.decode().splitlines()]
        j = rows[0].index("seconds")
        return "\n".join(",".join(r[:j] + r[j + 1 :]) for r in rows).encode()
    if path.suffix == ".gpkg":
        return _TIME_STAMP.sub(b"T", data)
    if path.suffix == ".csv" and path.parent.parent.name == "inventory":
        rows = [line.split(",") for line in data.decode().splitlines()]
        dbh, reason, arc = (rows[0].index(c) for c in ("dbh_m", "dbh_reason", "arc_deg"))
        for r in rows[1:]:
            if r[dbh] == "":
                r[reason] = r[arc] = ""
        return "\n".join(",".join(r) for r in rows).encode()
    return data


def _results(workdir: Path) -> dict[str, bytes]:
    root = workdir / "results"
    return {p.relative_to(root).as_posix(): _stable_bytes(p) for p in sorted(root.rglob("*"))
            if p.is_file() and not {"logs", "benchmarks"} & set(p.relative_to(root).parts)}  # fmt: skip


@pytest.fixture(scope="module")
def whole_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The kill tests' tiny DAG, run once without interruption."""
    whole = tmp_path_factory.mktemp("whole")
    (whole / "cfg.yaml").write_text(json.dumps(_KILL_CONFIG))
    done = _snakemake(whole, whole / "cfg.yaml", *_KILL_TARGETS)
    assert done.returncode == 0, done.stderr[-3000:]
    return whole


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="watches /proc")
@pytest.mark.parametrize("rule", list(_KILLED_RULES))
def test_kill_9_of_snakemake_stops_its_job_and_the_documented_rerun_gives_the_same(
    whole_run: Path, tmp_path: Path, rule: str
) -> None:
    import time

    freeze = _KILLED_RULES[rule]
    killed = tmp_path / "killed"
    # the finished run with its .snakemake metadata and times, less the outputs of `rule`
    # and of everything after it: as a first run that got as far as `rule`
    shutil.copytree(whole_run, killed, symlinks=True)
    after, outputs, log = _from_rule_on(killed, rule)
    for out in after:
        (shutil.rmtree if (killed / out).is_dir() else os.unlink)(killed / out)
    log.unlink()
    cmd = [sys.executable, "-m", "snakemake", "-s", str(TESTS.parent / "Snakefile"),
           "-d", str(killed), "--configfile", str(killed / "cfg.yaml"),
           "--replace-workflow-config", "-c1", *_KILL_TARGETS]  # fmt: skip
    main = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not (jobs := _job_processes(killed, rule)):
            assert main.poll() is None and time.monotonic() < deadline, "the job never started"
            time.sleep(0.02)
        (job,) = jobs
        while (watcher := _watcher_of(job, killed, log)) is None:
            assert _alive(job) and time.monotonic() < deadline, "the job started no watcher"
            time.sleep(0.02)
        if freeze:
            os.kill(job, signal.SIGSTOP)
        else:
            time.sleep(0.3)  # under way
        gone = [job, watcher, *_descendants(job)]
        assert _alive(job), f"{rule}'s job ended before the kill: the test's run is too small"
        main.kill()  # SIGKILL: Snakemake cannot stop its job
        main.wait()
        deadline = time.monotonic() + 10
        while alive := [p for p in gone if _alive(p)]:
            assert time.monotonic() < deadline, f"{alive} still running after Snakemake died"
            time.sleep(0.1)
    finally:
        if main.poll() is None:
            main.kill()
        for pid in _job_processes(killed, rule):  # a failed test leaves no job behind
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
    time.sleep(1.0)
    left = [out for out in outputs if (killed / out).exists()]
    assert not left, f"the orphaned job wrote {left}"
    assert "the job was stopped without writing its outputs" in log.read_text()
    # the README's recovery: unlock, then rerun (with --rerun-incomplete)
    unlock = _snakemake(killed, killed / "cfg.yaml", "--unlock", *_KILL_TARGETS)
    assert unlock.returncode == 0, unlock.stderr[-3000:]
    rerun = _snakemake(killed, killed / "cfg.yaml", "--rerun-incomplete", *_KILL_TARGETS)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert f"rule {rule}:" in rerun.stdout + rerun.stderr  # it did run again
    a, b = _results(whole_run), _results(killed)
    assert sorted(a) == sorted(b)
    assert [f for f in a if a[f] != b[f]] == []
    assert not [p for p in (killed / "results").rglob(".*.tmp")], "temporary files left"
