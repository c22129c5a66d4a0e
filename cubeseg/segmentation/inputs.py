"""The network's input channels: RGB from photos and faces, range and intensity from faces.

A photo-trained network sees RGB only (``("rgb",)``). A self-trained network
(:mod:`cubeseg.segmentation.selftrain`) may also see the range of each face pixel's nearest
point (``depth``) and, where the scan has it, its intensity (``intensity``), channels that
photos lack. One function, :func:`face_inputs`, turns a faces store's images into the
network's input, for training and for inference alike, so the two can never differ:

* ``rgb``: 3 channels, RGB / 255 normalised with ImageNet mean and std; an empty pixel is
  black (0, 0, 0), as in the paper's images.
* ``depth``: 1 channel, ``(log(1 + range) - 2.5) / 1.0`` (ranges of 1-100 m map to
  -1.8 to 2.1); an empty pixel (no return) is 0.
* ``intensity``: 1 channel, ``(intensity - 0.5) / 0.25`` with the faces store's intensity
  in [0, 1]; an empty pixel is 0.

The constants are fixed, not taken from the scan, so a network sees the same scale on
every scan of a scanner.

The four horizontal faces of a view (or the four panorama tiles) form a ring: the right
edge of ``px`` is the left edge of ``ny``, row for row, and so on round to ``px`` again.
:func:`ring_neighbours` finds each face's two neighbours, and :func:`ring_context` widens a
face by the neighbours' edge columns, so that a stem cut by a face's edge is seen whole.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cubeseg.errors import ConfigError
from cubeseg.segmentation.model import IMAGENET_MEAN, IMAGENET_STD

__all__ = [
    "CHANNEL_WIDTH",
    "DEPTH_SCALE",
    "INPUT_CHANNELS",
    "INTENSITY_SCALE",
    "check_channels",
    "face_inputs",
    "in_channels",
    "RING_RIGHT",
    "ring_context",
    "ring_neighbours",
]

#: The input channels a network may take, and how many image planes each one is.
CHANNEL_WIDTH: dict[str, int] = {"rgb": 3, "depth": 1, "intensity": 1}
INPUT_CHANNELS: tuple[str, ...] = tuple(CHANNEL_WIDTH)
#: ``depth`` plane = (log(1 + range) - offset) / scale.
DEPTH_SCALE: tuple[float, float] = (2.5, 1.0)
#: ``intensity`` plane = (intensity - offset) / scale.
INTENSITY_SCALE: tuple[float, float] = (0.5, 0.25)
#: The face whose left edge is each horizontal face's right edge (docs/projection.md: the
#: faces look outwards, azimuth falling to the right).
RING_RIGHT: dict[str, str] = {
    **{"px": "ny", "ny": "nx", "nx": "py", "py": "px"},
    **{"az0": "az270", "az270": "az180", "az180": "az90", "az90": "az0"},
}


def check_channels(channels: Sequence[str], what: str = "selftrain.channels") -> tuple[str, ...]:
    """The channels as a tuple: ``rgb`` first, each known channel at most once."""
    names = tuple(str(c) for c in channels)
    unknown = [c for c in names if c not in CHANNEL_WIDTH]
    if not names or names[0] != "rgb" or unknown or len(set(names)) != len(names):
        raise ConfigError(
            f"{what}: got {list(names)!r}; expected 'rgb' first, then any of "
            f"{list(INPUT_CHANNELS[1:])} at most once each (e.g. [rgb, depth])."
        )
    return names


def in_channels(channels: Sequence[str]) -> int:
    """Image planes of the network's input for these channels (rgb 3, others 1 each)."""
    return sum(CHANNEL_WIDTH[c] for c in channels)


def face_inputs(
    rgb: np.ndarray,
    point_index: np.ndarray,
    channels: Sequence[str] = ("rgb",),
    *,
    depth: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
) -> np.ndarray:
    """The network's input for a batch of faces.

    Parameters
    ----------
    rgb
        (B, H, W, 3) uint8.
    point_index
        (B, H, W); a negative value marks an empty pixel.
    channels
        Names among :data:`INPUT_CHANNELS`, ``rgb`` first (:func:`check_channels`).
    depth, intensity
        (B, H, W) float32: the faces store's ``depth`` (m) and ``intensity`` ([0, 1]);
        needed only when ``channels`` names them (NaN is read as empty).

    Returns
    -------
    numpy.ndarray
        (B, C, H, W) float32 with C = :func:`in_channels`.
    """
    names = check_channels(channels, "model channels")
    empty = np.asarray(point_index) < 0
    planes = [_rgb_planes(np.asarray(rgb))]
    for name in names[1:]:
        values = depth if name == "depth" else intensity
        if values is None:
            raise ConfigError(
                f"the network takes the channel {name!r}, but the faces store has no "
                f"'{name}' image; project the scan again (cubemap rule)"
                + (" from a scan with intensity" if name == "intensity" else "")
                + ", or use a model trained without it."
            )
        planes.append(_scalar_plane(np.asarray(values, np.float32), empty, name)[:, None])
    return np.ascontiguousarray(np.concatenate(planes, axis=1), dtype=np.float32)


def _rgb_planes(rgb: np.ndarray) -> np.ndarray:
    mean = np.asarray(IMAGENET_MEAN, np.float32).reshape(1, 3, 1, 1)
    std = np.asarray(IMAGENET_STD, np.float32).reshape(1, 3, 1, 1)
    x = rgb.transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255.0)
    return (x - mean) / std


def _scalar_plane(values: np.ndarray, empty: np.ndarray, name: str) -> np.ndarray:
    offset, scale = DEPTH_SCALE if name == "depth" else INTENSITY_SCALE
    with np.errstate(invalid="ignore"):
        base = np.log1p(np.maximum(values, 0)) if name == "depth" else values
    out = (base - np.float32(offset)) / np.float32(scale)
    out[empty | ~np.isfinite(out)] = 0.0
    return out.astype(np.float32)


def ring_neighbours(faces: Sequence[str]) -> list[tuple[int, int] | None]:
    """For each face of a view, the indices (left, right) of its neighbours in the ring of
    horizontal faces (:data:`RING_RIGHT`), or None for a face outside a complete ring (the
    top and bottom faces, or a view that lacks one of the four)."""
    names = [str(f) for f in faces]
    pos = {name: i for i, name in enumerate(names)}
    left = {right: name for name, right in RING_RIGHT.items()}
    out: list[tuple[int, int] | None] = []
    for name in names:
        ring, step = [name], name
        while step in RING_RIGHT and RING_RIGHT[step] in pos and RING_RIGHT[step] != name:
            step = RING_RIGHT[step]
            ring.append(step)
        whole = name in RING_RIGHT and len(ring) == 4 and RING_RIGHT[ring[-1]] == name
        out.append((pos[left[name]], pos[RING_RIGHT[name]]) if whole else None)
    return out


def ring_context(x: np.ndarray, neighbours: tuple[int, int], i: int, width: int) -> np.ndarray:
    """Face ``i`` of ``x`` ((F, C, H, W) inputs of one view) widened by ``width`` columns of
    its left and right neighbours' facing edges: (C, H, W + 2 * width)."""
    if not 0 <= width <= x.shape[-1]:
        raise ValueError(f"context width {width} is not within 0..{x.shape[-1]}")
    left, right = neighbours
    parts = [x[left][..., x.shape[-1] - width :], x[i], x[right][..., :width]]
    return np.concatenate(parts, axis=-1)
