"""The ``cubeseg`` command (cubeseg.cli): every subcommand run for real on tiny files.

A synthetic scan (1-degree steps, 15 m plot: about 35 k points) and a tiny U-Net trained
for one epoch on four synthetic photos; ``run`` is a dry run of the tiny configuration.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pandas as pd
import pytest
from segmentation_helpers import train_tiny_model

from cubeseg.cli import build_parser, main
from cubeseg.synthetic import ScanSettings, write_synthetic_scan

REPO = Path(__file__).resolve().parents[1]
#: The console script pip made from pyproject.toml's [project.scripts].
SCRIPT = Path(sys.executable).parent / "cubeseg"


def cubeseg(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """The installed console script, as a user calls it."""
    return subprocess.run(
        [str(SCRIPT), *args], capture_output=True, text=True, cwd=cwd, timeout=600,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cli_scan") / "plot.laz"
    settings = ScanSettings.from_config({"seed": 7, "angular_step_deg": 1.0, "plot_radius_m": 15.0})
    write_synthetic_scan(path, settings, trees_path=path.with_suffix(".trees.csv"), threads=1)
    return path


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return train_tiny_model(tmp_path_factory.mktemp("cli_model"), "dset.pt", photo_seed=2)


@pytest.fixture(scope="module")
def segmented(scan: Path, model: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """``cubeseg segment`` with the ground (the scan's class 2) and the inventory."""
    out = tmp_path_factory.mktemp("cli_out")
    proc = cubeseg(
        "segment", str(scan), str(model), "-o", str(out / "plot.laz"), "--face-size", "64",
        "--ground", "class2", "--inventory", str(out / "plot.csv"), "--work-dir",
        str(out / "work"), "--threads", "1",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return {"out": out, "proc": proc}


# ------------------------------------------------------------------------------- --help


@pytest.mark.parametrize("command", [[], ["run"], ["segment"], ["describe"]])
def test_help_of_each_subcommand(command: list[str]) -> None:
    proc = cubeseg(*command, "--help")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: cubeseg {' '.join(command)}".rstrip())
    if not command:
        for name in ("run", "segment", "describe"):
            assert name in proc.stdout


@pytest.mark.parametrize("command", [[], ["run"], ["segment"], ["describe"]])
def test_docs_show_the_current_help(command: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/cli.md holds each --help as the command prints it 100 columns wide."""
    monkeypatch.setenv("COLUMNS", "100")
    parser = build_parser()
    if command:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[command[0]]
    assert parser.format_help().rstrip() in (REPO / "docs" / "cli.md").read_text()


def test_segment_writes_the_las_classes_by_default(scan: Path, segmented: dict) -> None:
    # as the workflow's default (reprojection.las_classes): stems, ground 2, the scan's
    # own classes kept in source_classification
    from cubeseg.io.lasout import STEM_CLASS, STEM_CLASS_LEGACY

    src, las = laspy.read(scan), laspy.read(segmented["out"] / "plot.laz")
    stem_code = STEM_CLASS if las.header.point_format.id >= 6 else STEM_CLASS_LEGACY
    cls, stem = np.asarray(las.classification), np.asarray(las.stem_label) == 1
    assert stem.any() and (cls[stem] == stem_code).all()
    assert (cls[~stem] != stem_code).all()
    np.testing.assert_array_equal(las.source_classification, src.classification)


def test_wrong_command_line_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["segment", "only-a-scan.laz"])
    assert exc.value.code == 2
    assert "the following arguments are required" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["describe", "x.laz", "--no-such-option"])
    assert "unrecognized arguments: --no-such-option" in capsys.readouterr().err


# ------------------------------------------------------------------------------- segment


def test_segment_labels_every_point_and_writes_the_inventory(scan: Path, segmented: dict) -> None:
    out = segmented["out"]
    src, las = laspy.read(scan), laspy.read(out / "plot.laz")
    assert las.header.point_count == src.header.point_count
    np.testing.assert_array_equal(las.X, src.X)  # every input point, in order
    dims = set(las.point_format.dimension_names)
    assert {"stem_prob", "stem_label", "stem_instance", "n_views", "gt_label"} <= dims
    labels = np.asarray(las.stem_label)
    assert set(np.unique(labels)) <= {0, 1}
    # the ground (class 2) lost its stem labels before the refinement (which may give stems
    # their feet back)
    counts = dict(w.split("=") for w in segmented["proc"].stdout.split() if "=" in w)
    assert int(counts["n_ground_unlabelled"]) > 0
    inventory = pd.read_csv(out / "plot.csv")
    assert {"x", "y"} <= set(inventory.columns)
    # the intermediates stay in --work-dir
    names = sorted(p.name for p in (out / "work").iterdir())
    assert names == [
        "plot.faces.zarr", "plot.ground.parquet", "plot.parquet", "plot.predictions.zarr",
    ]  # fmt: skip
    assert f"wrote {out / 'plot.laz'}" in segmented["proc"].stdout
    assert "reproject done" in segmented["proc"].stderr  # progress, one line per stage


def test_segment_without_options_leaves_no_intermediates(
    scan: Path, model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    rc = main(["-q", "segment", str(scan), str(model), "-o", str(tmp_path / "a.laz"),
               "--face-size", "64", "--no-refine", "--threads", "1"])  # fmt: skip
    assert rc == 0
    las = laspy.read(tmp_path / "a.laz")
    assert int(np.asarray(las.stem_label).sum()) > 0
    assert list((tmp_path / "tmp").iterdir()) == []


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("missing scan", "scan {tmp}/nothere.laz: no such file"),
        ("unknown extension", "unknown scan file extension '.txt'"),
        ("not a checkpoint", "cannot be read with torch.load"),
        ("inventory without ground", "--inventory needs the ground"),
    ],
)
def test_segment_errors_are_one_clear_line(
    case: str, message: str, scan: Path, model: Path, tmp_path: Path
) -> None:
    args = [str(scan), str(model)]
    if case == "missing scan":
        args[0] = str(tmp_path / "nothere.laz")
    elif case == "unknown extension":
        (tmp_path / "scan.txt").write_text("1 2 3\n")
        args[0] = str(tmp_path / "scan.txt")
    elif case == "not a checkpoint":
        (tmp_path / "model.pt").write_text("not a model")
        args[1] = str(tmp_path / "model.pt")
    else:
        args += ["--inventory", str(tmp_path / "inv.csv"), "--ground", "none"]
    proc = cubeseg("segment", *args, "-o", str(tmp_path / "out.laz"), "--face-size", "64")
    assert proc.returncode == 1
    assert message.format(tmp=tmp_path) in proc.stderr
    assert proc.stderr.count("cubeseg segment: error:") == 1
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out.laz").exists()


@pytest.mark.parametrize("how", ["same path", "symbolic link", "hard link", "inventory"])
def test_segment_never_overwrites_its_input(
    how: str, scan: Path, model: Path, tmp_path: Path
) -> None:
    """-o naming the scan itself (or the scan through a link) is refused before anything is
    written; the scan keeps its bytes."""
    copy = tmp_path / "scan.laz"
    copy.write_bytes(scan.read_bytes())
    before = copy.read_bytes()
    out, extra = copy, []
    if how == "symbolic link":
        out = tmp_path / "link.laz"
        out.symlink_to(copy)
    elif how == "hard link":
        out = tmp_path / "hard.laz"
        os.link(copy, out)
    elif how == "inventory":
        out, extra = tmp_path / "out.laz", ["--inventory", str(model)]
    proc = cubeseg("segment", str(copy), str(model), "-o", str(out), *extra, "--face-size", "64")
    assert proc.returncode == 1
    assert "writing it would destroy the input" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert copy.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        {"scan.laz", out.name} - ({"out.laz"} if how == "inventory" else set())
    )


# ------------------------------------------------------------------------------ describe


def _describe(path: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    assert main(["describe", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_describe_scan_and_labelled_scan(
    scan: Path, segmented: dict, capsys: pytest.CaptureFixture[str]
) -> None:
    n = laspy.read(scan).header.point_count
    info = _describe(scan, capsys)
    assert info["kind"] == "scan" and info["format"] == "LAS/LAZ"
    assert info["scans"][0]["points"] == n and info["scans"][0]["colour"] is True
    assert "stem_label" not in info["dimensions"]
    labelled = _describe(segmented["out"] / "plot.laz", capsys)
    assert {"stem_label", "stem_prob", "stem_instance"} <= set(labelled["dimensions"])


def test_describe_every_scan_of_a_grid_file(
    data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The committed two-scan PTX fixture: scan 0 with colour and a pose, scan 1 without."""
    info = _describe(data_dir / "ptx" / "two_scans.ptx", capsys)
    assert info["format"] == "PTX" and "dimensions" not in info
    first, second = info["scans"]
    assert (first["points"], first["colour"]) == (12, True)
    assert first["pose"]["translation"] == [10.0, -5.0, 1.5]
    assert (second["scan_index"], second["points"], second["colour"]) == (1, 4, False)


def test_describe_intermediates_and_checkpoint(
    scan: Path, model: Path, segmented: dict, capsys: pytest.CaptureFixture[str]
) -> None:
    n = laspy.read(scan).header.point_count
    work = segmented["out"] / "work"
    sph = _describe(work / "plot.parquet", capsys)
    assert sph["kind"] == "spherical" and sph["rows"] == n
    assert sph["metadata"]["cubeseg.scan"] == "plot"
    assert {"x", "y", "z", "range", "azimuth", "polar"} <= set(sph["columns"])
    ground = _describe(work / "plot.ground.parquet", capsys)
    assert ground["kind"] == "ground" and ground["rows"] == n
    faces = _describe(work / "plot.faces.zarr", capsys)
    assert faces["kind"] == "faces"
    assert faces["arrays"]["rgb"]["shape"] == [1, 4, 64, 64, 3]
    assert faces["attributes"]["faces"] == ["px", "py", "nx", "ny"]
    coords = {n: a for n, a in faces["arrays"].items() if a["dimensions"] == [n]}
    assert coords, faces["arrays"]  # the coordinate arrays xarray reads (face, view, ...)
    for name, a in coords.items():
        assert len(a["values"]) == a["shape"][0], name  # listed in full
    if "face" in coords:
        assert coords["face"]["values"] == ["px", "py", "nx", "ny"]
    pred = _describe(work / "plot.predictions.zarr", capsys)
    assert pred["kind"] == "predictions" and pred["arrays"]["prob"]["shape"] == [1, 4, 64, 64]
    ckpt = _describe(model, capsys)
    assert ckpt["kind"] == "checkpoint" and ckpt["encoder"] == "resnet18"
    assert ckpt["train_size"] == 64 and ckpt["parameters"] > 0
    # the text form holds the same facts
    proc = cubeseg("describe", str(model))
    assert proc.returncode == 0 and "encoder: resnet18" in proc.stdout


def test_describe_errors(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "bad.parquet").write_text("not parquet")
    for path, message in [
        (tmp_path / "nothere.laz", "no such file or folder"),
        (tmp_path / "notes.txt", "cannot tell what it is"),
        (tmp_path / "bad.parquet", "cannot be read as Parquet"),
    ]:
        proc = cubeseg("describe", str(path))
        assert proc.returncode == 1, proc.stdout
        assert message in proc.stderr and "Traceback" not in proc.stderr


# ----------------------------------------------------------------------------------- run


def _run_tiny(workdir: Path, *args: str) -> subprocess.CompletedProcess:
    """``cubeseg run`` of the tiny config in ``workdir``, checked to succeed."""
    proc = cubeseg(
        "run", "-d", str(workdir), "--configfile", str(REPO / "config" / "test.yaml"),
        "--replace-workflow-config", *args, cwd=REPO,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def test_run_dry_runs_the_workflow_with_the_default_profile(tmp_path: Path) -> None:
    proc = _run_tiny(tmp_path, "-n", "results/metrics.csv")
    out = proc.stdout + proc.stderr
    assert "profiles/default" in out  # Snakemake names the workflow profile it reads
    assert "synthetic_scan" in out and "reproject" in out
    assert not (tmp_path / "results").exists()  # a dry run


def test_run_leaves_another_workflow_profile_to_snakemake(tmp_path: Path) -> None:
    proc = _run_tiny(tmp_path, "-n", "--workflow-profile", "profiles/slurm", "results/metrics.csv")
    out = proc.stdout + proc.stderr
    assert "workflow specific profile profiles/slurm" in out
    assert "profiles/default" not in out


def test_run_builds_a_target(tmp_path: Path) -> None:
    """One job for real: the tiny config's synthetic scan, from another folder."""
    _run_tiny(tmp_path, "-c1", "results/scans/tiny.laz")
    las = laspy.read(tmp_path / "results" / "scans" / "tiny.laz")
    assert las.header.point_count > 0
    assert (tmp_path / "results" / "logs" / "synthetic_scan" / "tiny.log").is_file()


def test_run_passes_snakemake_errors_through(tmp_path: Path) -> None:
    proc = cubeseg("run", "-n", "-d", str(tmp_path), "no/such/target.txt", cwd=REPO)
    assert proc.returncode != 0
    assert "no/such/target.txt" in proc.stdout + proc.stderr


def test_run_without_a_workflow_is_a_clear_error(tmp_path: Path) -> None:
    proc = cubeseg("run", "--workflow-dir", str(tmp_path), "-n")
    assert proc.returncode == 1
    assert f"--workflow-dir {tmp_path}: no Snakefile there" in proc.stderr


# ------------------------------------------------------------------------ import effects


def test_import_installs_no_warnings_filter() -> None:
    """Importing cubeseg changes no warnings filter (the third-party libraries it imports
    add their own at import: they are imported first)."""
    code = (
        "import warnings, numpy, pandas, pyarrow.parquet, zarr, laspy, scipy.spatial\n"
        "before = list(warnings.filters)\n"
        "import cubeseg, cubeseg.cli, cubeseg.io.stores, cubeseg.projection.cubemap\n"
        "assert warnings.filters == before, [f for f in warnings.filters if f not in before]\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_the_console_script_runs_in_the_jobs_environment(scan: Path) -> None:
    """``cubeseg`` is a process of its own like a workflow job: it sets the jobs' environment
    (cubeseg.memory.JOB_ENVIRONMENT) before numpy is imported, so numpy asks no huge pages."""
    from cubeseg.memory import JOB_ENVIRONMENT

    probe = (
        "import sys; from cubeseg.cli import main; rc = main(['-q', 'describe', sys.argv[1]]); "
        "from numpy._core import multiarray as m; print(rc, m._get_madvise_hugepage())"
    )
    env = {k: v for k, v in os.environ.items() if k not in JOB_ENVIRONMENT}
    proc = subprocess.run(
        [sys.executable, "-c", probe, str(scan)], env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "0 False"
