"""Training sets from photo sets, with the paper's sixfold augmentation (section 3.1).

A photo set is a folder with ``images/`` (RGB photos) and ``masks/`` (stem
masks, non-zero = stem) holding files with the same stems. :func:`build_dataset`
validates it and writes a training set folder::

    out_dir/images/NNNN.png   RGB uint8
    out_dir/masks/NNNN.png    L uint8, 255 = stem, 0 = other
    out_dir/manifest.csv      one row per image (see docs/segmentation.md)

Augmentation (``augment=True``) writes six images per photo, in this order:

0. the original;
1. brightness gamma ``g1``;
2. saturation gamma ``g2``;
3. horizontal flip;
4. horizontal flip + brightness gamma ``g3``;
5. horizontal flip + saturation gamma ``g4``.

The four gammas are drawn uniformly from [0.6, 3.0] per photo, from
``numpy.random.default_rng([seed, crc32(photo stem)])``, so they depend only on
the seed and the photo's stem (adding photos does not change the others').
Gamma correction is ``out = in ** (1 / g)`` on values in [0, 1]: g < 1 darkens
(g = 0.6 is the darkest extreme of the paper's Fig. 7), g > 1 brightens
(g = 3.0 the brightest). Brightness gamma applies to R, G and B; saturation
gamma applies the same law to the S channel of HSV (g = 0.6 washes colours out,
g = 3.0 makes them vivid), H and V unchanged (computed in closed form, see
:func:`adjust_saturation`).
"""

from __future__ import annotations

import csv
import logging
import os
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from cubeseg.io.files import atomic_output
from cubeseg.segmentation.photos import read_photo_pair, read_photo_set

__all__ = [
    "GAMMA_RANGE",
    "MANIFEST_COLUMNS",
    "adjust_brightness",
    "adjust_saturation",
    "build_dataset",
]

log = logging.getLogger(__name__)

#: Range of the augmentation gammas (paper section 3.1).
GAMMA_RANGE: tuple[float, float] = (0.6, 3.0)
#: zlib level of the written PNGs: 1 is ~3x faster to write than Pillow's 6, ~15 % larger.
PNG_COMPRESS_LEVEL = 1
#: Columns of ``manifest.csv``.
MANIFEST_COLUMNS: tuple[str, ...] = (
    "stem",
    "source_image",
    "flip",
    "brightness_gamma",
    "saturation_gamma",
)


def adjust_brightness(rgb: np.ndarray, gamma: float) -> np.ndarray:
    """Gamma-correct an (H, W, 3) uint8 image: ``out = in ** (1 / gamma)`` per channel.

    ``gamma < 1`` darkens, ``gamma > 1`` brightens, ``gamma = 1`` is the identity.
    """
    lut = np.round(255.0 * (np.arange(256) / 255.0) ** (1.0 / gamma)).astype(np.uint8)
    return lut[rgb]


def adjust_saturation(rgb: np.ndarray, gamma: float) -> np.ndarray:
    """Gamma-correct the HSV saturation of an (H, W, 3) uint8 image: ``S' = S ** (1 / gamma)``.

    ``gamma < 1`` desaturates, ``gamma > 1`` saturates; hue and value are kept.
    Computed in closed form: at fixed hue and value every channel is
    ``c = V - (V - c0) * S / S0``, so ``c' = V - (V - c) * S' / S`` with
    ``V = max(R, G, B)`` and ``S = (V - min(R, G, B)) / V`` (grey pixels stay grey).
    This equals the HSV round trip up to rounding (<= 1 grey level).
    """
    x = rgb.astype(np.float32)
    v = x.max(axis=2, keepdims=True)
    sat = np.divide(v - x.min(axis=2, keepdims=True), v, out=np.zeros_like(v), where=v > 0)
    ratio = np.ones_like(sat)
    np.power(sat, np.float32(1.0 / gamma - 1.0), out=ratio, where=sat > 0)
    out = v - (v - x) * ratio
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _gammas(seed: int, stem: str) -> np.ndarray:
    rng = np.random.default_rng([int(seed), zlib.crc32(stem.encode("utf-8"))])
    return rng.uniform(GAMMA_RANGE[0], GAMMA_RANGE[1], size=4)


def _variants(
    rgb: np.ndarray, mask: np.ndarray, augment: bool, seed: int, stem: str
) -> list[tuple[np.ndarray, np.ndarray, bool, float, float]]:
    """The images written for one photo: (image, mask, flip, brightness gamma, saturation gamma)."""
    if not augment:
        return [(rgb, mask, False, 1.0, 1.0)]
    g = _gammas(seed, stem)
    flipped, fmask = rgb[:, ::-1], mask[:, ::-1]
    return [
        (rgb, mask, False, 1.0, 1.0),
        (adjust_brightness(rgb, g[0]), mask, False, g[0], 1.0),
        (adjust_saturation(rgb, g[1]), mask, False, 1.0, g[1]),
        (flipped, fmask, True, 1.0, 1.0),
        (adjust_brightness(flipped, g[2]), fmask, True, g[2], 1.0),
        (adjust_saturation(flipped, g[3]), fmask, True, 1.0, g[3]),
    ]


def _write_pair(root: Path, name: str, img: np.ndarray, mask: np.ndarray) -> None:
    Image.fromarray(np.ascontiguousarray(img)).save(
        root / "images" / f"{name}.png", compress_level=PNG_COMPRESS_LEVEL
    )
    Image.fromarray(np.where(mask, 255, 0).astype(np.uint8)).save(
        root / "masks" / f"{name}.png", compress_level=PNG_COMPRESS_LEVEL
    )


def build_dataset(
    photo_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    augment: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    """Validate a photo set and write a training set, optionally augmented sixfold.

    Parameters
    ----------
    photo_dir
        Folder with ``images/`` and ``masks/`` (PNG/JPEG, matching stems, same sizes;
        masks: non-zero = stem).
    out_dir
        Output folder (written atomically): ``images/NNNN.png``, ``masks/NNNN.png``
        (0/255) and ``manifest.csv``.
    augment
        False: the photos as they are. True: six images per photo (see module notes).
    seed
        Seed of the augmentation gammas.

    Returns
    -------
    dict
        ``n_photos``, ``n_images``, ``augment``, ``seed``, ``out_dir``.

    Raises
    ------
    PhotoSetError
        Photo without mask, mask without photo, mask of another size than its
        photo, unreadable image, empty set. Nothing is left at ``out_dir``.

    Notes
    -----
    Photos are processed one at a time: memory is a few copies of one photo.
    """
    photos = read_photo_set(photo_dir)
    variants = 6 if augment else 1
    n_images = len(photos) * variants
    width = max(4, len(str(n_images - 1)))
    rows: list[dict[str, Any]] = []
    with atomic_output(out_dir, directory=True) as tmp:
        (tmp / "images").mkdir()
        (tmp / "masks").mkdir()
        index = 0
        for stem, image_path, mask_path in photos:
            rgb, mask = read_photo_pair(image_path, mask_path)
            for img, msk, flip, bg, sg in _variants(rgb, mask, augment, seed, stem):
                name = f"{index:0{width}d}"
                _write_pair(tmp, name, img, msk)
                rows.append(
                    {
                        "stem": name,
                        "source_image": image_path.name,
                        "flip": int(flip),
                        "brightness_gamma": f"{float(bg):.6f}",
                        "saturation_gamma": f"{float(sg):.6f}",
                    }
                )
                index += 1
        with open(tmp / "manifest.csv", "w", newline="", encoding="utf-8") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(MANIFEST_COLUMNS))
            writer.writeheader()
            writer.writerows(rows)
    log.info(
        "dataset %s: %d photos -> %d images (augment=%s, seed=%d)",
        out_dir,
        len(photos),
        n_images,
        augment,
        seed,
    )
    return {
        "n_photos": len(photos),
        "n_images": n_images,
        "augment": bool(augment),
        "seed": int(seed),
        "out_dir": str(out_dir),
    }
