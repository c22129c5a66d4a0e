"""Colour-only baseline: P(stem | RGB) from a colour histogram of the training photos.

The baseline shows how much the U-Net adds over colour alone.  It is trained
on the same photo set (``images/NNN.png`` + ``masks/NNN.png``) and writes the
same predictions Zarr as the network's ``infer`` rule, so the workflow
reprojects and evaluates it like any dataset (dataset name
:data:`BASELINE_DATASET`).

Model: RGB (uint8) is quantised to ``bins`` levels per channel; for every
colour bin the stem and non-stem pixel counts of the photos are summed, and

    P(stem | bin) = (stem + alpha * prior) / (stem + other + alpha)

with ``prior`` the share of stem pixels over all photos and ``alpha`` = 1
(additive smoothing towards the prior: colours never seen in training get
the prior, not 0.5).  Pure numpy, deterministic, one pass over the photos.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg import __version__
from cubeseg.errors import ConfigError, FormatError
from cubeseg.evaluation.iou import iou
from cubeseg.io.files import atomic_output
from cubeseg.io.stores import create_predictions, open_face_images
from cubeseg.segmentation.photos import read_photo_pair, read_photo_set

__all__ = [
    "BASELINE_DATASET",
    "BASELINE_ENCODER",
    "color_bin_index",
    "train_color_baseline",
    "load_color_baseline",
    "predict_color_baseline",
]

log = logging.getLogger(__name__)

#: Dataset name of the baseline in the predictions store and in metrics.csv.
BASELINE_DATASET = "color_baseline"
#: ``encoder`` attribute of the baseline's predictions store.
BASELINE_ENCODER = "rgb-histogram"
_ALPHA = 1.0
_FORMAT = "cubeseg-color-baseline-1"


def _check_bins(bins: int) -> int:
    if isinstance(bins, bool) or not isinstance(bins, (int, np.integer)) or not 1 <= bins <= 256:
        raise ConfigError(f"color baseline: bins must be an integer in 1..256, got {bins!r}")
    return int(bins)


def color_bin_index(rgb: np.ndarray, bins: int) -> np.ndarray:
    """Histogram bin of every pixel.

    Parameters
    ----------
    rgb
        (..., 3) uint8 colours.
    bins
        Levels per channel; channel value ``c`` falls in level ``c * bins // 256``.

    Returns
    -------
    numpy.ndarray
        (...) int64 index ``(r_level * bins + g_level) * bins + b_level`` in
        ``0 .. bins**3 - 1``.
    """
    bins = _check_bins(bins)
    rgb = np.asarray(rgb)
    if rgb.shape[-1:] != (3,):
        raise ValueError(f"rgb must end in a channel axis of 3, got shape {rgb.shape}")
    q = (rgb.astype(np.int64) * bins) >> 8
    return (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]


def _histograms(pairs: list[tuple[str, Path, Path]], bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Stem and total pixel counts per colour bin over the photo set, one photo at a time."""
    n_bins = bins**3
    stem = np.zeros(n_bins, dtype=np.int64)
    total = np.zeros(n_bins, dtype=np.int64)
    for _, image_path, mask_path in pairs:
        rgb, mask = read_photo_pair(image_path, mask_path)
        idx = color_bin_index(rgb, bins).ravel()
        total += np.bincount(idx, minlength=n_bins)
        stem += np.bincount(idx[mask.ravel()], minlength=n_bins)
    return stem, total


def train_color_baseline(
    photo_dir: str | os.PathLike[str], out_path: str | os.PathLike[str], *, bins: int = 32
) -> dict[str, Any]:
    """Fit P(stem | colour) on a photo set and save it as ``.npz``.

    Parameters
    ----------
    photo_dir
        Photo set folder with ``images/NNN.png`` (RGB) and ``masks/NNN.png``
        (L; non-zero = stem) of equal sizes.
    out_path
        Output ``.npz`` (written atomically) holding ``stem_counts``,
        ``other_counts`` (int64, (bins**3,)), ``prob`` (float32, (bins**3,)),
        ``bins``, ``alpha``, ``prior``, ``n_images``, ``format``.
    bins
        Levels per RGB channel (32 gives 32768 colour bins).

    Returns
    -------
    dict
        ``n_images``, ``n_pixels``, ``stem_fraction`` (prior), ``bins``,
        ``train_iou`` (stem-pixel IoU on the training photos at threshold 0.5).

    Notes
    -----
    One photo is in memory at a time; the histogram takes ``16 * bins**3``
    bytes (0.5 MB at 32 bins).
    """
    bins = _check_bins(bins)
    pairs = read_photo_set(photo_dir)
    stem, total = _histograms(pairs, bins)
    other = total - stem
    n_pixels = int(total.sum())
    prior = float(stem.sum()) / n_pixels if n_pixels else 0.0
    prob = ((stem + _ALPHA * prior) / (total + _ALPHA)).astype(np.float32)
    predicted = prob >= 0.5
    train_iou = iou(int(stem[predicted].sum()), int(stem.sum() + other[predicted].sum()))
    with atomic_output(out_path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(
                fh,
                format=np.array(_FORMAT),
                bins=np.int64(bins),
                alpha=np.float64(_ALPHA),
                prior=np.float64(prior),
                n_images=np.int64(len(pairs)),
                stem_counts=stem,
                other_counts=other,
                prob=prob,
            )
    summary = {
        "n_images": len(pairs),
        "n_pixels": n_pixels,
        "stem_fraction": prior,
        "bins": bins,
        "train_iou": train_iou,
    }
    log.info(
        "colour baseline: %d photos, %d pixels, stem share %.3f, %d^3 bins, training IoU %.3f -> %s",
        len(pairs),
        n_pixels,
        prior,
        bins,
        train_iou,
        out_path,
    )
    return summary


def load_color_baseline(model_path: str | os.PathLike[str]) -> tuple[np.ndarray, int]:
    """Load a saved baseline; return the (bins**3,) float32 probability table and ``bins``."""
    try:
        with np.load(model_path, allow_pickle=False) as npz:
            if "format" not in npz or str(npz["format"]) != _FORMAT:
                raise FormatError(
                    f"{model_path}: not a cubeseg colour baseline (format "
                    f"{str(npz['format']) if 'format' in npz else 'missing'}, expected {_FORMAT}); "
                    "rerun the color_baseline_train rule."
                )
            bins = int(npz["bins"])
            prob = np.asarray(npz["prob"], dtype=np.float32)
    except (OSError, ValueError) as exc:
        raise FormatError(
            f"{model_path}: cannot read the colour baseline ({exc}); expected the .npz written "
            "by train_color_baseline. Rerun the color_baseline_train rule."
        ) from exc
    if prob.shape != (bins**3,):
        raise FormatError(
            f"{model_path}: prob table has shape {prob.shape}, expected ({bins**3},) for "
            f"{bins} bins; rerun the color_baseline_train rule."
        )
    return prob, bins


def predict_color_baseline(
    model_path: str | os.PathLike[str],
    faces_zarr: str | os.PathLike[str],
    out_zarr: str | os.PathLike[str],
) -> dict[str, Any]:
    """Write the baseline's stem probability for every face pixel of a scan.

    Parameters
    ----------
    model_path
        ``.npz`` from :func:`train_color_baseline`.
    faces_zarr
        Faces store (``rgb`` (V,F,S,S,3) uint8, ``point_index`` (V,F,S,S)).
    out_zarr
        Predictions store, same format as the network's: ``prob`` (V,F,S,S)
        float32, NaN where ``point_index == -1``, chunks (1, 1, S, S);
        attributes ``dataset`` = :data:`BASELINE_DATASET`, ``model``,
        ``encoder`` = :data:`BASELINE_ENCODER`, ``inference_size`` =
        ``native``, ``faces``, ``yaw_offsets_deg``, ``face_size``, ``scan``,
        ``source_sha256`` (copied from the faces store), ``cubeseg_version``, ``bins``.

    Returns
    -------
    dict
        ``images`` (V*F), ``pixels`` (non-empty pixels), ``stem_pixels``
        (prob >= 0.5).

    Notes
    -----
    One face image (about 17 bytes per pixel of working arrays) is in memory
    at a time.  Written atomically.
    """
    table, bins = load_color_baseline(model_path)
    faces, rgb, point_index = open_face_images(faces_zarr)
    n_views, n_faces, s, _ = point_index.shape
    pixels = stem_pixels = 0
    with atomic_output(out_zarr, directory=True) as tmp:
        prob = create_predictions(
            tmp,
            faces,
            faces_zarr,
            dataset=BASELINE_DATASET,
            model=str(model_path),
            encoder=BASELINE_ENCODER,
            inference_size="native",
            cubeseg_version=__version__,
            bins=bins,
        )
        for v in range(n_views):
            for f in range(n_faces):
                p = table[color_bin_index(rgb[v, f], bins)]
                empty = np.asarray(point_index[v, f]) < 0
                p[empty] = np.nan
                prob[v, f] = p
                pixels += int(np.count_nonzero(~empty))
                stem_pixels += int(np.count_nonzero(p >= 0.5))
    log.info(
        "colour baseline: %d images, %d non-empty pixels, %d stem pixels -> %s",
        n_views * n_faces,
        pixels,
        stem_pixels,
        out_zarr,
    )
    return {"images": n_views * n_faces, "pixels": pixels, "stem_pixels": stem_pixels}
