"""Small checks shared by the synthetic settings (scene, scanner, cameras, photo sets)."""

from __future__ import annotations

import numpy as np

from cubeseg.errors import ConfigError

__all__ = ["assign", "number_pair", "seed_value"]


def number_pair(what: str, name: str, value, expected: str) -> tuple[float, float]:
    """``value`` as two floats ``(low, high)``; else :class:`ConfigError`
    ``"{what} {name}={value!r}: expected {expected}"`` (ranges are the caller's)."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} {name}={value!r}: expected {expected}") from None
    return lo, hi


def seed_value(what: str, seed) -> int:
    """``seed`` as an int; :class:`ConfigError` unless it is an integer >= 0."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"{what} seed={seed!r}: expected an integer >= 0")
    return int(seed)


def assign(frozen: object, values: dict) -> None:
    """Set the (checked, normalised) ``values`` on a frozen dataclass in its ``__post_init__``."""
    for name, value in values.items():
        object.__setattr__(frozen, name, value)
