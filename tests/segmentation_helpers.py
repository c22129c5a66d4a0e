"""Test-only helpers for the segmentation tests: tiny real photo sets and faces stores."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image


def draw_photo(rng: np.random.Generator, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """A textured green/grey background with 1-3 brown tapered vertical bars (stems)."""
    base = np.array([70, 110, 60], float) + rng.normal(0, 8, 3)
    img = base + rng.normal(0, 18, (height, width, 3))
    mask = np.zeros((height, width), bool)
    rows = np.arange(height)[:, None]
    cols = np.arange(width)[None, :]
    for _ in range(int(rng.integers(1, 4))):
        cx = rng.uniform(0.1, 0.9) * width
        w_bottom = rng.uniform(0.08, 0.16) * width
        half = (w_bottom * (0.4 + 0.6 * rows / height)) / 2  # narrower at the top
        bar = np.abs(cols - cx) <= half
        mask |= bar
        colour = np.array([120, 75, 40], float) + rng.normal(0, 10, 3)
        img[bar] = (colour + rng.normal(0, 10, (height, width, 3)))[bar]
    return np.clip(img, 0, 255).astype(np.uint8), mask


def write_photo_set(
    root: Path, n: int = 6, width: int = 64, height: int = 48, seed: int = 0
) -> Path:
    """Write ``root/images/NNN.png`` and ``root/masks/NNN.png`` (0/255) and return ``root``."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "masks").mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img, mask = draw_photo(rng, width, height)
        Image.fromarray(img).save(root / "images" / f"{i:03d}.png")
        Image.fromarray(mask.astype(np.uint8) * 255).save(root / "masks" / f"{i:03d}.png")
    return root


def write_faces_store(
    path: Path, n_views: int = 1, n_faces: int = 2, size: int = 64, seed: int = 0
) -> dict[str, np.ndarray]:
    """Write a tiny faces Zarr v3 store per the BRIEF contract; return its rgb/point_index."""
    import zarr

    rng = np.random.default_rng(seed)
    rgb = np.zeros((n_views, n_faces, size, size, 3), np.uint8)
    for v in range(n_views):
        for f in range(n_faces):
            rgb[v, f] = draw_photo(rng, size, size)[0]
    empty = rng.random((n_views, n_faces, size, size)) < 0.2
    point_index = rng.permutation(empty.size).reshape(empty.shape).astype(np.int64)
    point_index[empty] = -1
    rgb[empty] = 0
    g = zarr.open_group(str(path), mode="w", zarr_format=3)
    g.create_array("rgb", data=rgb, chunks=(1, 1, size, size, 3))
    g.create_array("point_index", data=point_index, chunks=(1, 1, size, size))
    depth = np.where(empty, np.nan, rng.uniform(1, 20, empty.shape)).astype(np.float32)
    g.create_array("depth", data=depth, chunks=(1, 1, size, size))
    g.attrs.update(
        {
            "faces": ["px", "py", "nx", "ny"][:n_faces],
            "yaw_offsets_deg": [float(45 * v) for v in range(n_views)],
            "face_size": size,
            "scan": path.stem,
            "source_sha256": "0" * 64,
            "cubeseg_version": "test",
        }
    )
    return {"rgb": rgb, "point_index": point_index}


#: The smallest U-Net the tests train: one epoch over four photos at 64 px.
TINY_TRAIN = {
    "encoder": "resnet18",
    "decoder_channels": (16, 8, 8, 4, 4),
    "train_size": 64,
    "epochs": 1,
    "batch_size": 4,
    "val_fraction": 0.0,
    "seed": 0,
}


def train_tiny_model(root: Path, name: str, *, photo_seed: int) -> Path:
    """A checkpoint ``root/name`` of :data:`TINY_TRAIN` trained on four synthetic photos."""
    from cubeseg.segmentation.dataset import build_dataset
    from cubeseg.segmentation.train import TrainSettings, train_model

    build_dataset(write_photo_set(root / "photos", n=4, seed=photo_seed), root / "dset")
    train_model(root / "dset", root / name, TrainSettings(**TINY_TRAIN))
    return root / name
