"""Self-training on held-out scans, the network alone: face IoU per variant, and under
other cameras' colours.

Takes a workflow folder where ``snakemake -c2 results/metrics.csv`` has run with the
teacher (its ``results/faces``, ``results/labeled/TEACHER`` and ``results/models``), trains
one self-trained model per variant on the ``--train`` scans' pseudo-labels
(:func:`cubeseg.segmentation.selftrain.train_selftrain`) and scores it on the ``--test``
scans, which it never saw: the face IoU of every face against the truth (``gt_mask``), as
the evaluation computes it (``cubeseg.evaluation.metrics.image_iou``), on the faces as
they are and re-coloured as other cameras would colour them (gamma 1.8, gamma 0.55, 60 %
desaturated with red/green/blue gains 1.12/1.0/0.82). Also printed: the teacher's own face
IoU and the IoU of the pseudo-labels themselves on the test scans (what the student learns
from). The truth is read only to score.

Usage::

    python benchmarks/bench_selftrain.py RUN --teacher dataset2 \\
        --train val101 val102 --test val103 val104 \\
        --variant rgb:channels=rgb --variant rgbd:channels=rgb+depth --steps 300

A variant is ``NAME:key=value,...`` over the keys of config ``selftrain`` (``channels``
takes ``+``-separated names, e.g. ``channels=rgb+depth``; ``precision=float32``). Each
model, the teacher included, is scored with its checkpoint's ``photo_tone`` applied to the
faces (after any re-colouring), as the workflow's default ``inference.tone: photo`` does;
the line of each variant ends with its training time.

``--tones`` only scores the teacher on the ``--test`` scans' faces as they are and
re-coloured, each as it is, with ``inference.tone: photo`` (the checkpoint's
``photo_tone``, or, for a checkpoint without one, the channel medians of its training set
``results/datasets/TEACHER`` at its ``train_size``) and with a fixed gamma 0.55::

    python benchmarks/bench_selftrain.py RUN --teacher dataset1 --test val101 val102 --tones
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg.evaluation.metrics import image_iou
from cubeseg.io.stores import open_faces
from cubeseg.segmentation.infer import predict_inputs, predict_with_context
from cubeseg.segmentation.inputs import face_inputs, ring_neighbours
from cubeseg.segmentation.selftrain import IGNORE, pseudo_masks, train_selftrain
from cubeseg.segmentation.tone import match_tone, photo_tone
from cubeseg.segmentation.train import load_model

#: Other cameras: name -> function of an (..., 3) uint8 image.
RECOLOUR = {
    "gamma1.8": lambda x: _gamma(x, 1.8),
    "gamma0.55": lambda x: _gamma(x, 0.55),
    "desat_warm": lambda x: _desat_warm(x),
}


def _gamma(rgb: np.ndarray, g: float) -> np.ndarray:
    return np.rint(255.0 * (rgb / 255.0) ** g).astype(np.uint8)


def _desat_warm(rgb: np.ndarray) -> np.ndarray:
    x = rgb.astype(np.float32) / 255.0
    grey = x.mean(axis=-1, keepdims=True)
    x = grey + 0.4 * (x - grey)
    x = x * np.array([1.12, 1.0, 0.82], np.float32)
    return np.rint(255.0 * np.clip(x, 0, 1)).astype(np.uint8)


def face_ious(
    model_path: Path,
    faces_zarr: Path,
    recolour: Any = None,
    tone: bool = True,
    context_px: int = 64,
) -> list[float]:
    """Face IoU of every face of a scan (the evaluation's rule), optionally re-coloured;
    ``tone``: the checkpoint's ``photo_tone`` applied (after the re-colouring), as the
    workflow's default ``inference.tone: photo`` does; ``context_px``: each face of the
    horizontal ring predicted with that many columns of its neighbours, as the default
    ``inference.context_px`` does."""
    model, settings = load_model(model_path)
    channels = tuple(settings.get("channels", ("rgb",)))
    faces = open_faces(faces_zarr, ["rgb", "point_index", "gt_mask", *channels[1:]])
    ring = ring_neighbours(faces.attrs.get("faces", ()))
    multiple = 2 ** len(settings["decoder_channels"])
    out = []
    v_n, f_n = faces["point_index"].shape[:2]
    for v in range(v_n):
        rgb = np.asarray(faces["rgb"][v])
        if recolour is not None:
            rgb = recolour(rgb)
        idx = np.asarray(faces["point_index"][v])
        if tone and settings.get("photo_tone"):  # as the infer rule's inference.tone: photo
            rgb = match_tone(rgb, idx < 0, [float(t) for t in settings["photo_tone"]])
        extra = {c: np.asarray(faces[c][v], np.float32) for c in channels[1:]}
        x = face_inputs(rgb, idx, channels, **extra)
        for f in range(f_n):
            prob = predict_with_context(
                lambda a: predict_inputs(model, a, multiple=multiple), x, f, f + 1, ring, context_px
            )[0]
            out.append(image_iou(prob, np.asarray(faces["gt_mask"][v, f]), idx[f])[0])
    return out


def _photo_target(res: Path, teacher: str) -> list[float]:
    """The teacher's ``photo_tone``, or its training set's channel medians."""
    from PIL import Image

    settings = load_model(res / "models" / f"{teacher}.pt")[1]
    if settings.get("photo_tone"):
        return [float(t) for t in settings["photo_tone"]]
    size = int(settings["train_size"])
    paths = sorted((res / "datasets" / teacher / "images").glob("*.png"))
    images = [np.asarray(Image.open(p).convert("RGB").resize((size, size))) for p in paths]
    return photo_tone(np.stack(images).transpose(0, 3, 1, 2))


def tone_table(res: Path, teacher: str, scans: list[str]) -> None:
    """The teacher's face IoU for every camera x correction (printed as Markdown rows)."""
    target = _photo_target(res, teacher)
    corrections = {
        "as they are": lambda x: x,
        "tone: photo": lambda x: match_tone(x, x.sum(axis=-1) == 0, target),
        "gamma 0.55": lambda x: _gamma(x, 0.55),
    }
    cameras = {"the scanner's camera": lambda x: x, **RECOLOUR}
    print(f"photo tone {np.round(target, 3).tolist()}")
    print("| faces | " + " | ".join(corrections) + " |")
    for cname, cam in cameras.items():
        cells = []
        for fix in corrections.values():
            ious = [
                i for s in scans
                for i in face_ious(res / "models" / f"{teacher}.pt", res / "faces" / f"{s}.zarr",
                                   lambda x, cam=cam, fix=fix: fix(cam(x)), tone=False)
            ]  # fmt: skip
            cells.append(f"{np.nanmean(ious):.3f} ({np.nanmin(ious):.3f})")
        print(f"| {cname} | " + " | ".join(cells) + " |", flush=True)


def pseudo_ious(labeled: Path | list[Path], faces_zarr: Path) -> list[float]:
    """IoU of the pseudo-labels (ignored pixels left out) against the truth, per face;
    ``labeled``: one labelled scan, or several that must agree (:func:`pseudo_masks`)."""
    masks = pseudo_masks(labeled, faces_zarr)
    faces = open_faces(faces_zarr, ["point_index", "gt_mask"])
    gt = np.asarray(faces["gt_mask"][...]) == 1
    out = []
    for v in range(masks.shape[0]):
        for f in range(masks.shape[1]):
            use = masks[v, f] != IGNORE
            pred, truth = (masks[v, f] == 1) & use, gt[v, f] & use
            union = int((pred | truth).sum())
            out.append(float((pred & truth).sum()) / union if union else float("nan"))
    return out


def _variant(text: str) -> tuple[str, dict[str, Any]]:
    name, _, rest = text.partition(":")
    settings: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        if key == "channels":
            settings[key] = value.split("+")
        elif value.lower() in ("true", "false"):
            settings[key] = value.lower() == "true"
        else:
            settings[key] = _number_or_text(value)
    return name, settings


def _number_or_text(value: str) -> int | float | str:
    """``300`` -> 300, ``1e-3`` -> 0.001, ``bfloat16`` -> ``"bfloat16"``."""
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


def _summary(values: list[float]) -> str:
    a = np.asarray(values, float)
    return f"mean {np.nanmean(a):.3f} min {np.nanmin(a):.3f} max {np.nanmax(a):.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--teacher", default="dataset2")
    ap.add_argument("--train", nargs="+", default=[])
    ap.add_argument("--test", nargs="+", required=True)
    ap.add_argument("--variant", action="append", default=[])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--recolour", action="store_true", help="also score other cameras")
    ap.add_argument("--keep", type=Path, default=None, help="folder for the checkpoints")
    ap.add_argument("--tones", action="store_true", help="only the teacher's tone table")
    ap.add_argument(
        "--also", nargs="+", type=Path, default=[],
        help="faces stores (with gt_mask) also scored, e.g. a scene scanned with another camera",
    )  # fmt: skip
    args = ap.parse_args()
    res = args.run / "results"
    if args.tones:
        tone_table(res, args.teacher, args.test)
        return
    faces = {s: res / "faces" / f"{s}.zarr" for s in args.train + args.test}
    teacher = res / "models" / f"{args.teacher}.pt"
    print(f"teacher {args.teacher}, train {args.train}, test {args.test}")
    t_ious = [i for s in args.test for i in face_ious(teacher, faces[s])]
    print(f"| teacher (photos) | {_summary(t_ious)} |")
    p_ious = [
        i for s in args.test for i in pseudo_ious(res / "labeled" / args.teacher / f"{s}.laz",
                                                  faces[s])
    ]  # fmt: skip
    print(f"| pseudo-labels of the test scans | {_summary(p_ious)} |")
    keep = args.keep or Path(tempfile.mkdtemp(prefix="selftrain-"))
    keep.mkdir(parents=True, exist_ok=True)
    for text in args.variant or ["default:"]:
        name, settings = _variant(text)
        settings.setdefault("steps", args.steps)
        out = keep / f"{name}.pt"
        t0 = time.perf_counter()
        train_selftrain(
            teacher,
            [faces[s] for s in args.train],
            [res / "labeled" / args.teacher / f"{s}.laz" for s in args.train],
            out,
            settings=settings,
            name=name,
            threads=args.threads,
        )
        seconds = time.perf_counter() - t0
        ious = [i for s in args.test for i in face_ious(out, faces[s])]
        line = f"| {name} {settings} | {_summary(ious)} | {seconds:.0f} s |"
        if args.recolour:
            for rname, fn in RECOLOUR.items():
                r = [i for s in args.test for i in face_ious(out, faces[s], fn)]
                line += f" {rname} {np.nanmean(r):.3f} |"
        for extra in args.also:
            line += f" {extra.name} {np.nanmean(face_ious(out, extra)):.3f} |"
        print(line, flush=True)


if __name__ == "__main__":
    main()
