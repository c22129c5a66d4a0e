"""Tests of the scan-like training augmentations (cubeseg.segmentation.augment)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cubeseg.errors import ConfigError
from cubeseg.segmentation.augment import SCAN_AUGMENT_DEFAULTS, check_scan_augment, scan_like_batch

OFF = {"zoom": None, "sky": 0, "holes": 0, "sparse": 0, "tone": 0, "blur": 0}


def _photo(size: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """A photo-like image: bright bluish sky above, a brown stem, green-brown ground."""
    img = np.zeros((3, size, size), np.uint8)
    img[:, : size // 3] = np.array([200, 215, 235], np.uint8)[:, None, None]  # sky
    img[:, size // 3 :] = np.array([90, 80, 50], np.uint8)[:, None, None]  # ground
    mask = np.zeros((1, size, size), np.uint8)
    mask[:, size // 3 :, 20:30] = 1
    img[:, size // 3 :, 20:30] = np.array([120, 70, 40], np.uint8)[:, None, None]  # stem
    return torch.from_numpy(img)[None], torch.from_numpy(mask)[None]


def test_settings_are_checked_and_completed():
    assert check_scan_augment(None) is None
    assert check_scan_augment({}) == {**SCAN_AUGMENT_DEFAULTS, "zoom": [0.35, 1.0]}
    assert check_scan_augment({"blur": None})["blur"] == 0.0
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['snow'\]"):
        check_scan_augment({"snow": 0.5})
    with pytest.raises(ConfigError, match="scan_augment.sky"):
        check_scan_augment({"sky": 1.5})
    with pytest.raises(ConfigError, match="scan_augment.zoom"):
        check_scan_augment({"zoom": [0.8, 0.2]})


def test_all_off_is_the_plain_image_resized():
    img, mask = _photo()
    x, y = scan_like_batch(img, mask, np.random.default_rng(0), check_scan_augment(OFF), 64)
    assert x.shape == (1, 3, 64, 64) and y.shape == (1, 1, 64, 64)
    assert torch.allclose(x, img.float() / 255) and torch.equal(y, mask.float())


def test_sky_becomes_the_no_return_colour_and_stems_stay():
    img, mask = _photo()
    s = check_scan_augment({**OFF, "sky": 1.0})
    x, y = scan_like_batch(img, mask, np.random.default_rng(0), s, 64)
    assert (x[0, :, :21] == 0).all()  # the sky rows are black
    assert (x[0, :, 30:, 20:30] > 0).all() and torch.equal(y, mask.float())


def test_holes_are_black_and_not_stem_and_runs_repeat():
    img, mask = _photo()
    s = check_scan_augment({**OFF, "holes": 1.0, "sparse": 1.0, "tone": 1.0, "blur": 1.0,
                            "zoom": [0.5, 1.0]})  # fmt: skip
    a = scan_like_batch(img, mask, np.random.default_rng(1), s, 32)
    b = scan_like_batch(img, mask, np.random.default_rng(1), s, 32)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])  # one seed, one result
    x, y = a
    black = (x[0] == 0).all(0)
    assert black.any()
    assert not y[0, 0][black].any()  # no stem where the face would have no point
    assert set(torch.unique(y).tolist()) <= {0.0, 1.0}
    assert 0 <= x.min() and x.max() <= 1


def test_zoom_makes_stems_wider():
    img, mask = _photo(128)
    s = check_scan_augment({**OFF, "zoom": [0.4, 0.4]})
    widths = []
    rng = np.random.default_rng(2)
    for _ in range(20):
        _, y = scan_like_batch(img, mask, rng, s, 64)
        rows = y[0, 0].sum(1)
        if rows.max() > 0:
            widths.append(float(rows.max()))
    # 10 px of 128 resized to 64 would be 5 px; a 0.4 crop gives 10 / 0.4 / 2 = 12.5 px
    assert widths and max(widths) >= 11
