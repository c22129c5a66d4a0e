"""Seeded procedural forest scenes and their simulated sensors.

* :func:`make_scene` draws a conifer forest plot (terrain, tapered leaning stems with
  species-like bark, porous crowns, shrubs, fallen logs, poles, litter and shadows) from
  :class:`SceneSettings`.
* :func:`write_synthetic_scan` / :func:`scan_synthetic` simulate a single-station
  VZ-400-like TLS (:class:`ScanSettings`) and write / return the coloured point cloud
  with ground truth.
* :func:`write_synthetic_photos` renders pinhole photos with stem masks
  (:class:`PhotoSettings`).

Formats are described in ``docs/synthetic.md``.
"""

from __future__ import annotations

from cubeseg.synthetic.camera import PhotoSettings, render_photo, write_synthetic_photos
from cubeseg.synthetic.scanner import (
    SCAN_FIELDS,
    ScanSettings,
    scan_geometry,
    scan_ground_truth,
    scan_synthetic,
    write_synthetic_scan,
)
from cubeseg.synthetic.scene import SPECIES, Scene, SceneSettings, make_scene, terrain_height

__all__ = [
    "SCAN_FIELDS",
    "SPECIES",
    "PhotoSettings",
    "ScanSettings",
    "Scene",
    "SceneSettings",
    "make_scene",
    "render_photo",
    "scan_geometry",
    "scan_ground_truth",
    "scan_synthetic",
    "terrain_height",
    "write_synthetic_photos",
    "write_synthetic_scan",
]
