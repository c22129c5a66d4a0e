"""A pinhole camera photographing procedural forests, with stem masks.

Photo ``i`` of a set renders its own scene drawn from ``seed + i`` (scene settings at
their defaults), from a camera at eye height (1.5-1.8 m above the terrain) at a random
spot inside the plot, with a random heading, a pitch within ``+-max_pitch_deg`` and a
horizontal field of view drawn from ``fov_deg``. Where a ray hits nothing the image
shows a bright sky gradient. The mask is 255 where the first surface hit is a stem.
"""

from __future__ import annotations

import csv
import logging
import math
import os
import time
from dataclasses import dataclass, replace

import numpy as np
from PIL import Image

from cubeseg.errors import ConfigError
from cubeseg.io.files import atomic_output
from cubeseg.synthetic import raycast
from cubeseg.synthetic.checks import assign, number_pair, seed_value
from cubeseg.synthetic.packing import CullTable, PackedScene, cull_table, pack_scene
from cubeseg.synthetic.scene import Scene, make_scene, terrain_height

__all__ = [
    "PHOTO_CSV_COLUMNS",
    "PhotoSettings",
    "Pinhole",
    "pinhole_axes",
    "render_linear",
    "render_photo",
    "write_synthetic_photos",
]

log = logging.getLogger(__name__)

#: Columns of ``photos.csv``.
PHOTO_CSV_COLUMNS = (
    "stem",
    "seed",
    "fov_deg",
    "pitch_deg",
    "heading_deg",
    "x",
    "y",
    "z",
    "eye_height_m",
    "exposure_ev",
    "stem_fraction",
)

_MAX_RANGE_M = 100.0
# Photo scenes: the forest continues around the 40 m plot up to this radius.
_PHOTO_FOREST_RADIUS_M = 70.0


def _camera_pose(scene: Scene, rng: np.random.Generator, fov_deg: float, max_pitch_deg: float):
    """Camera position, heading and pitch: clear of stems and shrubs, several stems in view."""
    R = scene.plot_radius_m
    bh = scene.tree_breast_height_xyz() if scene.n_trees else np.zeros((0, 3))
    best = None
    for _attempt in range(40):
        xy = rng.uniform(-1, 1, 2) * 0.6 * R
        if np.hypot(*xy) > 0.6 * R:
            continue
        if scene.n_trees:
            d = np.hypot(bh[:, 0] - xy[0], bh[:, 1] - xy[1]) - 0.5 * scene.tree_dbh_m
            if d.min() < 0.8:
                continue
        if scene.shrub_xyz.shape[0]:
            ds = np.hypot(*(scene.shrub_xyz[:, :2] - xy).T) - scene.shrub_radius_m
            if ds.min() < 0.4:
                continue
        heading = rng.random() * 360.0
        # Look into the plot, not out of it: the point 25 m ahead stays inside.
        hr = math.radians(heading)
        ahead = xy + 25.0 * np.array([math.cos(hr), math.sin(hr)])
        if np.hypot(*ahead) > R:
            continue
        # Stems within 25 m inside the horizontal field of view.
        n_in = 0
        if scene.n_trees:
            d = np.hypot(bh[:, 0] - xy[0], bh[:, 1] - xy[1])
            az = np.degrees(np.arctan2(bh[:, 1] - xy[1], bh[:, 0] - xy[0]))
            off = (az - heading + 180.0) % 360.0 - 180.0
            n_in = int(np.sum((np.abs(off) < 0.45 * fov_deg) & (d < 25.0) & (d > 1.0)))
        if best is None or n_in > best[0]:
            best = (n_in, xy, heading)
        if n_in >= 4:
            break
    if best is None:  # dense shrubs everywhere: take the plot centre
        best = (0, np.zeros(2), rng.random() * 360.0)
    _, xy, heading = best
    eye = rng.uniform(1.5, 1.8)
    pitch = rng.uniform(-max_pitch_deg, max_pitch_deg)
    z = float(terrain_height(scene, xy[0], xy[1])) + eye
    return np.array([xy[0], xy[1], z]), float(heading), float(pitch), float(eye)


def pinhole_axes(heading_deg: float, pitch_deg: float) -> tuple[np.ndarray, ...]:
    """Unit ``(forward, right, up)`` axes of a z-up pinhole camera without roll."""
    h = math.radians(heading_deg)
    p = math.radians(pitch_deg)
    fwd = np.array([math.cos(p) * math.cos(h), math.cos(p) * math.sin(h), math.sin(p)])
    right = np.array([math.sin(h), -math.cos(h), 0.0])
    return fwd, right, np.cross(right, fwd)


@dataclass(frozen=True, eq=False)
class Pinhole:
    """A z-up pinhole camera without roll (scene frame, metres and degrees).

    ``origin``: camera centre; ``heading_deg``: azimuth of the optical axis (from +x,
    counter-clockwise); ``pitch_deg``: its elevation; ``tan_w, tan_h``: half extents of
    the image plane (tangents of the half fields of view); ``width, height``: pixels.
    """

    origin: np.ndarray
    heading_deg: float
    pitch_deg: float
    tan_w: float
    tan_h: float
    width: int
    height: int

    def rays(self, max_range_m: float) -> raycast.ImageRays:
        """The image's rays for the kernel, up to ``max_range_m``."""
        fwd, right, up = pinhole_axes(self.heading_deg, self.pitch_deg)
        return raycast.ImageRays(
            origin=np.ascontiguousarray(self.origin, dtype=np.float64),
            fwd=fwd,
            right=right,
            up=up,
            tan_w=float(self.tan_w),
            tan_h=float(self.tan_h),
            width=int(self.width),
            height=int(self.height),
            t_max=float(max_range_m),
        )


def _wedge(cull: CullTable, view: raycast.ImageRays, heading_deg: float) -> CullTable:
    """Horizontal wedge culling: the objects whose azimuth interval meets the view."""
    h = math.radians(heading_deg)
    corner_az = []
    for uu in (-view.tan_w, 0.0, view.tan_w):
        for vv in (-view.tan_h, 0.0, view.tan_h):
            d = view.fwd + uu * view.right + vv * view.up
            corner_az.append(math.atan2(d[1], d[0]))
    off = (np.array(corner_az) - h + np.pi) % (2 * np.pi) - np.pi
    half_view = float(np.max(np.abs(off))) + 0.02
    CF = cull.CF
    d_az = np.abs((CF[:, 0] - h + np.pi) % (2 * np.pi) - np.pi)
    return cull.select((CF[:, 1] >= np.pi) | (d_az <= CF[:, 1] + half_view))


def render_linear(
    scene: Scene,
    pinhole: Pinhole,
    *,
    packed: PackedScene | None = None,
    max_range_m: float = _MAX_RANGE_M,
) -> tuple[np.ndarray, np.ndarray]:
    """Render the scene through a pinhole: scene colours before any camera response.

    Returns ``(rgb, mask)``: ``(height, width, 3)`` float32 colours on the 8-bit scale
    (not clipped) and the ``(height, width)`` uint8 stem mask (255 stem).
    """
    if packed is None:
        packed = pack_scene(scene)
    view = pinhole.rays(max_range_m)
    cull = _wedge(cull_table(packed, pinhole.origin), view, pinhole.heading_deg)
    return raycast.render_image(view, packed, cull)


def render_photo(
    scene: Scene,
    origin: np.ndarray,
    heading_deg: float,
    pitch_deg: float,
    fov_deg: float,
    width: int,
    height: int,
    *,
    packed: PackedScene | None = None,
    exposure_ev: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one pinhole photo of ``scene`` through the photo camera.

    Parameters
    ----------
    scene
        The scene (scene frame).
    origin
        Camera centre (scene frame, m).
    heading_deg, pitch_deg
        Azimuth of the optical axis (from +x, counter-clockwise) and its elevation.
    fov_deg
        Horizontal field of view; the vertical one follows from ``height / width``.
    width, height
        Image size in pixels.
    packed
        Output of :func:`cubeseg.synthetic.packing.pack_scene` for ``scene`` (computed
        when omitted).
    exposure_ev
        The photo's exposure (stops): colours are scaled by ``2 ** exposure_ev``, then
        clipped at 255 (the photo camera's linear response, unlike the scanner's camera
        in :mod:`cubeseg.synthetic.tlscamera`).

    Returns
    -------
    (rgb, mask)
        ``(height, width, 3)`` uint8 image and ``(height, width)`` uint8 mask (255 stem).

    Notes
    -----
    Memory: about 20 bytes per pixel.
    """
    tan_w = math.tan(math.radians(fov_deg) / 2)
    tan_h = tan_w * height / width
    pinhole = Pinhole(origin, heading_deg, pitch_deg, tan_w, tan_h, width, height)
    rgb, mask = render_linear(scene, pinhole, packed=packed)
    if exposure_ev:
        rgb *= np.float32(2.0**exposure_ev)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8), mask


_WHAT = "synthetic_photos setting"


@dataclass(frozen=True)
class PhotoSettings:
    """The settings of a synthetic photo set (the config schema's ``synthetic_photos``),
    checked and normalised on creation (a bad value raises
    :class:`~cubeseg.errors.ConfigError` naming the key).

    Attributes
    ----------
    seed
        First seed; photo ``i`` renders a scene drawn from ``seed + i``.
    count
        Number of photos.
    width, height
        Image size in pixels (at least 32).
    fov_deg
        Range ``[low, high]`` of the horizontal field of view (deg), uniform.
    max_pitch_deg
        Largest camera pitch up or down (deg, 0..45).
    exposure_ev
        Range ``[low, high]`` of each photo's exposure (stops, uniform): a handheld
        camera's own metering, with a linear response clipped at 255.
    """

    seed: int
    count: int = 150
    width: int = 640
    height: int = 480
    fov_deg: tuple[float, float] = (50, 70)
    max_pitch_deg: float = 10.0
    exposure_ev: tuple[float, float] = (-0.4, 0.4)

    def __post_init__(self) -> None:
        seed = seed_value(_WHAT, self.seed)
        if int(self.count) < 1:
            raise ConfigError(f"{_WHAT} count={self.count!r}: expected >= 1")
        if int(self.width) < 32 or int(self.height) < 32:
            raise ConfigError(
                f"synthetic_photos settings width={self.width!r}, height={self.height!r}: "
                "expected >= 32 pixels"
            )
        fov = number_pair(_WHAT, "fov_deg", self.fov_deg, "[low, high] in degrees")
        if not 0 < fov[0] <= fov[1] < 180:
            raise ConfigError(f"{_WHAT} fov_deg={self.fov_deg!r}: expected 0 < low <= high < 180")
        ev = number_pair(_WHAT, "exposure_ev", self.exposure_ev, "[low, high] stops")
        if not -4 <= ev[0] <= ev[1] <= 4:
            raise ConfigError(
                f"{_WHAT} exposure_ev={self.exposure_ev!r}: expected -4 <= low <= high <= 4"
            )
        if not 0 <= self.max_pitch_deg <= 45:
            raise ConfigError(f"{_WHAT} max_pitch_deg={self.max_pitch_deg!r}: expected 0..45")
        normalised = {
            "seed": seed,
            "count": int(self.count),
            "width": int(self.width),
            "height": int(self.height),
            "fov_deg": fov,
            "max_pitch_deg": float(self.max_pitch_deg),
            "exposure_ev": ev,
        }
        assign(self, normalised)


def _photo(s: PhotoSettings, i: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """Photo ``i`` of the set: image, mask and its row of ``photos.csv`` (but ``stem``)."""
    seed = s.seed + i
    # The forest goes on beyond the plot up to the camera's range.
    scene = make_scene(seed, outer_radius_m=_PHOTO_FOREST_RADIUS_M)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xCA3E4A]))
    fov = float(rng.uniform(*s.fov_deg))
    origin, heading, pitch, eye = _camera_pose(scene, rng, fov, s.max_pitch_deg)
    ev = float(rng.uniform(*s.exposure_ev))
    rgb, mask = render_photo(scene, origin, heading, pitch, fov, s.width, s.height, exposure_ev=ev)
    row = (
        [seed, round(fov, 4), round(pitch, 4), round(heading, 4)]
        + [round(float(v), 4) for v in origin]
        + [round(eye, 4), round(ev, 4), round(float(np.mean(mask > 0)), 5)]
    )
    return rgb, mask, row


def write_synthetic_photos(
    out_dir: str | os.PathLike[str],
    settings: PhotoSettings | None = None,
    /,
    *,
    threads: int = 1,
    **keywords,
) -> dict:
    """Render a synthetic photo set with stem masks.

    Parameters
    ----------
    out_dir
        Output folder (written atomically): ``images/NNN.png`` (RGB), ``masks/NNN.png``
        (L, 255 stem, 0 else) and ``photos.csv``.
    settings
        The set's settings (:class:`PhotoSettings`), or none and its fields as keywords
        (``seed``, ``count``, ``width``, ``height``, ``fov_deg``, ``max_pitch_deg``,
        ``exposure_ev``).
    threads
        Numba threads (results do not depend on it).

    Returns
    -------
    dict
        ``path, count, width, height, mean_stem_fraction, seconds``.

    Notes
    -----
    Memory: one scene (a few MB of ground rasters) and one image at a time.
    """
    t0 = time.perf_counter()
    if settings is None:
        settings = PhotoSettings(**keywords)
    elif keywords:
        settings = replace(settings, **keywords)
    s = settings
    n_digits = max(3, len(str(s.count - 1)))
    rows = []
    with raycast.numba_threads(threads), atomic_output(out_dir, directory=True) as tmp:
        (tmp / "images").mkdir()
        (tmp / "masks").mkdir()
        for i in range(s.count):
            rgb, mask, row = _photo(s, i)
            stem = f"{i:0{n_digits}d}"
            Image.fromarray(rgb).save(tmp / "images" / f"{stem}.png", compress_level=3)
            Image.fromarray(mask).save(tmp / "masks" / f"{stem}.png", compress_level=3)
            rows.append([stem, *row])
            log.info("photo %s (seed %d): stem fraction %.3f", stem, row[0], row[-1])
        with open(tmp / "photos.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(PHOTO_CSV_COLUMNS)
            w.writerows(rows)
    summary = {
        "path": str(out_dir),
        "count": s.count,
        "width": s.width,
        "height": s.height,
        "mean_stem_fraction": float(np.mean([r[-1] for r in rows])),
        "seconds": time.perf_counter() - t0,
    }
    log.info("synthetic photos %s: %d photos in %.1f s", out_dir, s.count, summary["seconds"])
    return summary
