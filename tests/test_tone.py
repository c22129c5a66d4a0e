"""Tests of cubeseg.segmentation.tone: the faces' colours onto the photos' medians."""

from __future__ import annotations

import numpy as np
import pytest

from cubeseg.segmentation.tone import GAMMA_LIMITS, face_gammas, match_tone, photo_tone


def test_each_channels_median_moves_onto_the_target() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(10, 120, (2, 40, 40, 3)).astype(np.uint8)  # a dark face
    empty = rng.random((2, 40, 40)) < 0.3
    rgb[empty] = 0
    target = (0.45, 0.40, 0.30)
    out = match_tone(rgb, empty, target)
    for b in range(2):
        med = np.median(out[b][~empty[b]], axis=0) / 255
        np.testing.assert_allclose(med, target, atol=0.02)
    assert (out[empty] == 0).all()  # no return stays black
    order = np.argsort(rgb[0, ..., 1].ravel(), kind="stable")
    assert (np.diff(out[0, ..., 1].ravel()[order].astype(int)) >= 0).all()  # monotone


def test_another_exposure_gives_almost_the_same_face() -> None:
    """A face and its gamma-1.8 copy (another camera) come out alike."""
    rng = np.random.default_rng(1)
    rgb = rng.integers(20, 200, (1, 32, 32, 3)).astype(np.uint8)
    empty = np.zeros((1, 32, 32), bool)
    darker = np.rint(255 * (rgb / 255) ** 1.8).astype(np.uint8)
    a = match_tone(rgb, empty, (0.3, 0.3, 0.2)).astype(int)
    b = match_tone(darker, empty, (0.3, 0.3, 0.2)).astype(int)
    assert np.abs(a - b).mean() < 2.0


def test_gammas_are_limited_and_an_empty_face_is_left_alone() -> None:
    rgb = np.full((2, 4, 4, 3), 1, np.uint8)
    empty = np.zeros((2, 4, 4), bool)
    empty[1] = True
    g = face_gammas(rgb, empty, (0.9, 0.9, 0.9))
    np.testing.assert_allclose(g[0], GAMMA_LIMITS[0])
    np.testing.assert_allclose(g[1], 1.0)


def test_photo_tone_is_the_channel_medians() -> None:
    images = np.zeros((3, 3, 4, 4), np.uint8)
    images[:, 0] = 51
    images[:, 2, :, :2] = 255
    assert photo_tone(images) == pytest.approx([0.2, 0.0, 0.5])
    with pytest.raises(ValueError, match="expected"):
        photo_tone(np.zeros((4, 4, 3), np.uint8))
