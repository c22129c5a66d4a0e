"""The one IoU rule of cubeseg: intersection over union, NaN when the union is empty.

An empty union (no stem in the truth and none predicted) has no IoU: it is NaN, never 1.0
or 0.0, everywhere cubeseg reports one (the training's validation IoU, the colour
baseline's training IoU, the image and point IoU of ``results/metrics.csv``). Means over
images skip such NaNs; the training keeps the last epoch's weights when no epoch has a
validation IoU (docs/segmentation.md).

>>> iou(3, 4), iou(0, 5)
(0.75, 0.0)
>>> iou(0, 0)
nan
"""

from __future__ import annotations

import math

__all__ = ["iou"]


def iou(intersection: float, union: float) -> float:
    """``intersection / union`` as a float; NaN when the union is empty (no stem in either)."""
    return float(intersection) / float(union) if union else math.nan
