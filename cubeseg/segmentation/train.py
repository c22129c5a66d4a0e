"""Training the stem U-Net on a training set written by :mod:`cubeseg.segmentation.dataset`.

Recipe (paper section 2.2, with CPU-sized defaults): images and masks resized
to ``train_size`` x ``train_size`` (bilinear; masks thresholded at 0.5), RGB
in [0, 1] normalised with ImageNet mean/std, loss = binary cross-entropy on
the logits + soft Dice loss ``1 - (2 sum(p t) + 1) / (sum(p) + sum(t) + 1)``
over the batch, Adam, no learning-rate schedule. The validation split is by
source photo: ``val_fraction`` of the photos (at least one when
``val_fraction > 0`` and there are two or more photos) are held out with all
their augmented copies; validation uses only their unaugmented originals, so
an augmented and a plain training set of the same photos and seed are
validated on the same images.

The checkpoint keeps the weights of the epoch with the best validation IoU
(``settings["best_epoch"]``; the first of equal ones), or of the last epoch
when there is no validation set: with few epochs and no learning-rate schedule
the validation IoU of consecutive epochs can differ a lot.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import random
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

import cubeseg
from cubeseg.errors import ConfigError, FormatError, PhotoSetError
from cubeseg.evaluation.iou import iou
from cubeseg.io.files import atomic_output
from cubeseg.progress import Progress
from cubeseg.segmentation.augment import check_scan_augment, scan_like_batch
from cubeseg.segmentation.model import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    PRECISIONS,
    create_model,
    normalize,
    torch_compute,
    training_dtype,
)
from cubeseg.segmentation.tone import photo_tone

__all__ = [
    "LOG_COLUMNS",
    "TrainSettings",
    "dice_bce_loss",
    "load_model",
    "load_training_set",
    "network_settings",
    "train_model",
]

log = logging.getLogger(__name__)

#: Columns of the per-epoch training log CSV.
LOG_COLUMNS: tuple[str, ...] = ("epoch", "train_loss", "val_loss", "val_iou", "seconds")


def dice_bce_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """BCE-with-logits + soft Dice loss (smoothing 1) of a batch; target in {0, 1}."""
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum()
    dice = 1.0 - (2.0 * inter + 1.0) / (p.sum() + target.sum() + 1.0)
    return bce + dice


def _resize_pair(image: Path, mask: Path, size: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        with Image.open(image) as im:
            rgb = np.asarray(im.convert("RGB").resize((size, size), Image.BILINEAR))
        with Image.open(mask) as im:
            m = np.asarray(im.convert("L")) != 0
    except OSError as exc:
        raise PhotoSetError(
            f"training set: cannot read {str(image)!r} or {str(mask)!r} ({exc}); rebuild the "
            "training set with cubeseg.segmentation.dataset.build_dataset."
        ) from exc
    m_img = Image.fromarray(m.astype(np.uint8) * 255).resize((size, size), Image.BILINEAR)
    return rgb.transpose(2, 0, 1).copy(), (np.asarray(m_img) >= 128)[None].astype(np.uint8)


def load_training_set(
    dataset_dir: str | os.PathLike[str], train_size: int
) -> tuple[torch.Tensor, torch.Tensor, list[dict[str, str]]]:
    """Read a training set into memory at ``train_size``.

    Returns
    -------
    images : torch.Tensor
        (N, 3, T, T) uint8 RGB.
    masks : torch.Tensor
        (N, 1, T, T) uint8, 1 = stem.
    rows : list of dict
        The manifest rows (``stem``, ``source_image``, ``flip``, ``brightness_gamma``,
        ``saturation_gamma``); without a manifest every image is its own source.

    Notes
    -----
    Memory: 4 * N * T * T bytes (900 images at 224: 181 MB).
    """
    root = Path(dataset_dir)
    manifest = root / "manifest.csv"
    if manifest.is_file():
        with open(manifest, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
        missing = {"stem", "source_image"} - set(rows[0] if rows else {"stem", "source_image"})
        if missing:
            raise FormatError(
                f"training set: {str(manifest)!r} lacks column(s) {sorted(missing)}; expected "
                "stem, source_image, flip, brightness_gamma, saturation_gamma."
            )
    else:
        if not (root / "images").is_dir():
            raise PhotoSetError(
                f"training set {str(root)!r}: no manifest.csv and no images/ folder; build it "
                "with cubeseg.segmentation.dataset.build_dataset."
            )
        rows = [
            {"stem": p.stem, "source_image": p.name, "flip": "0"}
            for p in sorted((root / "images").glob("*.png"))
        ]
        log.warning("training set %s has no manifest.csv; every image is its own source", root)
    if not rows:
        raise PhotoSetError(
            f"training set {str(root)!r} holds no image; build it from a non-empty photo set."
        )
    n = len(rows)
    images = np.empty((n, 3, train_size, train_size), np.uint8)
    masks = np.empty((n, 1, train_size, train_size), np.uint8)
    for i, row in enumerate(rows):
        img, msk = root / "images" / f"{row['stem']}.png", root / "masks" / f"{row['stem']}.png"
        images[i], masks[i] = _resize_pair(img, msk, train_size)
    return torch.from_numpy(images), torch.from_numpy(masks), rows


def _is_original(row: dict[str, str]) -> bool:
    def one(key: str) -> bool:
        return abs(float(row.get(key) or 1.0) - 1.0) < 1e-9

    return int(row.get("flip") or 0) == 0 and one("brightness_gamma") and one("saturation_gamma")


def _split(
    rows: list[dict[str, str]], val_fraction: float, seed: int
) -> tuple[list[int], list[int], list[str]]:
    sources = sorted({r["source_image"] for r in rows})
    n_val = int(round(val_fraction * len(sources)))
    if val_fraction > 0 and len(sources) >= 2:
        n_val = max(n_val, 1)
    n_val = min(n_val, len(sources) - 1)
    order = np.random.default_rng(seed).permutation(len(sources))
    val_sources = {sources[i] for i in order[:n_val]}
    train_idx = [i for i, r in enumerate(rows) if r["source_image"] not in val_sources]
    val_idx = [
        i for i, r in enumerate(rows) if r["source_image"] in val_sources and _is_original(r)
    ]
    if val_sources and not val_idx:  # no marked original: validate on every copy
        val_idx = [i for i, r in enumerate(rows) if r["source_image"] in val_sources]
    return train_idx, val_idx, sorted(val_sources)


def _write_curve(history: list[dict[str, float]], path: Path, title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], "o-", label="train loss")
    ax.plot(ep, [h["val_loss"] for h in history], "s-", label="val loss")
    ax.set_xlabel("epoch")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("loss (BCE + Dice)")
    if all(h["train_loss"] > 0 and not h["val_loss"] <= 0 for h in history):
        ax.set_yscale("log")
    ax2 = ax.twinx()
    ax2.plot(ep, [h["val_iou"] for h in history], "^--", color="tab:green", label="val IoU")
    ax2.set_ylabel("val IoU")
    ax2.set_ylim(0, 1)
    lines = ax.get_lines() + ax2.get_lines()
    ax.legend(lines, [ln.get_label() for ln in lines], loc="best")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, format="png")


def _evaluate(
    model: torch.nn.Module,
    images: torch.Tensor,
    masks: torch.Tensor,
    idx: list[int],
    batch_size: int,
    device: torch.device,
) -> tuple[float, float]:
    if not idx:
        return math.nan, math.nan
    model.eval()
    total, inter, union = 0.0, 0, 0
    with torch.no_grad():
        for start in range(0, len(idx), batch_size):
            b = idx[start : start + batch_size]
            x = normalize(images[b].to(device).float() / 255.0)
            y = masks[b].to(device).float()
            logits = model(x)
            total += float(dice_bce_loss(logits, y)) * len(b)
            pred = logits >= 0
            truth = y >= 0.5
            inter += int((pred & truth).sum())
            union += int((pred | truth).sum())
    return total / len(idx), iou(inter, union)


@dataclass(frozen=True)
class TrainSettings:
    """The settings of one training (config ``model``; see :func:`train_model`):
    :meth:`from_config` checks them.

    Attributes
    ----------
    encoder, encoder_weights, decoder_channels
        Passed to :func:`cubeseg.segmentation.model.create_model`.
    train_size
        Side of the square training images; a multiple of ``2 ** len(decoder_channels)``.
    epochs, batch_size, learning_rate
        Passes over the training images, images per Adam step, Adam step size.
    val_fraction
        Share of source photos held out for validation (0: none; val columns NaN).
    seed
        Seeds the weight initialisation, the split and the batch order.
    precision
        ``float32`` (the default): the training steps in float32. ``bfloat16``: the forward
        pass autocast to bfloat16 (the weights, their gradients and the loss stay float32)
        in the channels-last layout; ``auto``: bfloat16 where the device computes it
        natively (:func:`~cubeseg.segmentation.model.native_bfloat16`), else float32. The
        validation and the checkpoint are float32 either way.
    scan_augment
        Scan-like augmentations drawn anew for every training image of every epoch
        (:mod:`cubeseg.segmentation.augment`, config ``model.scan_augment``), or ``None``. With a
        ``zoom`` the training set is held at twice ``train_size``, so that zoomed crops
        keep their detail; validation always sees the plain images at ``train_size``.
    """

    encoder: str = "resnet18"
    encoder_weights: str | None = None
    decoder_channels: tuple[int, ...] = (256, 128, 64, 32, 16)
    train_size: int = 224
    epochs: int = 4
    batch_size: int = 8
    learning_rate: float = 0.001
    val_fraction: float = 0.1
    seed: int = 0
    precision: str = "float32"
    scan_augment: dict[str, Any] | None = None

    @classmethod
    def from_config(cls, settings: Mapping[str, Any]) -> TrainSettings:
        """The settings of config ``model`` (the defaults where a key is missing; an unknown
        key raises TypeError), checked (:class:`ConfigError` naming the key), their types
        fixed."""
        return _check_settings(**{**asdict(cls()), **settings})

    @property
    def load_size(self) -> int:
        """Side at which the training set is held: twice ``train_size`` with a zoom."""
        zoom = self.scan_augment is not None and self.scan_augment["zoom"] is not None
        return 2 * self.train_size if zoom else self.train_size


def _check_settings(
    *,
    encoder: str,
    encoder_weights: str | None,
    decoder_channels: tuple[int, ...] | list[int],
    train_size: int,
    epochs: int,
    batch_size: int,
    learning_rate: float,
    val_fraction: float,
    seed: int,
    precision: str,
    scan_augment: Mapping[str, Any] | None,
) -> TrainSettings:
    """Check the settings (:class:`ConfigError` naming the key) and fix their types."""
    depth = len(list(decoder_channels))
    multiple = 2 ** max(depth, 1)
    if int(train_size) < multiple or int(train_size) % multiple:
        raise ConfigError(
            f"model.train_size: {train_size} is not a positive multiple of {multiple} "
            f"(2 ** number of decoder blocks); use e.g. 224."
        )
    for key, value, ok in (
        ("epochs", epochs, int(epochs) >= 1),
        ("batch_size", batch_size, int(batch_size) >= 1),
        ("learning_rate", learning_rate, float(learning_rate) > 0),
        ("val_fraction", val_fraction, 0 <= float(val_fraction) < 1),
    ):
        if not ok:
            raise ConfigError(
                f"model.{key}: got {value!r}; expected epochs >= 1, batch_size >= 1, "
                "learning_rate > 0, 0 <= val_fraction < 1."
            )
    if precision not in PRECISIONS:
        raise ConfigError(
            f"model.precision: got {precision!r}; expected one of {', '.join(PRECISIONS)}"
        )
    return TrainSettings(
        encoder=str(encoder),
        encoder_weights=None if encoder_weights is None else str(encoder_weights),
        decoder_channels=tuple(int(c) for c in decoder_channels),
        train_size=int(train_size),
        epochs=int(epochs),
        batch_size=int(batch_size),
        learning_rate=float(learning_rate),
        val_fraction=float(val_fraction),
        seed=int(seed),
        precision=str(precision),
        scan_augment=check_scan_augment(scan_augment),
    )


def _seed_everything(seed: int) -> torch.device:
    """Seed Python's, numpy's and torch's global RNGs, make cuDNN deterministic; the device."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - seeds code using the global RNG
    torch.manual_seed(seed)
    torch.backends.cudnn.benchmark = False
    torch.backends.cudnn.deterministic = True
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@dataclass
class _Data:
    """The training set in memory and its split by source photo."""

    images: torch.Tensor  # (N, 3, L, L) uint8 at the load size
    masks: torch.Tensor  # (N, 1, L, L) uint8
    val_images: torch.Tensor  # (N, 3, T, T) uint8 at train_size (the same tensor when L == T)
    val_masks: torch.Tensor  # (N, 1, T, T) uint8
    train_idx: list[int]
    val_idx: list[int]
    val_sources: list[str]


def _load_split(
    dataset_dir: str | os.PathLike[str], cfg: TrainSettings, device: torch.device
) -> _Data:
    """Load the training set at the load size, its validation copies at ``train_size``, split."""
    t_load = time.perf_counter()
    images, masks, rows = load_training_set(dataset_dir, cfg.load_size)
    val_images, val_masks = images, masks
    if cfg.load_size != cfg.train_size:
        size = (cfg.train_size, cfg.train_size)
        val_images = F.interpolate(images.float(), size=size, mode="area").round().to(torch.uint8)
        val_masks = (F.interpolate(masks.float(), size=size, mode="area") >= 0.5).to(torch.uint8)
    train_idx, val_idx, val_sources = _split(rows, cfg.val_fraction, cfg.seed)
    log.info(
        "training set %s: %d images (%d train, %d val from %d held-out photos), "
        "loaded in %.1f s; device %s, %d thread(s)",
        dataset_dir,
        len(rows),
        len(train_idx),
        len(val_idx),
        len(val_sources),
        time.perf_counter() - t_load,
        device,
        torch.get_num_threads(),
    )
    return _Data(images, masks, val_images, val_masks, train_idx, val_idx, val_sources)


@dataclass
class _Fit:
    """What the epochs leave: the log, the chosen weights and the time they took."""

    history: list[dict[str, float]]
    best_state: dict[str, torch.Tensor]
    best_epoch: int
    best_val_iou: float  # NaN without a validation IoU (the last epoch's weights are kept)
    seconds: float
    dtype: torch.dtype = torch.float32  # what the training steps ran in


def _batches(train_idx: list[int], batch_size: int, gen: torch.Generator) -> list[list[int]]:
    """One epoch's batches in a seeded random order; a last batch of one is dropped."""
    perm = torch.randperm(len(train_idx), generator=gen).tolist()
    batches = [
        [train_idx[j] for j in perm[s : s + batch_size]] for s in range(0, len(perm), batch_size)
    ]
    if len(batches) > 1 and len(batches[-1]) == 1:
        batches.pop()  # a batch of one breaks BatchNorm at small sizes
    return batches


def _train_epoch(
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    data: _Data,
    batches: list[list[int]],
    cfg: TrainSettings,
    aug_rng: np.random.Generator,
    device: torch.device,
    epoch: int = 1,
    dtype: torch.dtype = torch.float32,
) -> float:
    """One pass of Adam steps over the batches, the forward pass autocast to ``dtype``
    (channels-last inputs) unless it is float32; the mean training loss per image
    (progress per batch in the log, and on a terminal as a bar)."""
    model.train()
    low = dtype != torch.float32
    running, seen = 0.0, 0
    progress = Progress(f"epoch {epoch}/{cfg.epochs}", len(batches), unit="batches", logger=log)
    for b in batches:
        if cfg.scan_augment is not None:
            xa, ya = scan_like_batch(
                data.images[b], data.masks[b], aug_rng, cfg.scan_augment, cfg.train_size
            )
            x, y = normalize(xa.to(device)), ya.to(device)
        else:
            x = normalize(data.images[b].to(device).float() / 255.0)
            y = data.masks[b].to(device).float()
        if low:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=low):
            logits = model(x)
        loss = dice_bce_loss(logits.float(), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        running += loss.item() * len(b)
        seen += len(b)
        progress.update(note=f"train loss {running / seen:.4f}")
    progress.close()
    return running / max(seen, 1)


def _fit(model: torch.nn.Module, data: _Data, cfg: TrainSettings, device: torch.device) -> _Fit:
    """Train for ``cfg.epochs`` epochs, validating after each; keep the best epoch's weights."""
    dtype = training_dtype(cfg.precision, device)
    if dtype == torch.float32:
        model.to(device)
    else:  # oneDNN's bfloat16 convolutions take channels-last tensors without a copy
        model.to(device, memory_format=torch.channels_last)
        log.info("training in %s on %s", str(dtype).removeprefix("torch."), device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    gen = torch.Generator().manual_seed(cfg.seed)
    aug_rng = np.random.default_rng([cfg.seed, 7])
    history: list[dict[str, float]] = []
    best_state: dict[str, torch.Tensor] | None = None
    best_epoch, best_iou = cfg.epochs, -1.0
    t_all = time.perf_counter()
    for epoch in range(1, cfg.epochs + 1):
        t0 = time.perf_counter()
        batches = _batches(data.train_idx, cfg.batch_size, gen)
        train_loss = _train_epoch(model, opt, data, batches, cfg, aug_rng, device, epoch, dtype)
        val_loss, val_iou = _evaluate(
            model, data.val_images, data.val_masks, data.val_idx, cfg.batch_size, device
        )
        rec = {
            "epoch": epoch,
            "train_loss": train_loss,
            "val_loss": val_loss,
            "val_iou": val_iou,
            "seconds": time.perf_counter() - t0,
        }
        history.append(rec)
        if data.val_idx and val_iou > best_iou:  # False for a NaN IoU
            best_epoch, best_iou = epoch, val_iou
            best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        log.info(
            "epoch %d/%d: train loss %.4f, val loss %.4f, val IoU %.3f, %.1f s",
            epoch,
            cfg.epochs,
            train_loss,
            val_loss,
            val_iou,
            rec["seconds"],
        )
    seconds = time.perf_counter() - t_all
    if best_state is None:
        best_state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
        best_iou = math.nan
    return _Fit(history, best_state, best_epoch, float(best_iou), seconds, dtype)


def network_settings(
    encoder: str,
    encoder_weights: str | None,
    decoder_channels: tuple[int, ...] | list[int],
    train_size: int,
    channels: tuple[str, ...] | list[str],
) -> dict[str, Any]:
    """The part of a checkpoint's ``settings`` that :func:`load_model` rebuilds the U-Net
    and :func:`cubeseg.segmentation.infer.predict_faces` builds its input from."""
    from cubeseg.segmentation.inputs import in_channels

    return {
        "arch": "Unet",
        "encoder": encoder,
        "encoder_weights": "" if encoder_weights is None else encoder_weights,
        "decoder_channels": list(decoder_channels),
        "train_size": int(train_size),
        "in_channels": in_channels(channels),
        "channels": list(channels),
        "classes": 1,
        "normalization": {
            "input_range": [0.0, 1.0],
            "mean": [float(v) for v in IMAGENET_MEAN],
            "std": [float(v) for v in IMAGENET_STD],
        },
    }


def _checkpoint_settings(
    cfg: TrainSettings, data: _Data, fit: _Fit, dataset_name: str
) -> dict[str, Any]:
    """The checkpoint's ``settings``: the recipe, the split and the chosen epoch."""
    return {
        **network_settings(
            cfg.encoder, cfg.encoder_weights, cfg.decoder_channels, cfg.train_size, ("rgb",)
        ),
        "loss": "bce+dice",
        "epochs": cfg.epochs,
        "batch_size": cfg.batch_size,
        "learning_rate": cfg.learning_rate,
        "val_fraction": cfg.val_fraction,
        "seed": cfg.seed,
        "precision": cfg.precision,
        "training_dtype": str(fit.dtype).removeprefix("torch."),
        "scan_augment": cfg.scan_augment,
        "dataset": dataset_name,
        "n_train": len(data.train_idx),
        "n_val": len(data.val_idx),
        "val_photos": list(data.val_sources),
        "final_train_loss": float(fit.history[-1]["train_loss"]),
        "final_val_iou": float(fit.history[-1]["val_iou"]),
        "best_epoch": int(fit.best_epoch),
        "best_val_iou": fit.best_val_iou,
        "photo_tone": photo_tone(data.images[data.train_idx].numpy()),
    }


def _write_outputs(
    checkpoint: dict[str, Any],
    history: list[dict[str, float]],
    out_path: str | os.PathLike[str],
    log_csv: str | os.PathLike[str] | None,
    curve_png: str | os.PathLike[str] | None,
    title: str,
) -> None:
    """Write the checkpoint, and the per-epoch log CSV and curve PNG when asked, atomically."""
    # torch.save writes to a file through its own C++ writer, which reports a full disk as
    # "unexpected pos ..."; serialised in memory first (a checkpoint is tens of MB), the
    # file write raises the OSError that atomic_output turns into "the disk is full"
    buf = io.BytesIO()
    torch.save(checkpoint, buf)
    with atomic_output(out_path) as tmp, open(tmp, "wb") as fh:
        fh.write(buf.getbuffer())
    if log_csv is not None:
        with atomic_output(log_csv) as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(LOG_COLUMNS))
            writer.writeheader()
            for h in history:
                writer.writerow({k: (h[k] if k == "epoch" else f"{h[k]:.6g}") for k in LOG_COLUMNS})
    if curve_png is not None:
        with atomic_output(curve_png) as tmp:
            _write_curve(history, tmp, title)


def train_model(
    dataset_dir: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    settings: TrainSettings | None = None,
    *,
    threads: int = 1,
    log_csv: str | os.PathLike[str] | None = None,
    curve_png: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Train a U-Net on a training set and write its checkpoint.

    Parameters
    ----------
    dataset_dir
        Training set folder (``images/``, ``masks/``, ``manifest.csv``).
    out_path
        Checkpoint file (``.pt``), written atomically; see docs/segmentation.md.
    settings
        The settings of config ``model``, :class:`TrainSettings` (checked here again);
        ``None``: the defaults.
    threads
        CPU threads during training (:func:`~cubeseg.segmentation.model.torch_compute`).
    log_csv, curve_png
        Optional per-epoch log (columns ``epoch, train_loss, val_loss, val_iou, seconds``)
        and training-curve PNG, both written atomically.

    Returns
    -------
    dict
        ``history`` (one dict per epoch, the log's columns), ``n_train``, ``n_val``
        (images), ``val_photos``, ``device``, ``seconds``, ``best_epoch`` (the epoch
        whose weights the checkpoint holds), ``out_path``.

    Raises
    ------
    ConfigError
        Bad settings (train_size, epochs, batch_size, learning_rate, val_fraction, encoder).
    WeightsUnavailableError
        Pretrained weights requested but not available offline.
    PhotoSetError, FormatError
        Missing or malformed training set.

    Notes
    -----
    The whole training set is held in memory at ``train_size`` as uint8:
    4 * N * T^2 bytes (900 images at 224: 181 MB), plus the model and its Adam
    state and a copy of the best epoch's weights (about 5x the parameter bytes;
    resnet18 U-Net: 14 M params, 290 MB).
    Device: CUDA when available, else CPU.
    """
    cfg = TrainSettings.from_config(asdict(TrainSettings() if settings is None else settings))
    with torch_compute(threads):
        device = _seed_everything(cfg.seed)
        model = create_model(cfg.encoder, cfg.encoder_weights, cfg.decoder_channels)
        data = _load_split(dataset_dir, cfg, device)
        fit = _fit(model, data, cfg, device)
    dataset_name = Path(dataset_dir).name
    checkpoint = {
        "state_dict": fit.best_state,
        "settings": _checkpoint_settings(cfg, data, fit, dataset_name),
        "cubeseg_version": str(cubeseg.__version__),
        "dataset": dataset_name,
    }
    title = f"{dataset_name}: {cfg.encoder} U-Net at {cfg.train_size}"
    _write_outputs(checkpoint, fit.history, out_path, log_csv, curve_png, title)
    return {
        "history": fit.history,
        "n_train": len(data.train_idx),
        "n_val": len(data.val_idx),
        "val_photos": list(data.val_sources),
        "device": str(device),
        "seconds": fit.seconds,
        "best_epoch": int(fit.best_epoch),
        "out_path": str(out_path),
    }


def load_model(
    path: str | os.PathLike[str], *, map_location: str | torch.device = "cpu"
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Rebuild a trained U-Net from a checkpoint written by :func:`train_model`.

    Loads with ``torch.load(..., weights_only=True)``; never needs the network
    (the encoder weights are in the checkpoint).

    Returns
    -------
    model : torch.nn.Module
        In eval mode, on ``map_location``.
    settings : dict
        The checkpoint's ``settings`` plus ``cubeseg_version`` and ``dataset``.

    Raises
    ------
    FormatError
        Not a cubeseg checkpoint, or its weights do not fit its settings.
    """
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise FormatError(
            f"model checkpoint {str(path)!r} cannot be read with torch.load(weights_only=True) "
            f"({exc}); retrain it with cubeseg.segmentation.train.train_model."
        ) from exc
    if not isinstance(ckpt, dict) or not {"state_dict", "settings"} <= set(ckpt):
        found = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise FormatError(
            f"model checkpoint {str(path)!r}: found {found}; expected a dict with 'state_dict', "
            "'settings' and 'cubeseg_version' (written by cubeseg.segmentation.train.train_model)."
        )
    settings = dict(ckpt["settings"])
    missing = {"arch", "encoder", "decoder_channels", "train_size"} - set(settings)
    if missing or settings.get("arch") != "Unet":
        raise FormatError(
            f"model checkpoint {str(path)!r}: settings lack {sorted(missing)} or arch is not "
            f"'Unet' (found {settings.get('arch')!r}); retrain with cubeseg.segmentation.train.train_model."
        )
    model = create_model(
        settings["encoder"],
        None,
        tuple(settings["decoder_channels"]),
        int(settings.get("in_channels", 3)),
        int(settings.get("classes", 1)),
    )
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise FormatError(
            f"model checkpoint {str(path)!r}: weights do not fit the U-Net its settings describe "
            f"({str(exc).splitlines()[0]})."
        ) from exc
    model.to(map_location).eval()
    settings["cubeseg_version"] = ckpt.get("cubeseg_version", "")
    settings["dataset"] = ckpt.get("dataset", settings.get("dataset", ""))
    return model, settings
