"""Self-training on the scan's own faces: the 3D-checked labels become face masks.

A photo-trained network (the *teacher*) labels a scan; the reprojection, the ground rule and
the 3D refinement (``docs/refinement.md``) turn its face predictions into checked point
labels (``stem_label`` of the labelled LAZ: the kept stem instances and their completion).
:func:`pseudo_masks` draws those labels back onto the scan's faces: each non-empty pixel
takes the label of its nearest point (the faces store's ``point_index``), stem 1 or
background 0, and :data:`IGNORE` at empty pixels and in a band of ``border_px`` pixels on
both sides of every stem outline, where one pixel mixes a stem and what lies behind it.
:func:`train_selftrain` fine-tunes the teacher on the masks of some scans
(no annotation: nothing here reads ``gt_label``, ``tree_id`` or ``gt_mask``), optionally
with channels the photos lack (range, intensity: :mod:`cubeseg.segmentation.inputs`).

The checkpoint has the format of :func:`cubeseg.segmentation.train.train_model`'s, so
:func:`cubeseg.segmentation.train.load_model` and the ``infer`` rule read it as any other
model; its ``settings`` add ``channels`` and ``selftrain`` (what it learnt from).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import laspy
import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

import cubeseg
from cubeseg.errors import ConfigError, FormatError, ScanReadError
from cubeseg.io.lasout import require_dimensions
from cubeseg.io.stores import open_faces
from cubeseg.progress import Progress
from cubeseg.segmentation.inputs import (
    check_channels,
    face_inputs,
    in_channels,
    ring_neighbours,
)
from cubeseg.segmentation.model import (
    PRECISIONS,
    create_model,
    native_bfloat16,
    torch_compute,
    training_dtype,
)
from cubeseg.segmentation.tone import match_tone
from cubeseg.segmentation.train import _write_outputs, load_model, network_settings

__all__ = [
    "IGNORE",
    "PRECISIONS",
    "SelfTrainSettings",
    "masked_dice_bce_loss",
    "native_bfloat16",
    "pseudo_masks",
    "read_point_labels",
    "train_selftrain",
    "train_step",
    "training_dtype",
]

log = logging.getLogger(__name__)

#: Mask value of a pixel the loss ignores (empty pixels, stem outlines).
IGNORE = 255


def read_point_labels(
    labeled_laz: str | os.PathLike[str], *, chunk_points: int = 2_000_000
) -> np.ndarray:
    """The checked stem label of every point of a labelled LAZ (``stem_label``, uint8).

    Only the extra bytes are decompressed; ``gt_label`` and ``tree_id`` are never read.
    """
    require_dimensions(labeled_laz, ("stem_label",))
    sel = laspy.DecompressionSelection.XY_RETURNS_CHANNEL | (
        laspy.DecompressionSelection.ALL_EXTRA_BYTES
    )
    parts = []
    try:
        with laspy.open(labeled_laz, decompression_selection=sel) as reader:
            for chunk in reader.chunk_iterator(chunk_points):
                parts.append(np.asarray(chunk["stem_label"], dtype=np.uint8))
    except (laspy.errors.LaspyException, ValueError, OSError) as exc:
        raise ScanReadError(
            f"{labeled_laz}: reading the labelled scan failed ({exc}); the file may be "
            "truncated. Delete it and rerun the reproject rule."
        ) from exc
    return np.concatenate(parts) if parts else np.empty(0, np.uint8)


def pseudo_masks(
    labeled_laz: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    faces_zarr: str | os.PathLike[str],
    *,
    border_px: int = 0,
    max_range_m: float | None = None,
) -> np.ndarray:
    """Face masks from a labelled scan's checked labels.

    Parameters
    ----------
    labeled_laz
        ``results/labeled/{model}/{scan}.laz`` of the teacher (``stem_label``), or several
        models' labelled copies of the scan: a pixel is then stem where every one calls
        its point stem, background where none does, and :data:`IGNORE` where they
        disagree (two labellers that err in different places teach only what both
        checked).
    faces_zarr
        The scan's faces store (``point_index`` only).
    border_px
        Pixels on each side of a stem outline (8-connected) that get :data:`IGNORE`
        (0: none).
    max_range_m
        Pixels whose point lies farther than this from the scanner (the store's ``depth``)
        get :data:`IGNORE`: far off, the 3D steps find few of the stems, and a mask that
        calls the rest background would teach the network to miss them (None: none).

    Returns
    -------
    numpy.ndarray
        (V, F, S, S) uint8: 1 stem, 0 background, :data:`IGNORE` empty or on an outline.

    Raises
    ------
    FormatError
        The labelled scan and the faces store hold different numbers of points.
    """
    if int(border_px) < 0:
        raise ConfigError(f"selftrain.border_px must be >= 0, got {border_px!r}")
    if max_range_m is not None and not max_range_m > 0:
        raise ConfigError(f"selftrain.max_range_m must be > 0 or null, got {max_range_m!r}")
    sources = [labeled_laz] if isinstance(labeled_laz, (str, os.PathLike)) else list(labeled_laz)
    if not sources:
        raise ConfigError(f"selftrain: no labelled scan given for the faces store {faces_zarr}")
    faces = open_faces(faces_zarr, ("point_index",) + (() if max_range_m is None else ("depth",)))
    index = np.asarray(faces["point_index"][...])
    empty = index < 0
    rows = np.maximum(index, 0)
    n_points = faces.attrs.get("n_points")
    votes = np.zeros(index.shape, np.uint8)
    for source in sources:
        labels = read_point_labels(source)
        if n_points is not None and int(n_points) != len(labels):
            raise FormatError(
                f"{source}: {len(labels)} points, but the faces store {faces_zarr} was made "
                f"from a scan of {int(n_points)}; they belong to different scans. Rerun the "
                "reproject rule for this scan."
            )
        if index.size and int(index.max(initial=-1)) >= len(labels):
            raise FormatError(
                f"{faces_zarr}: a pixel points to row {int(index.max())}, but {source} has "
                f"{len(labels)} points; they belong to different scans."
            )
        votes += (labels[rows] == 1) & ~empty
        del labels
    masks = (votes == len(sources)).astype(np.uint8)
    if int(border_px) > 0:
        side = 2 * int(border_px) + 1
        footprint = np.zeros((1, 1, side, side), bool)
        footprint[0, 0] = True
        stem = masks == 1
        near_stem = ndimage.binary_dilation(stem, structure=footprint)
        near_other = ndimage.binary_dilation(~stem & ~empty, structure=footprint)
        masks[near_stem & near_other] = IGNORE
    masks[empty] = IGNORE
    masks[(votes > 0) & (votes < len(sources))] = IGNORE
    if max_range_m is not None:
        masks[np.asarray(faces["depth"][...]) > float(max_range_m)] = IGNORE
    return masks


def masked_dice_bce_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """BCE-with-logits + soft Dice (smoothing 1) over the pixels whose target is not
    :data:`IGNORE`; ``target`` (N, 1, H, W) uint8 in {0, 1, IGNORE}."""
    valid = (target != IGNORE).float()
    t = (target == 1).float()
    n = valid.sum().clamp(min=1.0)
    bce = (F.binary_cross_entropy_with_logits(logits, t, reduction="none") * valid).sum() / n
    p = torch.sigmoid(logits) * valid
    dice = 1.0 - (2.0 * (p * t).sum() + 1.0) / (p.sum() + (t * valid).sum() + 1.0)
    return bce + dice


@dataclass(frozen=True)
class SelfTrainSettings:
    """The checked settings of one self-training (config ``selftrain``).

    Attributes
    ----------
    channels
        Input channels, ``rgb`` first (:mod:`cubeseg.segmentation.inputs`).
    steps, batch_size, crop, learning_rate
        Adam steps, crops per step, crop side (a multiple of ``2 ** depth``), step size.
    border_px
        Ignored band on each side of a stem outline (:func:`pseudo_masks`).
    max_range_m
        Pixels farther than this from the scanner are ignored (:func:`pseudo_masks`).
    tone
        The training faces get the teacher's tone correction (its ``photo_tone``,
        :func:`cubeseg.segmentation.tone.match_tone`), which the student keeps for its
        inference; nothing changes for a teacher without one.
    color_jitter
        Each crop's RGB gets a random tone (gamma, white balance, saturation) so that the
        network does not learn one camera's colours.
    precision
        ``auto``: the training steps run in bfloat16 (``torch.autocast``, the weights and
        the loss stay float32) where the processor computes it natively (a CUDA device
        that supports it, or a CPU with AVX512-BF16 or AMX), else in float32;
        ``bfloat16`` or ``float32`` force one. Inference is float32 either way.
    ring_crops
        A crop may run across the right edge of a face of the horizontal ring into its
        neighbour (:func:`~cubeseg.segmentation.inputs.ring_neighbours`), as the faces
        are seen at inference with ``inference.context_px``; False: each crop within one
        face.
    seed
        Seeds the new input weights' order, the crops and the jitter.
    ema
        The checkpoint keeps the exponential moving average of the weights (and of the
        batch-norm statistics) over the steps, each step weighing ``1 - ema``: with 0.98
        about the last 50 steps. The last step's weights alone move with every crop the
        student drew last; None: those.
    """

    channels: tuple[str, ...] = ("rgb", "depth", "intensity")
    steps: int = 200
    batch_size: int = 8
    crop: int = 192
    learning_rate: float = 1e-3
    border_px: int = 0
    max_range_m: float | None = None
    tone: bool = True
    color_jitter: bool = True
    precision: str = "auto"
    ring_crops: bool = True
    seed: int = 0
    ema: float | None = 0.98

    @classmethod
    def from_config(cls, settings: Mapping[str, Any]) -> SelfTrainSettings:
        """The settings of config ``selftrain`` (other keys ignored), checked."""
        known = {k: settings[k] for k in asdict(cls()) if k in settings}
        if "channels" in known:
            known["channels"] = check_channels(known["channels"])
        cfg = cls(**known)
        if cfg.precision not in PRECISIONS:
            raise ConfigError(
                f"selftrain.precision: got {cfg.precision!r}; expected one of "
                f"{', '.join(PRECISIONS)}."
            )
        for key, ok in (
            ("steps", cfg.steps >= 1),
            ("batch_size", cfg.batch_size >= 2),
            ("crop", cfg.crop >= 32),
            ("learning_rate", cfg.learning_rate > 0),
            ("border_px", cfg.border_px >= 0),
            ("max_range_m", cfg.max_range_m is None or cfg.max_range_m > 0),
            ("ema", cfg.ema is None or 0 <= cfg.ema < 1),
        ):
            if not ok:
                raise ConfigError(
                    f"selftrain.{key}: got {getattr(cfg, key)!r}; expected steps >= 1, "
                    "batch_size >= 2, crop >= 32, learning_rate > 0, border_px >= 0, "
                    "max_range_m > 0 or null, 0 <= ema < 1 or null."
                )
        return cfg


@dataclass
class _Faces:
    """The training faces of every scan, stacked: (N, S, S) per image array."""

    rgb: np.ndarray  # (N, S, S, 3) uint8
    index: np.ndarray  # (N, S, S) int64
    depth: np.ndarray | None  # (N, S, S) float32
    intensity: np.ndarray | None
    masks: np.ndarray  # (N, S, S) uint8 in {0, 1, IGNORE}
    right: np.ndarray  # (N,) int64: the face to the right of each in its ring, or -1


def _load_faces(
    faces_zarrs: Sequence[str | os.PathLike[str]],
    labeled: Sequence[str | os.PathLike[str] | Sequence[str | os.PathLike[str]]],
    channels: tuple[str, ...],
    border_px: int,
    max_range_m: float | None = None,
) -> _Faces:
    if len(faces_zarrs) != len(labeled) or not faces_zarrs:
        raise ConfigError(
            f"selftrain: {len(faces_zarrs)} faces stores and {len(labeled)} labelled scans; "
            "expected one labelled scan per faces store, at least one."
        )
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("rgb", "index", "d", "i", "m", "r")}
    first = 0
    for fz, lz in zip(faces_zarrs, labeled, strict=True):
        names = ["rgb", "point_index"] + [c for c in channels[1:]]
        faces = open_faces(fz, names)
        v, f, s = (int(x) for x in faces["point_index"].shape[:3])
        ring = ring_neighbours(faces.attrs.get("faces", ()))
        right = np.array([-1 if n is None else n[1] for n in ring] if len(ring) == f else [-1] * f)
        views = first + f * np.arange(v)[:, None]
        parts["r"].append(np.where(right < 0, -1, views + right).reshape(-1))
        first += v * f
        parts["rgb"].append(np.asarray(faces["rgb"][...]).reshape(v * f, s, s, 3))
        parts["index"].append(np.asarray(faces["point_index"][...]).reshape(v * f, s, s))
        if "depth" in channels:
            parts["d"].append(np.asarray(faces["depth"][...], np.float32).reshape(v * f, s, s))
        if "intensity" in channels:
            parts["i"].append(np.asarray(faces["intensity"][...], np.float32).reshape(v * f, s, s))
        parts["m"].append(
            pseudo_masks(lz, fz, border_px=border_px, max_range_m=max_range_m).reshape(v * f, s, s)
        )
    sizes = {p.shape[1:] for p in parts["index"]}
    if len(sizes) > 1:
        raise ConfigError(
            f"selftrain: the faces stores have different face sizes {sorted(sizes)}; "
            "project every scan with the same projection.face_size."
        )

    def cat(key: str) -> np.ndarray | None:
        return np.concatenate(parts[key]) if parts[key] else None

    return _Faces(cat("rgb"), cat("index"), cat("d"), cat("i"), cat("m"), cat("r"))  # type: ignore[arg-type]


def _jitter(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Another camera's tone for each crop: brightness gamma in [0.5, 2], white-balance
    gains in [0.8, 1.25] per channel, saturation scaled by [0.3, 1.3]."""
    x = rgb.astype(np.float32) / 255.0
    n = len(x)
    gamma = np.exp(rng.uniform(np.log(0.5), np.log(2.0), n)).astype(np.float32)
    gains = np.exp(rng.uniform(np.log(0.8), np.log(1.25), (n, 3))).astype(np.float32)
    sat = rng.uniform(0.3, 1.3, n).astype(np.float32)
    x = np.clip(x * gains[:, None, None, :], 0, 1) ** gamma[:, None, None, None]
    grey = x.mean(axis=-1, keepdims=True)
    x = np.clip(grey + (x - grey) * sat[:, None, None, None], 0, 1)
    return np.rint(x * 255.0).astype(np.uint8)


def _batch(
    data: _Faces, cfg: SelfTrainSettings, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random crops (with a random left-right flip and tone) of random faces; with
    ``ring_crops`` a crop may run on into the face to the right in its ring."""
    n, s = data.index.shape[:2]
    c = min(cfg.crop, s)
    pick = rng.integers(0, n, cfg.batch_size)
    rows = rng.integers(0, s - c + 1, cfg.batch_size)
    if cfg.ring_crops:
        last = np.where(data.right[pick] >= 0, s - 1, s - c)  # the last first column
        cols = rng.integers(0, last + 1)
    else:
        cols = rng.integers(0, s - c + 1, cfg.batch_size)
    flips = rng.random(cfg.batch_size) < 0.5

    def crop(arr: np.ndarray, k: int, r: int, q: int) -> np.ndarray:
        if q + c <= s:
            return arr[k, r : r + c, q : q + c]
        rest = arr[data.right[k], r : r + c, : q + c - s]
        return np.concatenate([arr[k, r : r + c, q:], rest], axis=1)

    def crops(arr: np.ndarray | None) -> np.ndarray | None:
        if arr is None:
            return None
        out = np.stack([crop(arr, k, r, q) for k, r, q in zip(pick, rows, cols, strict=True)])
        out[flips] = out[flips][:, :, ::-1]
        return out

    rgb = crops(data.rgb)
    if cfg.color_jitter:
        rgb = _jitter(rgb, rng)
    x = face_inputs(
        rgb, crops(data.index), cfg.channels, depth=crops(data.depth),
        intensity=crops(data.intensity),
    )  # fmt: skip
    y = crops(data.masks)[:, None]
    return torch.from_numpy(x), torch.from_numpy(np.ascontiguousarray(y))


def _student(teacher: str | os.PathLike[str], channels: tuple[str, ...]) -> tuple[Any, dict]:
    """The teacher's U-Net with ``channels`` as input: the teacher's weights everywhere, its
    first convolution's weights for its own channels and zeros for the new ones, so the
    student starts out predicting exactly what the teacher predicts."""
    tmodel, tset = load_model(teacher)
    t_channels = tuple(tset.get("channels", ("rgb",)))
    if channels[: len(t_channels)] != t_channels:
        raise ConfigError(
            f"selftrain.channels {list(channels)} must begin with the teacher's channels "
            f"{list(t_channels)} ({teacher})."
        )
    model = create_model(
        tset["encoder"], None, tuple(tset["decoder_channels"]), in_channels(channels)
    )
    state = model.state_dict()
    for key, value in tmodel.state_dict().items():
        if state[key].shape == value.shape:
            state[key] = value.clone()
        elif value.ndim == 4 and value.shape[1] < state[key].shape[1]:
            w = torch.zeros_like(state[key])
            w[:, : value.shape[1]] = value
            state[key] = w
        else:  # pragma: no cover - the encoder's other layers never change shape
            raise FormatError(f"{teacher}: weight {key} {tuple(value.shape)} does not fit")
    model.load_state_dict(state)
    return model, tset


def train_selftrain(
    teacher: str | os.PathLike[str],
    faces_zarrs: Sequence[str | os.PathLike[str]],
    labeled: Sequence[str | os.PathLike[str] | Sequence[str | os.PathLike[str]]],
    out_path: str | os.PathLike[str],
    *,
    settings: Mapping[str, Any] | SelfTrainSettings | None = None,
    name: str = "",
    label_faces: Sequence[str | os.PathLike[str]] = (),
    threads: int = 1,
    log_csv: str | os.PathLike[str] | None = None,
    curve_png: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Fine-tune a trained U-Net on the pseudo-labels of some scans; write a checkpoint.

    ``intensity`` among the channels is taken only when every training scan and every scan
    of ``label_faces`` has it (a warning says when it is left out), so the default runs on
    scans without intensity.

    Parameters
    ----------
    teacher
        Checkpoint of the teacher (a photo-trained model, or the previous round's).
    faces_zarrs, labeled
        The training scans' faces stores and their labelled LAZ from the teacher, in
        pairs; an item of ``labeled`` may also be several models' labelled copies of its
        scan, which must agree (:func:`pseudo_masks`). Held out: not the scan the model
        will label.
    out_path
        Checkpoint (``.pt``), written atomically, in the format of ``train_model``'s.
    settings
        :class:`SelfTrainSettings` or config ``selftrain``; None: the defaults.
    name
        The model's name (its ``dataset`` in the checkpoint, e.g. ``dataset2_self``).
    label_faces
        The faces stores of the scans the model will label (held out: the one scan).
    threads
        CPU threads during the call (:func:`~cubeseg.segmentation.model.torch_compute`).
    log_csv, curve_png
        Optional training log (one row per block of steps, the columns of
        ``train.LOG_COLUMNS``: ``epoch`` is the block, validation columns NaN, since no
        truth is read) and its curve.

    Returns
    -------
    dict
        ``steps``, ``n_faces``, ``stem_pixels``, ``ignored_pixels``, ``final_loss``,
        ``seconds``, ``out_path``.
    """
    cfg = (
        settings
        if isinstance(settings, SelfTrainSettings)
        else SelfTrainSettings.from_config(settings or {})
    )
    cfg = _available_channels(cfg, [*faces_zarrs, *label_faces])
    t0 = time.perf_counter()
    with torch_compute(threads):
        torch.manual_seed(cfg.seed)
        model, tset = _student(teacher, cfg.channels)
        multiple = 2 ** len(tset["decoder_channels"])
        if cfg.crop % multiple:
            raise ConfigError(
                f"selftrain.crop: {cfg.crop} is not a multiple of {multiple} "
                "(2 ** number of decoder blocks); use e.g. 192."
            )
        data = _load_faces(faces_zarrs, labeled, cfg.channels, cfg.border_px, cfg.max_range_m)
        tone = tset.get("photo_tone") if cfg.tone else None
        if tone is not None:
            data.rgb = match_tone(data.rgb, data.index < 0, tone)
        history, final, dtype = _fit(model, data, cfg)
    seconds = time.perf_counter() - t0
    stem = int(np.count_nonzero(data.masks == 1))
    ignored = int(np.count_nonzero(data.masks == IGNORE))
    checkpoint = {
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "settings": {
            **network_settings(
                tset["encoder"],
                tset.get("encoder_weights") or None,
                tset["decoder_channels"],
                cfg.crop,
                cfg.channels,
            ),  # fmt: skip
            "loss": "bce+dice (ignore 255)",
            **({} if tone is None else {"photo_tone": [float(t) for t in tone]}),
            "dataset": name,
            "selftrain": {
                **{k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
                "teacher": str(teacher),
                "teacher_dataset": str(tset.get("dataset", "")),
                "scans": [str(p) for p in faces_zarrs],
                "labeled": [
                    str(p) if isinstance(p, (str, os.PathLike)) else [str(q) for q in p]
                    for p in labeled
                ],
                "n_faces": int(len(data.masks)),
                "stem_pixels": stem,
                "ignored_pixels": ignored,
                "final_loss": final,
                "training_dtype": str(dtype).removeprefix("torch."),
            },
        },
        "cubeseg_version": str(cubeseg.__version__),
        "dataset": name,
    }
    _write_outputs(checkpoint, history, out_path, log_csv, curve_png, f"{name}: self-training")
    log.info(
        "self-trained %s on %d faces (%d stem, %d ignored pixels), %d steps, loss %.4f, %.1f s",
        name, len(data.masks), stem, ignored, cfg.steps, final, seconds,
    )  # fmt: skip
    return {
        "steps": cfg.steps,
        "n_faces": int(len(data.masks)),
        "stem_pixels": stem,
        "ignored_pixels": ignored,
        "final_loss": final,
        "seconds": seconds,
        "out_path": str(out_path),
    }


def _available_channels(
    cfg: SelfTrainSettings, faces_zarrs: Sequence[str | os.PathLike[str]]
) -> SelfTrainSettings:
    """``cfg`` without ``intensity`` when one of the scans has none (a warning says so)."""
    if "intensity" not in cfg.channels:
        return cfg
    lacking = [str(p) for p in faces_zarrs if "intensity" not in open_faces(p, ())]
    if not lacking:
        return cfg
    log.warning(
        "selftrain: %s %s no intensity; the model takes %s without it",
        ", ".join(lacking), "has" if len(lacking) == 1 else "have",
        [c for c in cfg.channels if c != "intensity"],
    )  # fmt: skip
    return replace(cfg, channels=tuple(c for c in cfg.channels if c != "intensity"))


def train_step(
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    x: torch.Tensor,
    y: torch.Tensor,
    dtype: torch.dtype,
) -> float:
    """One Adam step on a batch (inputs ``x`` in the channels-last layout, which oneDNN's
    convolutions take without a copy), the forward pass autocast to ``dtype`` unless it is
    float32, the loss in float32; returns the loss."""
    x = x.contiguous(memory_format=torch.channels_last)
    with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=dtype != torch.float32):
        logits = model(x)
    loss = masked_dice_bce_loss(logits.float(), y)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.item())


def _fit(
    model: torch.nn.Module, data: _Faces, cfg: SelfTrainSettings
) -> tuple[list[dict[str, float]], float, torch.dtype]:
    """``cfg.steps`` Adam steps on random crops; the log (one row per block), the last loss
    and the dtype the steps ran in."""
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    model.to(device, memory_format=torch.channels_last).train()
    dtype = training_dtype(cfg.precision, device)
    log.info("self-training in %s on %s", str(dtype).removeprefix("torch."), device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    rng = np.random.default_rng([cfg.seed, 11])
    block = max(1, min(50, cfg.steps))
    history: list[dict[str, float]] = []
    running, seen, t_block = 0.0, 0, time.perf_counter()
    progress = Progress("self-training", cfg.steps, unit="steps", logger=log)
    average = live = None
    if cfg.ema is not None:
        live = model.state_dict()  # tensors sharing the weights' and buffers' storage
        average = {k: v.detach().clone() for k, v in live.items()}
    for step in range(1, cfg.steps + 1):
        x, y = _batch(data, cfg, rng)
        loss = train_step(model, opt, x.to(device), y.to(device), dtype)
        if average is not None and live is not None:
            with torch.no_grad():
                for k, v in live.items():
                    if v.is_floating_point():
                        average[k].lerp_(v, 1.0 - float(cfg.ema))
                    else:
                        average[k].copy_(v)
        running += loss
        seen += 1
        progress.update(note=f"loss {running / seen:.4f}")
        if step % block == 0 or step == cfg.steps:
            history.append(
                {
                    "epoch": len(history) + 1,
                    "train_loss": running / seen,
                    "val_loss": math.nan,
                    "val_iou": math.nan,
                    "seconds": time.perf_counter() - t_block,
                }
            )
            running, seen, t_block = 0.0, 0, time.perf_counter()
    progress.close()
    if average is not None:
        model.load_state_dict(average)
    model.cpu().eval()
    return history, float(history[-1]["train_loss"]), dtype
