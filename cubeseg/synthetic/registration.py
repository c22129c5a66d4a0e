"""Where a synthetic scan's points are written: its scanner frame, or the plot frame of
several stations with a simulated registration error.

With ``frame: plot`` the true pose maps a scanner-frame point to the plot (scene) frame,
``p = R_true p_s + t_true`` (``t_true`` the scanner's position, ``R_true`` the heading about
z). A surveyor's registration only estimates it: ``R_est = R_err R_true``,
``t_est = t_true + dt``, with ``dt`` ~ N(0, ``registration_sigma_m``) per axis and
``R_err = Rz(c) Ry(b) Rx(a)``, the angles ``a, b, c`` ~ N(0, ``registration_sigma_deg``).
The points are written as ``R_est p_s + t_est``: they carry the registration error
relative to the true forest, and the pose file holds both poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cubeseg.errors import ConfigError
from cubeseg.io.pose import POSE_FRAMES, apply_pose

__all__ = ["Registration", "check_frame", "check_sigma", "register_station", "rotation_xyz"]

# SeedSequence tag of the registration error's draws.
_REGISTRATION_TAG = 0x5E6157


def check_frame(frame) -> str:
    """``frame`` if it is one of :data:`~cubeseg.io.pose.POSE_FRAMES`, else ConfigError."""
    if frame not in POSE_FRAMES:
        raise ConfigError(
            f"synthetic setting frame={frame!r}: expected one of {', '.join(POSE_FRAMES)} "
            "(scanner: each scan in its own frame; plot: the plot's frame, registered)"
        )
    return str(frame)


def check_sigma(name: str, value) -> float:
    """``value`` as a float >= 0 (a standard deviation), else ConfigError naming ``name``."""
    try:
        sigma = float(value)
    except (TypeError, ValueError):
        sigma = math.nan
    if isinstance(value, bool) or not (math.isfinite(sigma) and sigma >= 0):
        raise ConfigError(
            f"synthetic setting {name}={value!r}: expected a number >= 0 (a standard "
            "deviation; 0 for an exact registration)"
        )
    return sigma


def rotation_xyz(angles_deg) -> np.ndarray:
    """``Rz(c) @ Ry(b) @ Rx(a)`` for angles ``[a, b, c]`` (deg) about x, y and z."""
    a, b, c = np.radians(np.asarray(angles_deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _yaw_deg(rotation: np.ndarray) -> float:
    """Azimuth (deg, [0, 360)) of the x axis a rotation maps the scanner's x axis to."""
    return math.degrees(math.atan2(rotation[1, 0], rotation[0, 0])) % 360.0


def _station_seed(seed: int, station_xy: tuple[float, float]) -> np.random.SeedSequence:
    """The scan seed and the station's position (exact float bits, -0.0 as 0.0)."""
    bits = [int(np.float64(v + 0.0).view(np.uint64)) for v in station_xy]
    return np.random.SeedSequence([int(seed), _REGISTRATION_TAG, *bits])


@dataclass(frozen=True, eq=False)
class Registration:
    """A station's true and estimated pose in the frame its points are written in."""

    frame: str
    rotation: np.ndarray
    translation: np.ndarray
    true_rotation: np.ndarray
    true_translation: np.ndarray
    translation_error_m: np.ndarray
    rotation_error_deg: np.ndarray
    sigma_m: float
    sigma_deg: float

    def apply(self, part: dict[str, np.ndarray]) -> None:
        """In place: scanner-frame points -> the written frame (nothing for ``scanner``)."""
        if self.frame != "scanner":
            apply_pose(part, self.rotation, self.translation)

    def as_dict(self) -> dict:
        """The pose file's content (plain floats and lists; see ``docs/synthetic.md``)."""
        return {
            "frame": self.frame,
            "origin": self.translation.tolist(),
            "yaw_deg": _yaw_deg(self.rotation),
            "rotation": self.rotation.tolist(),
            "true_origin": self.true_translation.tolist(),
            "true_yaw_deg": _yaw_deg(self.true_rotation),
            "translation_error_m": self.translation_error_m.tolist(),
            "rotation_error_deg": self.rotation_error_deg.tolist(),
            "registration_sigma_m": self.sigma_m,
            "registration_sigma_deg": self.sigma_deg,
        }


def register_station(
    frame: str,
    seed: int,
    origin: np.ndarray,
    heading_deg: float,
    sigmas: tuple[float, float],
) -> Registration:
    """The pose a scan is written with: identity for ``frame="scanner"``; for ``"plot"``
    the true pose (scanner at ``origin``, x axis at ``heading_deg``) with an error drawn
    from ``seed`` and the station's (x, y) at ``sigmas = (sigma_m, sigma_deg)``."""
    eye, zero = np.eye(3), np.zeros(3)
    if frame == "scanner":
        return Registration(frame, eye, zero, eye, zero, zero, zero, 0.0, 0.0)
    sigma_m, sigma_deg = sigmas
    z = np.random.default_rng(_station_seed(seed, (origin[0], origin[1]))).standard_normal(6)
    dt, angles = sigma_m * z[:3], sigma_deg * z[3:]
    r_true = rotation_xyz([0.0, 0.0, heading_deg])
    t_true = np.asarray(origin, dtype=np.float64).copy()
    r_est = rotation_xyz(angles) @ r_true
    return Registration(
        frame, r_est, t_true + dt, r_true, t_true, dt, angles, float(sigma_m), float(sigma_deg)
    )
