"""Scanner poses: quaternions, rotation matrices, and applying a pose to a chunk of points."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["apply_pose", "matrix_to_quaternion", "quaternion_to_matrix"]


def quaternion_to_matrix(q: np.ndarray | list[float]) -> np.ndarray:
    """Return the 3x3 rotation matrix of a quaternion ``[w, x, y, z]`` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(r: np.ndarray) -> list[float]:
    """Return the quaternion ``[w, x, y, z]`` (w >= 0) of a 3x3 rotation matrix."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    qa = np.asarray(q)
    qa /= np.linalg.norm(qa)
    if qa[0] < 0:
        qa = -qa
    return [float(v) for v in qa]


def apply_pose(chunk: dict[str, np.ndarray], rotation: np.ndarray, translation: np.ndarray) -> None:
    """In place: p <- R p + t for the x, y, z arrays of a chunk."""
    x, y, z = chunk["x"], chunk["y"], chunk["z"]
    r = rotation
    nx = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + translation[0]
    ny = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + translation[1]
    nz = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + translation[2]
    chunk["x"], chunk["y"], chunk["z"] = nx, ny, nz
