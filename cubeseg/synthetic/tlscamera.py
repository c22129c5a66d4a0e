"""The scanner's own camera: how a TLS colours its points (not how a photographer sees).

A RIEGL VZ-400 colours its points from a ring of photos taken by a camera mounted on the
scanner head: the head turns to ``shots`` azimuths (8 shots 45 deg apart by default)
and the camera takes one picture at each, in one or more rows of tilt. Each point then
takes the colour of the pixel it projects to in the shot whose centre azimuth is
nearest (RiSCAN's "nearest to image centre"). This module simulates that:

* every shot is rendered as a pinhole image from the camera's own centre, which sits
  ``offset_m`` (forward, left, up in the head frame) from the laser's centre, so at depth
  edges a point takes the colour of what the camera saw in front of or behind it;
* the shot's true orientation differs from the calibrated one by a small
  misregistration, so points near a silhouette sample the background (and the reverse);
* each shot has its own exposure and white balance; the camera has its own tone curve
  (gamma, black and white clipping) and saturation, different from the photo camera's;
  vignetting darkens the shot towards its edges; where two shots meet, the colour jumps
  (seams);
* the images are stored as 8-bit (as the camera's JPEGs) and sampled bilinearly.

All draws come from the scan seed. See ``docs/synthetic.md``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np
from numba import njit, prange

from cubeseg.errors import ConfigError
from cubeseg.synthetic.camera import Pinhole, pinhole_axes, render_linear
from cubeseg.synthetic.checks import assign, number_pair
from cubeseg.synthetic.packing import PackedScene
from cubeseg.synthetic.scene import Scene
from cubeseg.synthetic.shading import clamped_cell

__all__ = [
    "CAMERA_DEFAULTS",
    "CameraShot",
    "ScannerCamera",
    "ShotImages",
    "camera_rows",
    "colour_points",
    "plan_shots",
    "render_shots",
    "shot_index",
    "shot_tables",
    "take_shots",
    "tone_map",
]

# The camera's clipping: values below BLACK become 0, above WHITE saturate (the photo
# camera clips only at 255).
_BLACK = 0.02
_WHITE = 0.9
# Largest elevation span of one row of shots (deg); wider scans get more rows.
_MAX_ROW_SPAN_DEG = 100.0
# Margin around the area a shot must cover (deg): parallax of near points, misregistration.
_MARGIN_DEG = 3.0
_MAX_RANGE_M = 400.0


def _camera_pair(name: str, value, lo_min: float, hi_max: float) -> tuple[float, float]:
    lo, hi = number_pair("synthetic setting", name, value, "two numbers [low, high]")
    if not lo_min <= lo <= hi <= hi_max:
        raise ConfigError(
            f"synthetic setting {name}={value!r}: expected {lo_min} <= low <= high <= {hi_max}"
        )
    return lo, hi


def _check_shots(shots) -> int:
    if isinstance(shots, bool) or not isinstance(shots, int | np.integer) or shots < 0:
        raise ConfigError(
            f"synthetic setting camera_shots={shots!r}: expected an integer >= 3, or 0 "
            "for points coloured by the true surface colour (no scanner camera)"
        )
    if 0 < shots < 3:
        raise ConfigError(
            f"synthetic setting camera_shots={shots!r}: expected >= 3 (a ring of shots "
            "around the scanner; 8 at 45 degrees is the usual), or 0 for no camera"
        )
    return int(shots)


def _check_offset(value) -> tuple[float, float, float]:
    try:
        offset = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        offset = ()
    if len(offset) != 3 or not all(math.isfinite(v) for v in offset):
        raise ConfigError(
            f"synthetic setting camera_offset_m={value!r}: expected three "
            "numbers [forward, left, up] in metres, e.g. [0.0, 0.1, 0.12]"
        )
    if math.hypot(*offset) > 1.0:
        raise ConfigError(
            f"synthetic setting camera_offset_m={value!r}: the camera sits "
            "more than 1 m from the laser's centre; a scanner-mounted camera is 0.1-0.2 m"
        )
    return offset  # type: ignore[return-value]


@dataclass(frozen=True)
class ScannerCamera:
    """The scanner camera's settings (config keys ``camera_<field>`` of ``synthetic_scan``,
    :data:`CAMERA_DEFAULTS`), checked and normalised on creation (a bad value raises
    :class:`~cubeseg.errors.ConfigError` naming the key)."""

    shots: int = 8
    offset_m: tuple[float, float, float] = (0.0, 0.1, 0.12)
    pixel_deg: float | None = None
    exposure_ev: tuple[float, float] = (-0.6, 0.6)
    white_balance: tuple[float, float] = (0.8, 1.2)
    gamma: tuple[float, float] = (0.7, 1.5)
    saturation: tuple[float, float] = (0.55, 0.85)
    vignetting: float = 0.35
    misregistration_deg: float = 0.2

    def __post_init__(self) -> None:
        shots = _check_shots(self.shots)
        offset = _check_offset(self.offset_m)
        pixel = self.pixel_deg
        if pixel is not None and not (isinstance(pixel, int | float) and 0.005 <= pixel <= 2):
            raise ConfigError(
                f"synthetic setting camera_pixel_deg={pixel!r}: expected 0.005..2 degrees, or "
                "null for the scan's angular step"
            )
        vig = self.vignetting
        mis = self.misregistration_deg
        if not isinstance(vig, int | float) or not 0 <= vig <= 0.9:
            raise ConfigError(f"synthetic setting camera_vignetting={vig!r}: expected 0..0.9")
        if not isinstance(mis, int | float) or not 0 <= mis <= 2:
            raise ConfigError(
                f"synthetic setting camera_misregistration_deg={mis!r}: expected 0..2 degrees"
            )
        normalised = {
            "shots": shots,
            "offset_m": offset,
            "pixel_deg": None if pixel is None else float(pixel),
            "exposure_ev": _camera_pair("camera_exposure_ev", self.exposure_ev, -4.0, 4.0),
            "white_balance": _camera_pair("camera_white_balance", self.white_balance, 0.3, 3.0),
            "gamma": _camera_pair("camera_gamma", self.gamma, 0.3, 3.0),
            "saturation": _camera_pair("camera_saturation", self.saturation, 0.0, 2.0),
            "vignetting": float(vig),
            "misregistration_deg": float(mis),
        }
        assign(self, normalised)

    @classmethod
    def from_settings(cls, settings: Mapping) -> ScannerCamera:
        """The camera of the ``camera_*`` keys of ``settings`` (other keys are ignored)."""
        n = len(_PREFIX)
        return cls(**{k[n:]: v for k, v in settings.items() if k in CAMERA_DEFAULTS})


_PREFIX = "camera_"
#: Settings of the scanner camera (config keys ``camera_*`` of ``synthetic_scan``) and
#: their defaults: the fields of :class:`ScannerCamera`.
CAMERA_DEFAULTS: dict[str, object] = {_PREFIX + f.name: f.default for f in fields(ScannerCamera)}


@dataclass
class CameraShot:
    """One shot of the scanner camera (scene frame unless said otherwise).

    ``centre``: camera centre; ``fwd, right, up``: the calibrated (nominal) axes that
    points are projected with; ``true_heading_deg, true_pitch_deg``: the orientation the
    image was really taken with; ``tan_w, tan_h``: half extents of the image plane;
    ``width, height``: pixels; ``gain``: exposure x white balance per channel (r, g, b).
    """

    row: int
    azimuth_deg: float
    tilt_deg: float
    centre: np.ndarray
    fwd: np.ndarray
    right: np.ndarray
    up: np.ndarray
    true_heading_deg: float
    true_pitch_deg: float
    tan_w: float
    tan_h: float
    width: int
    height: int
    gain: np.ndarray

    @property
    def pinhole(self) -> Pinhole:
        """The camera the image was really taken with (true orientation)."""
        return Pinhole(
            self.centre, self.true_heading_deg, self.true_pitch_deg, self.tan_w, self.tan_h,
            self.width, self.height,
        )  # fmt: skip


def camera_rows(vertical_fov_deg) -> list[tuple[float, float]]:
    """Elevation bands ``(low, high)`` (deg) covered by the rows of shots."""
    lo, hi = (float(v) for v in vertical_fov_deg)
    n = max(1, math.ceil((hi - lo) / _MAX_ROW_SPAN_DEG - 1e-9))
    edges = np.linspace(lo, hi, n + 1)
    return [(float(edges[i]), float(edges[i + 1])) for i in range(n)]


def plan_shots(
    cam: ScannerCamera,
    *,
    seed: int,
    vertical_fov_deg,
    angular_step_deg: float,
    heading_deg: float,
    origin: np.ndarray,
) -> tuple[list[CameraShot], dict]:
    """The shots of one scan and the camera's per-scan response.

    Shot ``row * shots + k`` looks at scanner-frame azimuth ``k * 360 / shots``, tilted to
    the centre of its row's elevation band; it covers the azimuths within
    ``180 / shots`` deg of its centre and its band, plus a margin for parallax and
    misregistration. Returns the shots and ``{"gamma": g, "saturation": s}``.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA3E7A]))
    gamma = float(rng.uniform(*cam.gamma))
    saturation = float(rng.uniform(*cam.saturation))
    pixel = cam.pixel_deg if cam.pixel_deg is not None else float(angular_step_deg)
    tan_px = math.tan(math.radians(pixel))
    half_az = 180.0 / cam.shots
    margin = _MARGIN_DEG + cam.misregistration_deg
    shots: list[CameraShot] = []
    for row, (b_lo, b_hi) in enumerate(camera_rows(vertical_fov_deg)):
        tilt = 0.5 * (b_lo + b_hi)
        # Extent of the image plane: the corners and edges of the area the shot covers.
        fwd0, right0, up0 = pinhole_axes(0.0, tilt)
        azs = np.radians(np.linspace(-half_az - margin, half_az + margin, 33))
        els = np.radians(np.linspace(max(b_lo - margin, -89.9), min(b_hi + margin, 89.9), 65))
        A, E = np.meshgrid(azs, els)
        d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1)
        df = d @ fwd0
        tan_w = float(np.max(np.abs(d @ right0) / df))
        tan_h = float(np.max(np.abs(d @ up0) / df))
        width = max(8, math.ceil(2 * tan_w / tan_px))
        height = max(8, math.ceil(2 * tan_h / tan_px))
        for k in range(cam.shots):
            az = k * 360.0 / cam.shots
            head = math.radians(heading_deg + az)
            f, l_, u = cam.offset_m
            centre = origin + np.array(
                [
                    f * math.cos(head) - l_ * math.sin(head),
                    f * math.sin(head) + l_ * math.cos(head),
                    u,
                ]
            )
            fwd, right, up = pinhole_axes(heading_deg + az, tilt)
            err_h, err_p = rng.uniform(-1, 1, 2) * cam.misregistration_deg
            ev = rng.uniform(*cam.exposure_ev)
            wb = rng.uniform(*cam.white_balance, 2)
            gain = (2.0**ev) * np.array([wb[0], 1.0, wb[1]])
            shots.append(
                CameraShot(
                    row=row,
                    azimuth_deg=az,
                    tilt_deg=tilt,
                    centre=centre,
                    fwd=fwd,
                    right=right,
                    up=up,
                    true_heading_deg=heading_deg + az + float(err_h),
                    true_pitch_deg=tilt + float(err_p),
                    tan_w=tan_w,
                    tan_h=tan_h,
                    width=width,
                    height=height,
                    gain=gain,
                )
            )
    return shots, {"gamma": gamma, "saturation": saturation}


def tone_map(x: np.ndarray, gamma: float, saturation: float) -> np.ndarray:
    """The camera's tone curve on exposed linear values ``x`` (..., 3) in 0..1-ish.

    ``x ** gamma``, then black and white clipping (below 0.02 -> 0, above 0.9 -> 1),
    then saturation around the luma; returns float32 in [0, 1].
    """
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, None)
    y = np.power(x, np.float32(gamma))
    y = (y - _BLACK) / (_WHITE - _BLACK)
    np.clip(y, 0.0, 1.0, out=y)
    lum = y @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    y = lum[..., None] + np.float32(saturation) * (y - lum[..., None])
    np.clip(y, 0.0, 1.0, out=y)
    return y


def _tone(rgb: np.ndarray, shot: CameraShot, response: dict, vignetting: float) -> np.ndarray:
    """The camera's 8-bit image from a rendered scene image (8-bit-scale floats)."""
    h, w = rgb.shape[:2]
    u = (np.arange(w) + 0.5) / w * 2.0 - 1.0
    v = (np.arange(h) + 0.5) / h * 2.0 - 1.0
    rho2 = 0.5 * (u[None, :] ** 2 + v[:, None] ** 2)  # 1 at the corners
    vig = (1.0 - vignetting * rho2).astype(np.float32)
    x = rgb * (shot.gain.astype(np.float32) / 255.0)[None, None, :] * vig[:, :, None]
    y = tone_map(x, response["gamma"], response["saturation"])
    return np.rint(y * 255.0).astype(np.uint8)


def render_shots(
    scene: Scene,
    packed: PackedScene,
    shots: list[CameraShot],
    response: dict,
    cam: ScannerCamera,
) -> tuple[np.ndarray, np.ndarray]:
    """Render and tone-map every shot.

    Returns ``(pixels, offsets)``: all 8-bit images flattened into one uint8 array
    (row-major, 3 channels) and each shot's start offset in it.
    """
    sizes = [s.width * s.height * 3 for s in shots]
    offsets = np.zeros(len(shots) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(sizes)
    pixels = np.empty(int(offsets[-1]), dtype=np.uint8)
    for i, shot in enumerate(shots):
        rgb, _ = render_linear(scene, shot.pinhole, packed=packed, max_range_m=_MAX_RANGE_M)
        pixels[offsets[i] : offsets[i + 1]] = _tone(rgb, shot, response, cam.vignetting).ravel()
    return pixels, offsets[:-1]


def shot_tables(shots: list[CameraShot]) -> dict[str, np.ndarray]:
    """The shots as flat arrays for :func:`colour_points`."""
    return {
        "C": np.array([s.centre for s in shots], dtype=np.float64).reshape(-1, 3),
        "F": np.array([s.fwd for s in shots], dtype=np.float64).reshape(-1, 3),
        "R": np.array([s.right for s in shots], dtype=np.float64).reshape(-1, 3),
        "U": np.array([s.up for s in shots], dtype=np.float64).reshape(-1, 3),
        "T": np.array([[s.tan_w, s.tan_h] for s in shots], dtype=np.float64).reshape(-1, 2),
        "WH": np.array([[s.width, s.height] for s in shots], dtype=np.int64).reshape(-1, 2),
    }


def shot_index(
    cam: ScannerCamera, vertical_fov_deg, az_deg: np.ndarray, el_deg: np.ndarray
) -> np.ndarray:
    """Shot of each ray: the row of its elevation, the shot of the nearest centre azimuth."""
    rows = camera_rows(vertical_fov_deg)
    edges = np.array([b for _, b in rows[:-1]])
    row = np.searchsorted(edges, el_deg, side="right")
    step = 360.0 / cam.shots
    k = np.floor((np.asarray(az_deg) % 360.0 + 0.5 * step) / step).astype(np.int64) % cam.shots
    return (row * cam.shots + k).astype(np.int64)


@njit(parallel=True, cache=True)
def _sample(px, py, pz, shot, C, F, R, U, T, WH, pixels, offsets, out):
    """Bilinear colour of each point in its shot (8-bit scale floats, edge-clamped)."""
    n = px.shape[0]
    for i in prange(n):
        k = shot[i]
        dx = px[i] - C[k, 0]
        dy = py[i] - C[k, 1]
        dz = pz[i] - C[k, 2]
        df = dx * F[k, 0] + dy * F[k, 1] + dz * F[k, 2]
        if df < 1e-9:
            df = 1e-9
        u = (dx * R[k, 0] + dy * R[k, 1] + dz * R[k, 2]) / df / T[k, 0]
        v = (dx * U[k, 0] + dy * U[k, 1] + dz * U[k, 2]) / df / T[k, 1]
        w = WH[k, 0]
        h = WH[k, 1]
        ix, iy, ax, ay = clamped_cell((u + 1.0) * 0.5 * w - 0.5, (1.0 - v) * 0.5 * h - 0.5, w, h)
        base = offsets[k]
        for c in range(3):
            p00 = pixels[base + (iy * w + ix) * 3 + c]
            p01 = pixels[base + (iy * w + ix + 1) * 3 + c]
            p10 = pixels[base + ((iy + 1) * w + ix) * 3 + c]
            p11 = pixels[base + ((iy + 1) * w + ix + 1) * 3 + c]
            top = p00 * (1.0 - ax) + p01 * ax
            bot = p10 * (1.0 - ax) + p11 * ax
            out[i, c] = top * (1.0 - ay) + bot * ay


def colour_points(
    points: np.ndarray,
    shot: np.ndarray,
    tables: dict[str, np.ndarray],
    pixels: np.ndarray,
    offsets: np.ndarray,
) -> np.ndarray:
    """``(N, 3)`` float32 colours (8-bit scale) of scene-frame ``points`` in their shots."""
    out = np.zeros((points.shape[0], 3), dtype=np.float32)
    if points.shape[0]:
        _sample(
            np.ascontiguousarray(points[:, 0]),
            np.ascontiguousarray(points[:, 1]),
            np.ascontiguousarray(points[:, 2]),
            np.ascontiguousarray(shot, dtype=np.int64),
            tables["C"],
            tables["F"],
            tables["R"],
            tables["U"],
            tables["T"],
            tables["WH"],
            pixels,
            offsets,
            out,
        )
    return out


@dataclass(frozen=True, eq=False)
class ShotImages:
    """The scanner camera's shots of one scan, rendered and tone-mapped, ready to colour
    points (:meth:`colour`)."""

    camera: ScannerCamera
    vertical_fov_deg: tuple[float, float]
    tables: dict[str, np.ndarray]
    pixels: np.ndarray
    offsets: np.ndarray

    def colour(self, points: np.ndarray, az_deg: np.ndarray, el_deg: np.ndarray) -> np.ndarray:
        """``(N, 3)`` float32 colours (8-bit scale) of scene-frame ``points`` seen by the
        scanner at scanner-frame azimuths ``az_deg`` and elevations ``el_deg``."""
        k = shot_index(self.camera, self.vertical_fov_deg, az_deg, el_deg)
        return colour_points(points, k, self.tables, self.pixels, self.offsets)


def take_shots(
    cam: ScannerCamera,
    scene: Scene,
    packed: PackedScene,
    *,
    seed: int,
    vertical_fov_deg: tuple[float, float],
    angular_step_deg: float,
    heading_deg: float,
    origin: np.ndarray,
) -> tuple[ShotImages, dict]:
    """Plan, render and tone-map the shots of one scan (:func:`plan_shots`,
    :func:`render_shots`); returns them and the summary's ``camera_*`` figures."""
    t0 = time.perf_counter()
    shots, response = plan_shots(
        cam,
        seed=seed,
        vertical_fov_deg=vertical_fov_deg,
        angular_step_deg=angular_step_deg,
        heading_deg=heading_deg,
        origin=origin,
    )
    pixels, offsets = render_shots(scene, packed, shots, response, cam)
    images = ShotImages(cam, vertical_fov_deg, shot_tables(shots), pixels, offsets)
    summary = {
        "camera_images": len(shots),
        "camera_image_size": [shots[0].width, shots[0].height],
        "camera_gamma": response["gamma"],
        "camera_saturation": response["saturation"],
        "camera_seconds": time.perf_counter() - t0,
    }
    return images, summary
