"""Scan-like training augmentations: photos made to look like cube-map faces of a scan.

The network learns from ordinary photos but segments faces rendered from a scan, which
differ in ways the paper's sixfold augmentation does not cover (measured on the default
synthetic world, ``docs/segmentation.md``):

* **scale**: a stem on a 512 px face spans a median of 5 px (quartiles 2-10), on a
  photo resized to the 128 px training size 2 px (1-4). ``zoom`` crops a random square
  of ``[lo, hi]`` of the image side and resizes it to the training size, so stems span
  as many pixels as on faces;
* **no return**: sky and rays that hit nothing within range are black on a face (no
  point, colour 0), bright on a photo. ``sky`` turns the photo's sky (bright, bluish or
  grey pixels: every channel >= 170 and blue >= red) black with this probability;
  ``holes`` punches random black ellipses (no-return gaps: beyond the range, below the
  scanner's lowest ray) and ``sparse`` drops pixels at random in a horizontal band (the
  sparse far field of a nearest-point raster), each with its probability. Masks are 0
  where the image is made black: a face has no stem where it has no point;
* **camera**: the scanner's own camera gives darker, less saturated faces with exposure
  seams between its shots. ``tone`` (probability) darkens by a gamma in [1, 2.2],
  desaturates by a factor in [0.5, 1] and multiplies vertical strips by exposure factors
  in [0.7, 1.3];
* **blur**: a Gaussian blur of sigma 0.5-1.2 px with probability ``blur`` (the
  scanner's colour and the nearest-point raster are softer than a photo).

Every transform is drawn per image from one ``numpy.random.Generator``, so a seed gives
the same training run. The settings are the config's ``model.scan_augment``; each key
set to 0 or null switches its transform off, and ``scan_augment: null`` all of them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cubeseg.errors import ConfigError

__all__ = ["SCAN_AUGMENT_DEFAULTS", "check_scan_augment", "scan_like_batch"]

#: Settings of the scan-like augmentations (config ``model.scan_augment``).
SCAN_AUGMENT_DEFAULTS: dict[str, Any] = {
    "zoom": [0.35, 1.0],
    "sky": 0.5,
    "holes": 0.3,
    "sparse": 0.3,
    "tone": 0.5,
    "blur": 0.3,
}

_PROBABILITIES = ("sky", "holes", "sparse", "tone", "blur")


def check_scan_augment(settings: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """Validated scan-like augmentation settings (missing keys take their defaults).

    ``None`` means no scan-like augmentation. Raises :class:`ConfigError` naming the
    key for unknown keys, probabilities outside [0, 1] and zoom ranges outside (0, 1].
    """
    if settings is None:
        return None
    unknown = sorted(set(settings) - set(SCAN_AUGMENT_DEFAULTS))
    if unknown:
        raise ConfigError(
            f"model.scan_augment: unknown key(s) {unknown}; valid keys are "
            f"{sorted(SCAN_AUGMENT_DEFAULTS)} (see config/README.md)."
        )
    out = {**SCAN_AUGMENT_DEFAULTS, **dict(settings)}
    for key in _PROBABILITIES:
        value = out[key]
        if value is None:
            out[key] = 0.0
            continue
        if not isinstance(value, int | float) or not 0 <= float(value) <= 1:
            raise ConfigError(
                f"model.scan_augment.{key}: {value!r} is not a probability in [0, 1] "
                "(0 or null switches it off)."
            )
        out[key] = float(value)
    zoom = out["zoom"]
    if zoom is not None:
        ok = (
            isinstance(zoom, list | tuple)
            and len(zoom) == 2
            and all(isinstance(v, int | float) for v in zoom)
            and 0 < float(zoom[0]) <= float(zoom[1]) <= 1
        )
        if not ok:
            raise ConfigError(
                f"model.scan_augment.zoom: {zoom!r}; expected [lo, hi] with "
                "0 < lo <= hi <= 1 (share of the image side cropped), or null for no zoom."
            )
        out["zoom"] = [float(zoom[0]), float(zoom[1])]
    return out


def _gaussian_kernel(sigma: float) -> torch.Tensor:
    radius = max(1, int(np.ceil(2.5 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def _blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of a (3, H, W) float image."""
    k = _gaussian_kernel(sigma)
    r = k.numel() // 2
    x = F.pad(img[None], (r, r, r, r), mode="replicate")
    x = F.conv2d(x, k.view(1, 1, 1, -1).expand(3, 1, 1, -1), groups=3)
    x = F.conv2d(x, k.view(1, 1, -1, 1).expand(3, 1, -1, 1), groups=3)
    return x[0]


def _ellipses(rng: np.random.Generator, size: int) -> np.ndarray:
    """A (size, size) bool mask of 1-4 random ellipses (no-return holes)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    out = np.zeros((size, size), dtype=bool)
    for _ in range(int(rng.integers(1, 5))):
        cy, cx = rng.uniform(0, size, 2)
        ry, rx = rng.uniform(0.03, 0.2, 2) * size
        out |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
    return out


def _one(
    img: torch.Tensor, mask: torch.Tensor, rng: np.random.Generator, s: Mapping[str, Any],
    size: int,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """One image (3, H, W) float in [0, 1] and mask (1, H, W) float -> size x size."""
    h = img.shape[-1]
    if s["zoom"] is not None:
        side = max(8, int(round(rng.uniform(*s["zoom"]) * h)))
        y0, x0 = (int(v) for v in rng.integers(0, h - side + 1, 2))
        img = img[:, y0 : y0 + side, x0 : x0 + side]
        mask = mask[:, y0 : y0 + side, x0 : x0 + side]
    if img.shape[-1] != size:
        img = F.interpolate(img[None], size=(size, size), mode="bilinear", antialias=True,
                            align_corners=False)[0]  # fmt: skip
        mask = (F.interpolate(mask[None], size=(size, size), mode="bilinear",
                              align_corners=False)[0] >= 0.5).float()  # fmt: skip
    black = torch.zeros((size, size), dtype=torch.bool)
    if rng.random() < s["sky"]:
        black |= (img.min(0).values >= 170 / 255) & (img[2] >= img[0])
    if rng.random() < s["holes"]:
        black |= torch.from_numpy(_ellipses(rng, size))
    if rng.random() < s["sparse"]:
        y0 = int(rng.integers(0, size // 2))
        y1 = int(min(size, y0 + rng.integers(size // 8, size // 2)))
        band = torch.zeros((size, size), dtype=torch.bool)
        band[y0:y1] = torch.from_numpy(rng.random((y1 - y0, size)) < rng.uniform(0.1, 0.5))
        black |= band
    if rng.random() < s["tone"]:
        img = img.clamp(0, 1) ** float(rng.uniform(1.0, 2.2))
        grey = img.mean(0, keepdim=True)
        img = grey + (img - grey) * float(rng.uniform(0.5, 1.0))
        edges = np.sort(rng.integers(0, size, int(rng.integers(0, 3))))
        gains = rng.uniform(0.7, 1.3, edges.size + 1)
        col = np.repeat(gains, np.diff(np.concatenate([[0], edges, [size]])))
        img = img * torch.from_numpy(col.astype(np.float32))[None, None, :]
    if rng.random() < s["blur"]:
        img = _blur(img, float(rng.uniform(0.5, 1.2)))
    img = img.clamp(0, 1)
    img[:, black] = 0.0
    mask = mask.clone()
    mask[:, black] = 0.0
    return img, mask


def scan_like_batch(
    images: torch.Tensor,
    masks: torch.Tensor,
    rng: np.random.Generator,
    settings: Mapping[str, Any],
    size: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scan-like copies of a batch of training images.

    Parameters
    ----------
    images
        ``(B, 3, H, W)`` uint8 RGB (``H == W``, at least ``size``).
    masks
        ``(B, 1, H, W)`` uint8, 1 = stem.
    rng
        Draws every transform (one generator for the whole training run).
    settings
        Output of :func:`check_scan_augment`.
    size
        Side of the returned images (the training size).

    Returns
    -------
    (images, masks)
        ``(B, 3, size, size)`` float32 in [0, 1] and ``(B, 1, size, size)`` float32 0/1.
    """
    out_i = torch.empty((images.shape[0], 3, size, size), dtype=torch.float32)
    out_m = torch.empty((images.shape[0], 1, size, size), dtype=torch.float32)
    # Small per-image tensors: one thread is ten times faster than a busy pool.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for b in range(images.shape[0]):
            out_i[b], out_m[b] = _one(
                images[b].float() / 255.0, masks[b].float(), rng, settings, size
            )
    finally:
        torch.set_num_threads(threads)
    return out_i, out_m
