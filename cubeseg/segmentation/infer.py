"""Stem probabilities on cube-map faces with a trained U-Net.

:func:`predict_faces` reads a faces Zarr store (``rgb`` and ``point_index``),
runs the network on every face of every view and writes a predictions Zarr
store with ``prob`` (V, F, S, S) float32, NaN where the face pixel is empty.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cubeseg.errors import ConfigError
from cubeseg.io.files import atomic_output
from cubeseg.io.stores import create_predictions, open_face_images, open_faces
from cubeseg.progress import Progress
from cubeseg.segmentation.inputs import (
    check_channels,
    face_inputs,
    ring_context,
    ring_neighbours,
)
from cubeseg.segmentation.model import torch_compute
from cubeseg.segmentation.tone import match_tone
from cubeseg.segmentation.train import load_model

__all__ = [
    "INFERENCE_SIZES",
    "predict_faces",
    "predict_images",
    "predict_inputs",
    "predict_with_context",
]

log = logging.getLogger(__name__)

#: Valid values of ``inference.size``.
INFERENCE_SIZES: tuple[str, ...] = ("native", "train")
#: Valid values of ``inference.tone``.
TONES: tuple[str, ...] = ("photo", "none")


def predict_images(
    model: torch.nn.Module,
    rgb: np.ndarray,
    *,
    size: str = "native",
    train_size: int = 224,
    multiple: int = 32,
    device: torch.device | str = "cpu",
) -> np.ndarray:
    """Stem probabilities of a batch of RGB images.

    Parameters
    ----------
    model
        U-Net returning one logit channel, in eval mode, on ``device``.
    rgb
        (B, H, W, 3) uint8.
    size
        ``native``: run at H x W, padded (edge replication) at the bottom/right
        to a multiple of ``multiple`` and cropped back. ``train``: resize to
        ``train_size`` x ``train_size`` (bilinear), run, and resize the
        probabilities back to H x W (bilinear).

    Returns
    -------
    numpy.ndarray
        (B, H, W) float32 probabilities in [0, 1].
    """
    x = face_inputs(np.asarray(rgb, dtype=np.uint8), np.zeros(np.shape(rgb)[:3], np.int8))
    return predict_inputs(
        model, x, size=size, train_size=train_size, multiple=multiple, device=device
    )


def predict_inputs(
    model: torch.nn.Module,
    inputs: np.ndarray,
    *,
    size: str = "native",
    train_size: int = 224,
    multiple: int = 32,
    device: torch.device | str = "cpu",
) -> np.ndarray:
    """Stem probabilities of a batch of network inputs (:func:`face_inputs`, (B, C, H, W)
    float32); ``size``, ``train_size`` and ``multiple`` as in :func:`predict_images`."""
    if size not in INFERENCE_SIZES:
        raise ConfigError(
            f"inference.size: unknown value {size!r}; valid ones are {list(INFERENCE_SIZES)}."
        )
    h, w = inputs.shape[2:]
    x = torch.from_numpy(np.array(inputs, dtype=np.float32)).to(device)  # a writable copy
    with torch.no_grad():
        if size == "native":
            ph, pw = (-h) % multiple, (-w) % multiple
            if ph or pw:
                x = F.pad(x, (0, pw, 0, ph), mode="replicate")
            prob = torch.sigmoid(model(x))[:, 0, :h, :w]
        else:
            x = F.interpolate(
                x, size=(train_size, train_size), mode="bilinear", align_corners=False
            )
            prob = torch.sigmoid(model(x))
            prob = F.interpolate(prob, size=(h, w), mode="bilinear", align_corners=False)[:, 0]
    return prob.clamp_(0, 1).cpu().numpy().astype(np.float32)


def predict_with_context(
    images: Callable[[np.ndarray], np.ndarray],
    x: np.ndarray,
    f0: int,
    f1: int,
    ring: Sequence[tuple[int, int] | None],
    width: int,
) -> np.ndarray:
    """Stem probabilities (f1 - f0, H, W) of faces ``f0:f1`` of one view's inputs ``x``
    ((F, C, H, W)): each face of the horizontal ring (``ring``:
    :func:`~cubeseg.segmentation.inputs.ring_neighbours`) widened by ``width`` columns of
    its neighbours (:func:`~cubeseg.segmentation.inputs.ring_context`), run through
    ``images`` (inputs (B, C, H, W') -> probabilities (B, H, W')) and cropped back; the
    other faces, and every face with ``width`` 0, alone."""
    wide = [f for f in range(f0, f1) if width and f < len(ring) and ring[f] is not None]
    alone = [f for f in range(f0, f1) if f not in wide]
    s = x.shape[-1]
    prob = np.empty((f1 - f0, *x.shape[2:]), np.float32)
    if wide:
        strips = np.stack([ring_context(x, ring[f], f, width) for f in wide])  # type: ignore[arg-type]
        prob[[f - f0 for f in wide]] = images(strips)[:, :, width : width + s]
    if alone:
        prob[[f - f0 for f in alone]] = images(x[alone])
    return prob


def _ground_flags(ground_parquet: str | os.PathLike[str], faces: Any) -> np.ndarray:
    """The ground flag of every point of the faces store's scan, from the ground file."""
    from cubeseg.io.stores import read_ground

    n_points = faces.attrs.get("n_points")
    return read_ground(ground_parquet, int(n_points) if n_points is not None else -1)[0]


@dataclass(frozen=True)
class _FacePredictor:
    """Stem probabilities of the faces of a view: ground pixels blacked out, each face of
    the horizontal ring seen with ``context`` columns of its neighbours on either side
    (:func:`~cubeseg.segmentation.inputs.ring_context`; ``size == "native"`` only), the
    mirrored faces averaged in with ``flip``, NaN at empty pixels. The network's input
    channels are the checkpoint's (``settings["channels"]``; photo-trained models: RGB
    only)."""

    model: torch.nn.Module
    size: str
    train_size: int
    multiple: int
    device: torch.device
    flip: bool
    ground: np.ndarray | None  # (N,) bool per point of the scan, or None
    channels: tuple[str, ...] = ("rgb",)
    tone: tuple[float, float, float] | None = None  # the photos' medians to match, or None
    context: int = 0

    def _images(self, x: np.ndarray) -> np.ndarray:
        prob = predict_inputs(
            self.model,
            x,
            size=self.size,
            train_size=self.train_size,
            multiple=self.multiple,
            device=self.device,
        )
        if self.flip:  # test-time augmentation: mean with the mirrored faces
            mirrored = predict_inputs(
                self.model,
                np.ascontiguousarray(x[:, :, :, ::-1]),
                size=self.size,
                train_size=self.train_size,
                multiple=self.multiple,
                device=self.device,
            )
            prob = 0.5 * (prob + mirrored[:, :, ::-1])
        return prob

    def inputs(self, faces: Any, v: int) -> tuple[np.ndarray, np.ndarray]:
        """The network's inputs of every face of view ``v`` and their empty pixels."""
        rgb = np.asarray(faces["rgb"][v])
        idx = np.asarray(faces["point_index"][v])
        extra = {name: np.asarray(faces[name][v], np.float32) for name in self.channels[1:]}
        empty = idx < 0
        if self.tone is not None:
            rgb = match_tone(rgb, empty, self.tone)
        if self.ground is not None:
            rgb = rgb.copy()
            rgb[~empty & self.ground[np.maximum(idx, 0)]] = 0
        return face_inputs(rgb, idx, self.channels, **extra), empty

    def __call__(
        self,
        x: np.ndarray,
        empty: np.ndarray,
        f0: int,
        f1: int,
        ring: Sequence[tuple[int, int] | None] = (),
    ) -> np.ndarray:
        """Faces ``f0:f1`` of a view's inputs ``x`` (:meth:`inputs`); ``ring``: each face's
        neighbours (:func:`~cubeseg.segmentation.inputs.ring_neighbours`)."""
        width = self.context if self.size == "native" else 0
        prob = predict_with_context(self._images, x, f0, f1, ring, width)
        prob[empty[f0:f1]] = np.nan
        return prob


def predict_faces(
    model_path: str | os.PathLike[str],
    faces_zarr: str | os.PathLike[str],
    out_zarr: str | os.PathLike[str],
    *,
    size: str = "native",
    batch_size: int = 4,
    threads: int = 1,
    ground_parquet: str | os.PathLike[str] | None = None,
    flip: bool = False,
    tone: str = "photo",
    context_px: int = 64,
) -> dict[str, Any]:
    """Run a trained U-Net on every face of a faces store and write ``prob``.

    Parameters
    ----------
    model_path
        Checkpoint written by :func:`cubeseg.segmentation.train.train_model`.
    faces_zarr
        Faces Zarr v3 store with ``rgb`` (V, F, S, S, 3) uint8 and ``point_index``
        (V, F, S, S) int64 (-1 = empty pixel).
    out_zarr
        Predictions Zarr v3 store, written atomically: ``prob`` (V, F, S, S) float32,
        NaN where ``point_index == -1``; attributes ``dataset``, ``model``,
        ``encoder``, ``inference_size``, ``faces``, ``yaw_offsets_deg``,
        ``face_size``, ``scan`` (see docs/segmentation.md).
    size
        ``native`` (at S, padded to a multiple of 2 ** depth) or ``train``
        (resized to the checkpoint's train_size and back).
    batch_size
        Faces per forward pass.
    threads
        CPU threads while predicting (:func:`~cubeseg.segmentation.model.torch_compute`).
    ground_parquet
        ``results/ground/{scan}.parquet`` (config ``ground.mask_faces``): pixels whose
        point is ground are set to black, the colour of a pixel without a return, before
        the network sees the face.
    flip
        Test-time augmentation (config ``inference.flip``): each face is also predicted
        mirrored left-right, and ``prob`` is the mean of the two (twice the time).
    tone
        ``photo`` (config ``inference.tone``): each face's colour channels are
        gamma-corrected onto the medians of the photos the network learnt from (the
        checkpoint's ``photo_tone``; :func:`cubeseg.segmentation.tone.match_tone`), so that
        the scanner's camera looks like the photos; a checkpoint without ``photo_tone``
        sees the faces as they are. ``none``: always as they are.
    context_px
        Config ``inference.context_px``: each face of a view's horizontal ring (px, ny,
        nx, py, or the four panorama tiles) is predicted with this many columns of its
        left and right neighbours beside it, and cropped back, so that a stem cut by the
        face's edge is seen whole (at most the face size; the top and bottom faces, and
        faces of an incomplete ring, are predicted alone; with ``size: train`` every face
        is). 0: each face alone.

    Returns
    -------
    dict
        ``n_views``, ``n_faces``, ``face_size``, ``size``, ``seconds``,
        ``seconds_per_face``, ``device``.

    Raises
    ------
    ConfigError
        Unknown ``size`` or bad ``batch_size``.
    FormatError
        Faces store without ``rgb``/``point_index`` or with inconsistent shapes;
        unreadable checkpoint.

    Notes
    -----
    Reads one view at a time (its F faces' inputs, ``F * S^2 * 4 * C`` bytes for C input
    planes) and runs ``batch_size`` faces per forward pass, each ``S + 2 * context_px``
    pixels wide: the network's activations dominate (resnet18 U-Net at 512: roughly 0.3
    GB per face on CPU, a quarter more with the default context).
    """
    if size not in INFERENCE_SIZES:
        raise ConfigError(
            f"inference.size: unknown value {size!r}; valid ones are {list(INFERENCE_SIZES)}."
        )
    if int(batch_size) < 1:
        raise ConfigError(f"inference.batch_size: got {batch_size!r}; expected an integer >= 1.")
    if tone not in TONES:
        raise ConfigError(f"inference.tone: unknown value {tone!r}; valid ones are {list(TONES)}.")
    batch_size = int(batch_size)
    src, rgb_arr, _ = open_face_images(faces_zarr)
    n_views, n_faces, s = (int(v) for v in rgb_arr.shape[:3])
    if isinstance(context_px, bool) or not isinstance(context_px, int) or context_px < 0:
        raise ConfigError(
            f"inference.context_px: got {context_px!r}; expected an integer >= 0, e.g. 64."
        )
    ring = ring_neighbours(src.attrs.get("faces", ()))
    ground = None if ground_parquet is None else _ground_flags(ground_parquet, src)

    t0 = time.perf_counter()
    with torch_compute(threads):
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        model, settings = load_model(model_path, map_location=device)
        multiple = 2 ** len(settings["decoder_channels"])
        channels = check_channels(settings.get("channels", ("rgb",)), "model channels")
        if len(channels) > 1:
            src = open_faces(faces_zarr, ["rgb", "point_index", *channels[1:]])
        with atomic_output(out_zarr, directory=True) as tmp:
            prob_arr = create_predictions(
                tmp,
                src,
                faces_zarr,
                dataset=str(settings.get("dataset", "")),
                model=str(model_path),
                encoder=str(settings["encoder"]),
                inference_size=size,
                train_size=int(settings["train_size"]),
                cubeseg_version=str(settings.get("cubeseg_version", "")),
            )
            target = settings.get("photo_tone") if tone == "photo" else None
            predict = _FacePredictor(
                model, size, int(settings["train_size"]), multiple, device, flip, ground,
                channels, None if target is None else tuple(float(t) for t in target),
                min(context_px, s),
            )  # fmt: skip
            progress = Progress(
                f"predicting {os.path.basename(os.fspath(faces_zarr))}",
                n_views * n_faces,
                unit="faces",
                logger=log,
            )
            for v in range(n_views):
                x, empty = predict.inputs(src, v)
                for f0 in range(0, n_faces, batch_size):
                    f1 = min(f0 + batch_size, n_faces)
                    prob_arr[v, f0:f1] = predict(x, empty, f0, f1, ring)
                    progress.update(f1 - f0)
            progress.close()
    seconds = time.perf_counter() - t0
    total = n_views * n_faces
    log.info(
        "predicted %d view(s) x %d face(s) of %dx%d (%s) in %.1f s",
        n_views,
        n_faces,
        s,
        s,
        size,
        seconds,
    )
    return {
        "n_views": n_views,
        "n_faces": n_faces,
        "face_size": s,
        "size": size,
        "seconds": seconds,
        "seconds_per_face": seconds / total if total else math.nan,
        "device": str(device),
    }
