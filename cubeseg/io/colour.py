"""Colour of the scan readers: scaling to 8 bits, grey values from the intensity, percentiles."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["PercentileSampler", "grey", "percentiles_from_histogram", "scale_to_u8"]

#: Most intensity values kept to estimate the 0.5/99.5 percentiles of float intensities.
_PERCENTILE_SAMPLE = 2_000_000
_LOW_PCT, _HIGH_PCT = 0.5, 99.5


def scale_to_u8(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Linearly map ``[lo, hi]`` to ``0..255`` (rounded, clipped) as uint8."""
    span = hi - lo
    if not np.isfinite(span) or span <= 0:
        return np.zeros(values.shape, dtype=np.uint8)
    out = (np.asarray(values, dtype=np.float32) - np.float32(lo)) * np.float32(255.0 / span)
    np.clip(out, 0, 255, out=out)
    np.rint(out, out=out)
    out[np.isnan(out)] = 0
    return out.astype(np.uint8)


def grey(chunk: dict[str, np.ndarray], lo: float, hi: float) -> None:
    """In place: red = green = blue = intensity scaled from ``[lo, hi]`` to 0..255."""
    g = scale_to_u8(chunk["intensity"], lo, hi)
    chunk["red"], chunk["green"], chunk["blue"] = g, g.copy(), g.copy()


class PercentileSampler:
    """Collect a systematic subsample of float intensities, then estimate percentiles."""

    def __init__(self, n_points: int) -> None:
        self.step = max(1, math.ceil(n_points / _PERCENTILE_SAMPLE))
        self.offset = 0
        self.parts: list[np.ndarray] = []

    def add(self, values: np.ndarray, mask: np.ndarray | None = None) -> None:
        n = len(values)
        sel = values[self.offset :: self.step]
        if mask is not None:
            sel = sel[mask[self.offset :: self.step]]
        self.parts.append(np.asarray(sel, dtype=np.float64))
        self.offset = (self.offset - n) % self.step

    def limits(self) -> tuple[float, float]:
        v = np.concatenate(self.parts) if self.parts else np.empty(0)
        v = v[np.isfinite(v)]
        if v.size == 0:
            return 0.0, 0.0
        lo, hi = np.percentile(v, [_LOW_PCT, _HIGH_PCT])
        return float(lo), float(hi)


def percentiles_from_histogram(hist: np.ndarray) -> tuple[float, float]:
    """0.5/99.5 percentiles (lower values) of integer data given as a bincount."""
    total = hist.sum()
    if total == 0:
        return 0.0, 0.0
    cdf = np.cumsum(hist)
    lo = int(np.searchsorted(cdf, total * _LOW_PCT / 100.0, side="left"))
    hi = int(np.searchsorted(cdf, total * _HIGH_PCT / 100.0, side="left"))
    return float(lo), float(hi)


# --------------------------------------------------------------------------------------------
# the public source object
# --------------------------------------------------------------------------------------------
