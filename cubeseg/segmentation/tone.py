"""Bringing a scanner's faces to the tone of the photos a network learnt from.

A network trained on ordinary photos sees, on the cube faces of a scan, darker and less
saturated colours than it learnt (the scanner's camera, shade under the canopy), and other
cameras shift them again. :func:`photo_tone` measures the photos' tone when a network is
trained (the checkpoint's ``settings["photo_tone"]``); :func:`match_tone` gives each face,
before the network sees it, a gamma per colour channel that moves the median of its
non-empty pixels onto the photos' median for that channel. One gamma per channel corrects
an exposure (all three alike) and a white balance (each on its own); 0 (no return) and 255
stay where they are.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["GAMMA_LIMITS", "face_gammas", "match_tone", "photo_tone"]

#: The gammas :func:`match_tone` applies are clipped to this range.
GAMMA_LIMITS: tuple[float, float] = (1 / 3, 3.0)


def photo_tone(images: np.ndarray) -> list[float]:
    """The median of each colour channel over the photos' pixels, in [0, 1].

    ``images``: (N, 3, H, W) uint8 (a training set in memory).
    """
    x = np.asarray(images)
    if x.ndim != 4 or x.shape[1] != 3 or not len(x):
        raise ValueError(f"photo_tone: expected (N, 3, H, W) images, got shape {x.shape}")
    return [float(np.median(x[:, c])) / 255.0 for c in range(3)]


def face_gammas(rgb: np.ndarray, empty: np.ndarray, target: Sequence[float]) -> np.ndarray:
    """The gamma of each face and channel that moves the median of its non-empty pixels to
    ``target`` (``out = in ** gamma`` on values in [0, 1]); 1 for a face with no pixel.

    ``rgb``: (B, H, W, 3) uint8; ``empty``: (B, H, W) bool. Returns (B, 3) float64.
    """
    out = np.ones((len(rgb), 3))
    lo, hi = GAMMA_LIMITS
    for b in range(len(rgb)):
        seen = rgb[b][~empty[b]]
        if not len(seen):
            continue
        med = np.clip(np.median(seen, axis=0) / 255.0, 1 / 255, 254 / 255)
        t = np.clip(np.asarray(target, float), 1 / 255, 254 / 255)
        out[b] = np.clip(np.log(t) / np.log(med), lo, hi)
    return out


def match_tone(rgb: np.ndarray, empty: np.ndarray, target: Sequence[float]) -> np.ndarray:
    """``rgb`` (B, H, W, 3) uint8 with each face's channels gamma-corrected so that the
    median of its non-empty pixels is ``target`` (:func:`face_gammas`); a new array."""
    rgb = np.asarray(rgb)
    gammas = face_gammas(rgb, np.asarray(empty, bool), target)
    levels = np.arange(256) / 255.0
    out = np.empty_like(rgb)
    for b in range(len(rgb)):
        for c in range(3):
            lut = np.rint(255.0 * levels ** gammas[b, c]).astype(np.uint8)
            out[b, ..., c] = lut[rgb[b, ..., c]]
    return out
