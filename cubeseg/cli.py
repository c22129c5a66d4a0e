"""The ``cubeseg`` command: run the workflow, segment one scan, describe a file.

Three subcommands, each a thin layer over the library (``cubeseg --help``, docs/cli.md):

``cubeseg run [SNAKEMAKE ARGS...]``
    Snakemake on the repository's workflow with its default profile (``profiles/default``);
    every argument it does not know is passed to Snakemake as it is.
``cubeseg segment SCAN MODEL -o OUT.laz``
    One scan and a trained checkpoint to a labelled LAZ, through the functions the workflow's
    rules call (spherical, cubemap, infer, reproject; ground and the inventory when asked),
    with the workflow's default settings.
``cubeseg describe PATH``
    What a scan (LAS/LAZ, E57, PTX), a spherical or ground Parquet, a faces or predictions
    Zarr store or a model checkpoint holds.

The library's own errors (:class:`cubeseg.errors.CubesegError`) and missing files end the
command with their message on stderr and exit status 1, without a traceback; a wrong
command line exits with status 2 (argparse's usage message).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cubeseg import __version__
from cubeseg.errors import CubesegError
from cubeseg.memory import JOB_ENVIRONMENT

__all__ = ["describe", "main", "segment", "workflow_root"]

log = logging.getLogger("cubeseg.cli")

#: The repository (or unpacked source tree) this module was installed from, if any: the
#: folder above the package, where the workflow's Snakefile lies in a checkout.
_SOURCE_ROOT = Path(__file__).resolve().parents[1]
#: Where a Snakefile may lie, relative to a workflow's root (Snakemake's own search order).
_SNAKEFILES = ("Snakefile", "workflow/Snakefile")
#: Faces of the cube the workflow segments by default (config ``projection.faces``).
_DEFAULT_FACES = ("px", "py", "nx", "ny")
#: 1-D arrays up to this length (the coordinates: face names, views) are listed in full.
_SHOW_VALUES = 16
#: Messages that zarr gives for the ``.snakemake_timestamp`` marker Snakemake leaves in
#: directory outputs (the Zarr stores of a workflow run); ignored while describing a store.
_SNAKEMAKE_MARKER = r"Object at \.snakemake_timestamp is not recognized"


class CliError(CubesegError):
    """A command-line input that the library would not see (a missing file, a bad path)."""


# ------------------------------------------------------------------------------------- run


def workflow_root(start: str | os.PathLike[str] | None = None) -> Path:
    """The folder holding the workflow (its ``Snakefile`` and ``profiles/default``).

    ``start`` (default: the current directory) when it holds a Snakefile, else the source
    tree cubeseg was installed from (an editable install of a checkout). Raises
    :class:`CliError` naming both places when neither holds one.
    """
    here = Path(start) if start is not None else Path.cwd()
    for root in (here, _SOURCE_ROOT):
        if any((root / name).is_file() for name in _SNAKEFILES):
            return root
    raise CliError(
        f"no Snakefile found in {here} nor beside the installed package ({_SOURCE_ROOT}); "
        "run `cubeseg run` inside a clone of the cubeseg repository (or a folder deployed "
        "with snakedeploy), or pass --workflow-dir FOLDER."
    )


def run_workflow(
    snakemake_args: Sequence[str],
    *,
    workflow_dir: str | os.PathLike[str] | None = None,
) -> int:
    """Run Snakemake on the workflow in ``workflow_dir``; its exit status.

    The workflow's ``profiles/default`` is given to Snakemake as ``--workflow-profile``
    unless ``snakemake_args`` name another one. Snakemake runs as ``python -m snakemake``
    in this interpreter, in the current directory (``-d`` moves it), with
    ``snakemake_args`` as they are (``--profile``, ``-q``, ``--version`` included).
    """
    import importlib.util

    if importlib.util.find_spec("snakemake") is None:
        raise CliError(
            "cubeseg run needs Snakemake, which is not installed in this environment; "
            "install the workflow's tools with: pip install 'cubeseg[workflow]'."
        )
    if workflow_dir is None:
        root = workflow_root()
    else:
        root = Path(workflow_dir)
        if not any((root / n).is_file() for n in _SNAKEFILES):
            raise CliError(f"--workflow-dir {root}: no Snakefile there (nor workflow/Snakefile)")
    snakefile = next(root / n for n in _SNAKEFILES if (root / n).is_file())
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(snakefile)]
    args = list(snakemake_args)
    if not any(a == "--workflow-profile" or a.startswith("--workflow-profile=") for a in args):
        chosen = root / "profiles" / "default"
        if not (chosen / "config.yaml").is_file():
            raise CliError(
                f"{chosen}: no config.yaml there, so the workflow has no default profile; "
                "name one with --workflow-profile FOLDER."
            )
        cmd += ["--workflow-profile", str(chosen)]
    log.info("running: %s", " ".join(cmd + args))
    return subprocess.call(cmd + args)


# --------------------------------------------------------------------------------- segment


@contextmanager
def _work_dir(path: str | os.PathLike[str] | None) -> Iterator[Path]:
    """``path`` (created, kept) or a temporary folder removed afterwards."""
    if path is not None:
        p = Path(path)
        p.mkdir(parents=True, exist_ok=True)
        yield p
        return
    with tempfile.TemporaryDirectory(prefix="cubeseg-segment-") as tmp:
        yield Path(tmp)


def _step(name: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Run one stage, logging its name, duration and summary."""
    log.info("%s ...", name)
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    log.info("%s done in %.1f s", name, time.perf_counter() - t0)
    return out


def _require_file(path: Path, what: str) -> None:
    if not path.exists():
        raise CliError(f"{what} {path}: no such file; check the path.")


def _same_file(a: Path, b: Path) -> bool:
    """The same path, or the same file through a link (symbolic or hard)."""
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist yet
        return False


def _refuse_overwriting_inputs(inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    """Refuse, before anything is written, an output that is an input or another output."""
    for oname, opath in outputs.items():
        for iname, ipath in inputs.items():
            if _same_file(opath, ipath):
                raise CliError(
                    f"{oname} {opath} is the {iname} {ipath}: writing it would destroy the "
                    "input. Give the output another name (e.g. scan_labeled.laz)."
                )
    names = list(outputs)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if _same_file(outputs[a], outputs[b]):
                raise CliError(f"{a} and {b} are the same file {outputs[a]}; give each its own.")


@dataclass(frozen=True)
class SegmentSettings:
    """The settings of :func:`segment`, its stages' settings (the config's defaults): the
    scan's reading (``origin``, ``yaw_deg``, ``color``, ``scan_index``, ``min_range``), the
    cube faces (``face_size``, ``faces``, ``yaw_offsets_deg``), the inference's
    ``batch_size``, the reprojection's ``mode`` and ``threshold``, ``refine`` (the 3D
    refinement), ``las_classes`` (the LAS classes of ``reprojection.las_classes``), the
    ``ground`` method (None: none) and the CPU ``threads``."""

    origin: Sequence[float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    color: str = "rgb"
    scan_index: int | None = None
    min_range: float = 0.1
    face_size: int = 512
    faces: Sequence[str] = _DEFAULT_FACES
    yaw_offsets_deg: Sequence[float] = (0.0,)
    batch_size: int = 4
    mode: str = "depth"
    threshold: float = 0.5
    refine: bool = True
    las_classes: bool = True
    ground: str | None = None
    threads: int = 1


def segment(
    scan: str | os.PathLike[str],
    model: str | os.PathLike[str],
    out: str | os.PathLike[str],
    settings: SegmentSettings | None = None,
    *,
    work_dir: str | os.PathLike[str] | None = None,
    inventory: str | os.PathLike[str] | None = None,
    inventory_gpkg: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Label every point of one scan with a trained U-Net: the workflow's chain for one scan.

    The stages are the rules' own functions, with ``settings`` (:class:`SegmentSettings`;
    ``None``: the config's defaults):
    :func:`~cubeseg.projection.spherical.write_spherical`,
    :func:`~cubeseg.projection.cubemap.write_faces`,
    :func:`~cubeseg.pointcloud.ground.write_ground` (only with ``settings.ground``),
    :func:`~cubeseg.segmentation.infer.predict_faces`,
    :func:`~cubeseg.projection.reproject.label_scan` (ground never stem when
    ``settings.ground`` is given; the 3D refinement unless ``settings.refine`` is False; the
    LAS classes of ``reprojection.las_classes``, on by default, unless
    ``settings.las_classes`` is False) and
    :func:`~cubeseg.inventory.inventory.write_inventory` (only with ``inventory``, which
    needs a ground method: ``csf`` is used when ``settings.ground`` is None).

    The intermediate files (spherical Parquet, faces and predictions stores, ground
    Parquet) go to ``work_dir`` and stay there, or to a temporary folder removed at the end.

    Returns a summary: the path of each output and each stage's own summary.
    """
    cfg = SegmentSettings() if settings is None else settings
    ground = cfg.ground
    scan, model, out = Path(scan), Path(model), Path(out)
    _require_file(scan, "scan")
    _require_file(model, "model checkpoint")
    _refuse_overwriting_inputs(
        {"scan": scan, "model checkpoint": model},
        {
            "output": out,
            **({} if inventory is None else {"inventory": Path(inventory)}),
            **({} if inventory_gpkg is None else {"inventory GeoPackage": Path(inventory_gpkg)}),
        },
    )
    if inventory is not None and ground is None:
        ground = "csf"
    if ground == "none":
        if inventory is not None:
            raise CliError("--inventory needs the ground (--ground csf or class2), not none")
        ground = None
    from cubeseg.io.lasout import LAS_CLASSES
    from cubeseg.pointcloud.ground import write_ground
    from cubeseg.projection.cubemap import write_faces
    from cubeseg.projection.reproject import ReprojectSettings, label_scan
    from cubeseg.projection.spherical import SphericalSettings, write_spherical
    from cubeseg.segmentation.infer import predict_faces

    summary: dict[str, Any] = {"scan": str(scan), "model": str(model), "out": str(out)}
    out.parent.mkdir(parents=True, exist_ok=True)
    with _work_dir(work_dir) as work:
        name = scan.stem
        parquet = work / f"{name}.parquet"
        faces_zarr = work / f"{name}.faces.zarr"
        pred_zarr = work / f"{name}.predictions.zarr"
        ground_parquet = work / f"{name}.ground.parquet" if ground else None
        summary["spherical"] = _step(
            "spherical", write_spherical, scan, parquet,
            SphericalSettings(origin=list(cfg.origin), yaw_deg=cfg.yaw_deg, color=cfg.color,
                              scan_index=cfg.scan_index, min_range=cfg.min_range),
            scan_name=name, threads=cfg.threads,
        )  # fmt: skip
        summary["cubemap"] = _step(
            "cubemap", write_faces, parquet, faces_zarr, face_size=cfg.face_size,
            faces=list(cfg.faces), yaw_offsets_deg=list(cfg.yaw_offsets_deg),
        )  # fmt: skip
        if ground_parquet is not None:
            summary["ground"] = _step(
                "ground", write_ground, parquet, ground_parquet,
                scan_path=scan if ground == "class2" else None, method=ground,
            )  # fmt: skip
        summary["infer"] = _step(
            "infer", predict_faces, model, faces_zarr, pred_zarr, batch_size=cfg.batch_size,
            threads=cfg.threads,
        )  # fmt: skip
        reprojection = ReprojectSettings(
            mode=cfg.mode, threshold=cfg.threshold, forbid_ground=ground_parquet is not None,
            refinement={} if cfg.refine else None,
            las_classes=LAS_CLASSES if cfg.las_classes else None,
        )  # fmt: skip
        summary["reproject"] = _step(
            "reproject", label_scan, parquet, faces_zarr, pred_zarr, scan, out, reprojection,
            scan_index=cfg.scan_index, ground_parquet=ground_parquet,
        )  # fmt: skip
        if inventory is not None:
            from cubeseg.inventory.inventory import write_inventory

            assert ground_parquet is not None
            summary["inventory"] = _step(
                "inventory", write_inventory, out, ground_parquet, parquet, Path(inventory),
                Path(inventory_gpkg) if inventory_gpkg is not None else None,
            )  # fmt: skip
        if work_dir is not None:
            summary["work_dir"] = str(work)
    return summary


# -------------------------------------------------------------------------------- describe


def _describe_scan(path: Path) -> dict[str, Any]:
    from cubeseg.errors import MissingColorError
    from cubeseg.io.formats import format_of
    from cubeseg.io.source import count_scans, open_scan

    n_scans = count_scans(path)
    scans = []
    for i in range(n_scans):
        try:
            src = open_scan(path, scan_index=i)
        except MissingColorError:
            src = open_scan(path, scan_index=i, color="intensity")
        scans.append(
            {
                "scan_index": src.scan_index,
                "points": src.n_points,
                "colour": src.has_color,
                "ground_truth": src.has_ground_truth,
                "fields": list(src.fields),
                "pose": src.pose,
            }
        )
    fmt = format_of(path)
    info: dict[str, Any] = {"kind": "scan", "format": {"las": "LAS/LAZ", "e57": "E57",
                                                        "ptx": "PTX"}[fmt]}  # fmt: skip
    if fmt == "las":  # every dimension, the labels of a labelled LAZ included
        from cubeseg.io.lasout import labeled_dimensions

        info["dimensions"] = sorted(labeled_dimensions(path))
    info["scans"] = scans
    return info


def _describe_parquet(path: Path) -> dict[str, Any]:
    from cubeseg.io.stores import open_spherical

    sph = open_spherical(path, columns=())
    names = sph.names
    schema = sph.parquet.schema_arrow
    info: dict[str, Any] = {
        "kind": "spherical" if {"x", "y", "z", "range"} <= set(names) else "parquet",
        "rows": sph.n_points,
        "row_groups": sph.parquet.metadata.num_row_groups,
        "columns": {n: str(schema.field(n).type) for n in names},
    }
    if {"ground", "height_m"} <= set(names):
        info["kind"] = "ground"
    if sph.metadata:
        info["metadata"] = dict(sph.metadata)
    return info


def _describe_zarr(path: Path) -> dict[str, Any]:
    from cubeseg.io.stores import open_faces, open_predictions, zarr_contents

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_SNAKEMAKE_MARKER)
        try:
            store = zarr_contents(path, show_values=_SHOW_VALUES, ignore_warning=_SNAKEMAKE_MARKER)
        except Exception as exc:  # noqa: BLE001 - zarr raises several kinds
            raise CliError(f"{path}: cannot be opened as a Zarr group ({exc})") from exc
        if "prob" in store["names"]:
            kind = "predictions"
            open_predictions(path)  # validates; FormatError names the problem
        elif "rgb" in store["names"]:
            kind = "faces"
            open_faces(path, arrays=("rgb",))
        else:
            kind = "zarr"
    return {"kind": kind, "zarr_format": store["zarr_format"], "arrays": store["arrays"],
            "attributes": store["attributes"]}  # fmt: skip


def _describe_checkpoint(path: Path) -> dict[str, Any]:
    from cubeseg.segmentation.train import load_model

    model, settings = load_model(path)
    keep = ("arch", "encoder", "encoder_weights", "decoder_channels", "train_size", "epochs",
            "best_epoch", "batch_size", "learning_rate", "dataset", "n_train", "n_val",
            "final_train_loss", "final_val_iou", "device", "seconds", "cubeseg_version")  # fmt: skip
    info: dict[str, Any] = {"kind": "checkpoint"}
    info.update({k: settings[k] for k in keep if k in settings})
    info["parameters"] = int(sum(p.numel() for p in model.parameters()))
    return info


def describe(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What a cubeseg file holds, as a JSON-ready dict with ``kind`` and ``path``.

    Scans (``.las``, ``.laz``, ``.e57``, ``.ptx``: points, colour, fields, pose per scan),
    Parquet files (spherical or ground: rows, columns, ``cubeseg.*`` metadata), Zarr stores
    (faces or predictions: arrays with shape, dtype, chunks and dimension names; attributes)
    and model checkpoints (``.pt``: the recipe and the chosen epoch). Each file is opened
    through its owner in ``cubeseg.io`` or ``cubeseg.segmentation``, so a malformed one gives
    that module's error.
    """
    from cubeseg.io.formats import SCAN_SUFFIXES

    p = Path(path)
    if not p.exists():
        raise CliError(f"{p}: no such file or folder; check the path.")
    suffix = p.suffix.lower()
    if suffix in SCAN_SUFFIXES:
        info = _describe_scan(p)
    elif suffix == ".parquet":
        info = _describe_parquet(p)
    elif suffix == ".zarr" or (p / "zarr.json").is_file():
        info = _describe_zarr(p)
    elif suffix in (".pt", ".pth"):
        info = _describe_checkpoint(p)
    else:
        raise CliError(
            f"{p}: cannot tell what it is from its name; describe knows scans "
            f"({', '.join(sorted(SCAN_SUFFIXES))}), Parquet files (.parquet), Zarr stores "
            "(.zarr) and model checkpoints (.pt)."
        )
    return {"path": str(p), **info}


def _print_tree(value: Any, indent: int = 0) -> None:
    pad = "  " * indent
    if isinstance(value, dict):
        for k, v in value.items():
            if isinstance(v, dict) and v:
                print(f"{pad}{k}:")
                _print_tree(v, indent + 1)
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                print(f"{pad}{k}:")
                for item in v:
                    print(f"{pad}  -")
                    _print_tree(item, indent + 2)
            else:
                print(f"{pad}{k}: {_scalar(v)}")
    else:
        print(f"{pad}{_scalar(value)}")


def _scalar(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    if isinstance(v, dict):
        return json.dumps(v)
    if isinstance(v, float):
        return f"{v:.6g}"
    return "null" if v is None else str(v)


# -------------------------------------------------------------------------------- argparse


def build_parser() -> argparse.ArgumentParser:
    """The ``cubeseg`` argument parser (subcommands ``run``, ``segment``, ``describe``)."""
    parser = argparse.ArgumentParser(
        prog="cubeseg",
        description="Segment coloured terrestrial laser scans by cube-map projection and "
        "U-Nets (README.md, docs/cli.md).",
    )
    parser.add_argument("--version", action="version", version=f"cubeseg {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", help="print warnings and errors only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_run_parser(sub)
    _add_segment_parser(sub)
    _add_describe_parser(sub)
    return parser


def _add_run_parser(sub: Any) -> None:
    run = sub.add_parser(
        "run",
        help="run the Snakemake workflow with the default profile",
        description="Run the workflow: Snakemake with the repository's Snakefile and "
        "profiles/default (cores: all; failed jobs' logs shown). Every other argument goes "
        "to Snakemake unchanged, e.g. `cubeseg run -n`, `cubeseg run results/metrics.csv`, "
        "`cubeseg run --configfile config/test.yaml --replace-workflow-config`; "
        "`--workflow-profile FOLDER` replaces profiles/default (e.g. profiles/slurm).",
        epilog="Needs Snakemake: pip install 'cubeseg[workflow]'.",
        allow_abbrev=False,
    )
    run.add_argument(
        "--workflow-dir", metavar="FOLDER",
        help="folder holding the Snakefile (default: the current folder if it holds one, "
        "else the checkout cubeseg was installed from)",
    )  # fmt: skip


def _add_segment_parser(sub: Any) -> None:
    seg = sub.add_parser(
        "segment",
        help="label one scan with a trained model (labelled LAZ)",
        description="Label every point of one scan with a trained U-Net checkpoint "
        "(results/models/*.pt): spherical coordinates, cube faces, inference and "
        "reprojection with the workflow's default settings, as the rules spherical, "
        "cubemap, infer and reproject do. The output keeps every input point and field and "
        "adds the labels (docs/reprojection.md).",
    )
    seg.add_argument("scan", help="scan file: .las, .laz, .e57 or .ptx")
    seg.add_argument("model", help="trained checkpoint (.pt, written by the train rule)")
    seg.add_argument("-o", "--output", required=True, metavar="OUT.laz",
                     help="labelled scan to write (.laz or .las)")  # fmt: skip
    seg.add_argument(
        "--ground", choices=("csf", "class2", "none"), default=None,
        help="classify the ground first (csf: cloth simulation filter; class2: the scan's "
        "LAS class 2); ground points are then never stem and the refinement uses heights "
        "above ground (default: no ground step, or csf with --inventory)",
    )  # fmt: skip
    seg.add_argument("--inventory", metavar="OUT.csv",
                     help="also write the tree inventory (positions, DBH) as CSV")  # fmt: skip
    seg.add_argument("--inventory-gpkg", metavar="OUT.gpkg",
                     help="and as a GeoPackage (with --inventory)")  # fmt: skip
    seg.add_argument("--work-dir", metavar="FOLDER",
                     help="keep the intermediate files there (default: a temporary folder, "
                     "removed at the end)")  # fmt: skip
    g = seg.add_argument_group("scan reading (config scans.NAME)")
    g.add_argument("--origin", type=float, nargs=3, default=[0.0, 0.0, 0.0],
                   metavar=("X", "Y", "Z"),
                   help="scanner position in the file's coordinates (default: 0 0 0)")  # fmt: skip
    g.add_argument("--yaw-deg", type=float, default=0.0,
                   help="scanner heading in degrees (default: 0)")  # fmt: skip
    g.add_argument("--color", choices=("rgb", "intensity"), default="rgb",
                   help="colour of the faces: the scan's RGB, or grey from intensity")  # fmt: skip
    g.add_argument("--scan-index", type=int, default=None,
                   help="which scan of a multi-scan E57/PTX file")  # fmt: skip
    g.add_argument("--min-range", type=float, default=0.1,
                   help="points nearer than this (m) are not projected (default: 0.1)")  # fmt: skip
    g = seg.add_argument_group("projection and inference (config projection, inference)")
    g.add_argument("--face-size", type=int, default=512,
                   help="cube face size in pixels (default: 512)")  # fmt: skip
    g.add_argument("--faces", nargs="+", default=list(_DEFAULT_FACES), metavar="FACE",
                   help="cube faces to segment (default: px py nx ny)")  # fmt: skip
    g.add_argument("--batch-size", type=int, default=4,
                   help="faces per inference batch (default: 4)")  # fmt: skip
    g = seg.add_argument_group("labels (config reprojection, refinement)")
    g.add_argument("--mode", choices=("depth", "pixel"), default="depth",
                   help="depth: points near each pixel's nearest range take its label; "
                   "pixel: every point of a pixel (the paper) (default: depth)")  # fmt: skip
    g.add_argument("--threshold", type=float, default=0.5,
                   help="stem probability threshold (default: 0.5)")  # fmt: skip
    g.add_argument(
        "--no-refine",
        action="store_true",
        help="skip the 3D refinement of the stem instances (docs/refinement.md)",
    )
    g.add_argument(
        "--keep-classification",
        action="store_true",
        help="leave the LAS classification as in the scan (default: ground 2 with --ground, "
        "stems 64, or 5 in point formats 0-5, others 1; the scan's classes kept in "
        "source_classification; docs/reprojection.md)",
    )
    seg.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                     help="threads for reading and inference (default: all CPUs)")  # fmt: skip


def _add_describe_parser(sub: Any) -> None:
    desc = sub.add_parser(
        "describe",
        help="print what a scan, Parquet, Zarr store or checkpoint holds",
        description="Print what a file holds: a scan (.las/.laz/.e57/.ptx: points, "
        "colour, fields, pose per scan), a spherical or ground Parquet (rows, columns, "
        "metadata), a faces or predictions Zarr store (arrays, dimensions, attributes) or "
        "a model checkpoint (.pt: encoder, training recipe, chosen epoch).",
    )
    desc.add_argument("path", help="the file or store to describe")
    desc.add_argument("--json", action="store_true", help="print JSON instead of text")


def _run_segment(args: argparse.Namespace) -> int:
    settings = SegmentSettings(
        origin=args.origin, yaw_deg=args.yaw_deg, color=args.color, scan_index=args.scan_index,
        min_range=args.min_range, face_size=args.face_size, faces=args.faces,
        batch_size=args.batch_size, mode=args.mode, threshold=args.threshold,
        refine=not args.no_refine, las_classes=not args.keep_classification, ground=args.ground,
        threads=args.threads,
    )  # fmt: skip
    summary = segment(
        args.scan, args.model, args.output, settings, work_dir=args.work_dir,
        inventory=args.inventory, inventory_gpkg=args.inventory_gpkg,
    )  # fmt: skip
    rep = summary["reproject"]
    print(f"wrote {summary['out']}", *(f"{k}={v}" for k, v in rep.items() if k != "out"))
    if "inventory" in summary:
        print(f"wrote {args.inventory}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cubeseg`` console script; returns the exit status."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra and args.command != "run":
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    logging.basicConfig(
        level=logging.WARNING if args.quiet else logging.INFO,
        format="%(asctime)s %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    # a process of its own, like a workflow job: the jobs' environment (numpy, not imported
    # yet, then asks no transparent huge pages; `run` hands it on to Snakemake)
    for name, value in JOB_ENVIRONMENT.items():
        os.environ.setdefault(name, value)
    try:
        if args.command == "run":
            return run_workflow(extra, workflow_dir=args.workflow_dir)
        if args.command == "segment":
            return _run_segment(args)
        info = describe(args.path)
        if args.json:
            print(json.dumps(info, indent=2, default=str))
        else:
            _print_tree(info)
        return 0
    except (CubesegError, FileNotFoundError) as exc:
        print(f"cubeseg {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # the reader went away (`cubeseg describe ... | head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":  # pragma: no cover - python -m cubeseg.cli
    sys.exit(main())
