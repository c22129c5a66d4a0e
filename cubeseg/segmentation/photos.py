"""The one reader of photo sets: ``images/`` (RGB photos) and ``masks/`` (stem masks).

A photo set is a folder with ``images/`` and ``masks/`` holding PNG or JPEG files with the
same stems (``images/017.png`` and ``masks/017.png``); a mask is non-zero where the photo
shows a stem. Every stage that learns from photos reads them here, so that the U-Net's
training sets (:mod:`cubeseg.segmentation.dataset`) and the colour baseline
(:mod:`cubeseg.segmentation.baseline`) see the same pairs from one folder, with the same
checks and errors:

* dotfiles (``.DS_Store``, ``._017.png``) and sub-folders are skipped; other files that are
  not PNG/JPEG are skipped with a warning;
* a photo without a mask, a mask without a photo, two files with one stem in a folder, an
  empty set, an unreadable file and a mask of another size than its photo raise
  :class:`~cubeseg.errors.PhotoSetError` naming the file and the fix.

```python
from cubeseg.segmentation.photos import read_photo_pair, read_photo_set
for stem, image_path, mask_path in read_photo_set("results/photos/synthetic"):
    rgb, mask = read_photo_pair(image_path, mask_path)  # (H, W, 3) uint8, (H, W) bool
```
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from cubeseg.errors import PhotoSetError

__all__ = ["IMAGE_SUFFIXES", "read_mask", "read_photo", "read_photo_pair", "read_photo_set"]

log = logging.getLogger(__name__)

#: File suffixes read as photos or masks (case-insensitive).
IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg")


def _list_images(folder: Path, what: str) -> dict[str, Path]:
    if not folder.is_dir():
        raise PhotoSetError(
            f"photo set: folder {str(folder)!r} is missing; a photo set needs images/ (RGB "
            f"photos) and masks/ (stem masks) with matching file stems ({what})."
        )
    found: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.name.startswith(".") or not p.is_file():
            continue
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            log.warning("photo set: ignoring %s (not PNG/JPEG)", p)
            continue
        if p.stem in found:
            raise PhotoSetError(
                f"photo set: {str(found[p.stem])!r} and {str(p)!r} have the same stem; "
                "keep one file per stem in each folder."
            )
        found[p.stem] = p
    return found


def _unpaired(root: Path, found: dict[str, Path], other: dict[str, Path], kind: str) -> None:
    """Raise when a file of ``found`` (photos or masks) has no partner in ``other``."""
    alone = sorted(set(found) - set(other))
    if not alone:
        return
    partner, folder = ("mask", "masks") if kind == "photo" else ("photo", "images")
    raise PhotoSetError(
        f"photo set {str(root)!r}: {kind} {str(found[alone[0]])!r} has no {partner} "
        f"({len(alone)} {kind}(s) without {partner}: {alone[:5]}); add {folder}/<stem>.png"
        f"{' (non-zero = stem)' if partner == 'mask' else ''} or remove the {kind}."
    )


def read_photo_set(photo_dir: str | os.PathLike[str]) -> list[tuple[str, Path, Path]]:
    """List and check the (stem, image path, mask path) triples of a photo set, by stem.

    Checks pairing only (sizes and readability are checked by :func:`read_photo_pair`).

    Raises
    ------
    PhotoSetError
        Missing folder, empty set, a photo without mask or a mask without photo, two
        files with one stem.
    """
    root = Path(photo_dir)
    images = _list_images(root / "images", "no images/ folder")
    masks = _list_images(root / "masks", "no masks/ folder")
    _unpaired(root, images, masks, "photo")
    _unpaired(root, masks, images, "mask")
    if not images:
        raise PhotoSetError(
            f"photo set {str(root)!r}: images/ holds no PNG/JPEG photo; expected "
            "images/<stem>.png and masks/<stem>.png pairs."
        )
    return [(stem, images[stem], masks[stem]) for stem in sorted(images)]


def read_photo(path: Path) -> np.ndarray:
    """A photo as (H, W, 3) uint8 RGB (palette and alpha images composed to RGB)."""
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode in ("RGBA", "LA", "P", "PA"):
                im = im.convert("RGBA").convert("RGB")
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise PhotoSetError(
            f"photo set: cannot read image {str(path)!r} ({exc}); replace it with a valid "
            "PNG/JPEG file or remove it together with its mask."
        ) from exc


def read_mask(path: Path) -> np.ndarray:
    """A stem mask as (H, W) bool: any non-zero grey level (or colour channel) is stem."""
    try:
        with Image.open(path) as im:
            im.load()
            arr = np.asarray(im)
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise PhotoSetError(
            f"photo set: cannot read mask {str(path)!r} ({exc}); replace it with a valid "
            "PNG (L uint8, non-zero = stem) or remove it together with its photo."
        ) from exc
    if arr.ndim == 3:  # RGB(A) masks: any non-zero colour channel is stem
        arr = arr[..., :3].max(axis=2)
    if path.suffix.lower() in (".jpg", ".jpeg"):
        log.warning("photo set: mask %s is JPEG; lossy noise near 0 counts as stem", path)
    return arr != 0


def read_photo_pair(image_path: Path, mask_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A photo and its mask: (H, W, 3) uint8 RGB and (H, W) bool, checked to be one size."""
    rgb = read_photo(image_path)
    mask = read_mask(mask_path)
    if mask.shape != rgb.shape[:2]:
        raise PhotoSetError(
            f"photo set: mask {str(mask_path)!r} is {mask.shape[1]}x{mask.shape[0]} "
            f"pixels but its photo {str(image_path)!r} is {rgb.shape[1]}x{rgb.shape[0]}; "
            "masks must have the size of their photo."
        )
    return rgb, mask
