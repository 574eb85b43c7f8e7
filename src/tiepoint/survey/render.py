"""A synthetic aerial survey with known truth, rendered by Tiepoint itself.

The terrain's relief is the Jacksboro fault DEM that ships with matplotlib
(``sample_data/jacksboro_fault_dem.npz``), rescaled to a few metres of
relief; the ground texture is a seeded mosaic of 12 m fields cut from
matplotlib's ``grace_hopper.jpg`` photograph, tinted, shaded by the DEM's
hillshade and sprinkled with fine detail; black-and-white survey targets sit
at known ground coordinates.  A nadir grid of cameras with realistic forward
and side overlap flies serpentine lines over it; each image is ray-cast onto
the height field (fixed-point ray/height-field intersection, 2x supersampled
then area-averaged).

Two terrains give the same kind of ground.  ``raster`` holds the block as
one grid at ``ground_resolution`` (DEM stretched over the block): the
survey of earlier versions, byte for byte (but for the true camera, written
as RADIAL since renderer 3), and about 60 bytes a cell, so only for small
blocks.  ``procedural`` evaluates the ground where each ray
lands (the DEM at 0.5 m cells, mirrored to cover any block; each field's
crop, orientation and tint drawn once; the fine detail from two wrapped
noise tiles of coprime sizes), so memory stays that of one image at any
block size.  ``auto`` takes the raster while it has at most
``RASTER_MAX_CELLS`` cells.

Optional: a real lens (COLMAP's ``RADIAL`` ``k1, k2``; with ``k2 = 0`` it
is ``SIMPLE_RADIAL``'s one-term lens; each pixel's ray is COLMAP's own
undistortion of that pixel, so the true camera projects exactly what the
image shows), and a real place: with
``crs`` (a projected CRS in metres, e.g. ``EPSG:32632``) the block's local
frame sits at ``origin`` in it, every image carries GPS latitude, longitude
and altitude in its EXIF as a drone writes them (optionally with seeded
noise), and ``gcp_list.txt`` is written in that CRS.

Written out: ``bright/`` (the clean renders), ``dark/`` (darkened, vignetted
and noisy like a dusk flight or a lamp-lit tunnel), ``truth/`` (a COLMAP
model with the true cameras), ``terrain.npz`` (the true height grid),
``targets.csv`` (the targets, survey frame), an OpenDroneMap
``gcp_list.txt`` with the targets' true pixel positions, and ``survey.json``
with every setting, the frame, each camera's centre and GPS fix, and the
size and SHA-256 of every file (written last: a survey is complete when it
checks out against it, see :func:`survey_problem`).  Images are JPEGs with
EXIF focal length (35 mm equivalent), as a camera writes them.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import matplotlib.cbook as cbook
import numba as nb
import numpy as np
import pycolmap
from PIL import Image, TiffImagePlugin

from ..degrade import low_light, vignette
from ..io.files import write_atomic
from ..runtime import pool_size, process_pool
from ..io.images import list_images

#: bump when the same spec would render other files, so a kept survey is rendered again
RENDERER = 3  # 3: the true camera is RADIAL (k2 = 0 for a one-term lens); the images are those of 2
#: the largest raster terrain ``auto`` takes (cells; about 60 bytes each while it is made)
RASTER_MAX_CELLS = 24_000_000
#: the frame of a survey without ``crs``: local metres, X east, Y north, Z up
LOCAL_FRAME = "+proj=tmerc +lat_0=0 +lon_0=0 +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
#: a consumer drone lens for ``demo --lens`` (COLMAP RADIAL k1, k2: about 3 % barrel in the corners)
DRONE_LENS = (-0.08, 0.03)
FIELD_M = 12.0  # the texture's fields
CAST_ITERATIONS = 8  # fixed-point steps of the ray/height-field intersection
DEM_CELL_M = 0.5  # the procedural terrain's DEM cell
_NOISE_TILES = (1021, 1031)  # the procedural detail: two wrapped tiles, repeating together every ~84 km
_PALETTE = np.array([[0.55, 0.62, 0.35], [0.62, 0.55, 0.40], [0.45, 0.55, 0.30],
                     [0.70, 0.64, 0.50], [0.50, 0.45, 0.35], [0.60, 0.66, 0.45]], np.float32)
_IMAGE = re.compile(r"IMG_\d{4,}\.jpg")


@dataclass
class SurveySpec:
    """The flight: a ``cols`` x ``rows`` nadir grid at ``altitude`` metres.

    ``terrain``: ``auto``, ``raster`` or ``procedural`` (module docstring).
    ``crs``: empty for the local frame without GPS, or a projected CRS in
    metres (``EPSG:32632``, a PROJ string, ``WGS84 UTM 32N``) in which the
    local frame's origin lies at ``origin`` (easting, northing, height);
    the images then carry GPS, each fix off the true centre by
    ``gps_noise_m`` (standard deviation per axis, metres; seeded).  ``k1``,
    ``k2``: radial distortion of the lens (COLMAP's RADIAL model).
    """

    cols: int = 5
    rows: int = 4
    width: int = 640
    height: int = 480
    focal_35mm: float = 30.0
    altitude: float = 60.0
    forward_overlap: float = 0.75
    side_overlap: float = 0.6
    relief: float = 8.0
    ground_resolution: float = 0.04
    targets: int = 9
    tilt_deg: float = 2.0
    seed: int = 0
    # darkening (the "dark" set)
    dark_gamma: float = 2.2
    dark_beta: float = 0.35
    dark_peak: float = 40.0
    dark_sigma: float = 0.012
    dark_vignette: float = 0.75
    # scale, place and lens
    terrain: str = "auto"
    crs: str = ""
    origin: tuple[float, float, float] = (500000.0, 5300000.0, 600.0)  # UTM 32N: 47.8 N 9.0 E, farmland
    gps_noise_m: float = 0.0
    k1: float = 0.0
    k2: float = 0.0

    def __post_init__(self) -> None:
        self.origin = tuple(float(v) for v in self.origin)
        if self.cols < 1 or self.rows < 1 or self.width < 16 or self.height < 16:
            raise ValueError("a survey needs at least 1 x 1 images of 16 x 16 pixels")
        if self.terrain not in ("auto", "raster", "procedural"):
            raise ValueError(f"terrain {self.terrain!r} is not one of auto, raster, procedural")
        if self.seed < 0:
            raise ValueError("the survey's seed must be 0 or more")
        if not self.gps_noise_m >= 0:
            raise ValueError("gps_noise_m must be 0 or more")
        if self.gps_noise_m and not self.crs:
            raise ValueError("gps_noise_m needs a crs: GPS is written only where the survey has a real place")
        if self.crs:
            _crs(self.crs)
        # the lens must map the frame one to one: r (1 + k1 r^2 + k2 r^4) rising out to the corners
        r = np.linspace(0.0, 1.05 * math.hypot(self.width, self.height) / 2 / self.focal_px, 200)
        if np.any(1 + 3 * self.k1 * r ** 2 + 5 * self.k2 * r ** 4 <= 0):
            raise ValueError(f"lens k1={self.k1:g}, k2={self.k2:g} folds the image over before its corners")

    @classmethod
    def for_images(cls, n: int, **kw) -> "SurveySpec":
        """At least ``n`` images in a block about 4:3 in images."""
        cols = max(2, round(math.sqrt(n * 4 / 3)))
        return cls(cols=cols, rows=max(2, math.ceil(n / cols)), **kw)

    @property
    def focal_px(self) -> float:
        """Focal length in pixels as COLMAP derives it from the EXIF 35 mm
        equivalent (over the diagonal of a 36 x 24 mm frame)."""
        return self.focal_35mm * math.hypot(self.width, self.height) / math.hypot(36.0, 24.0)

    def camera(self, scale: int = 1) -> pycolmap.Camera:
        """The true camera (``scale`` times the pixels, same lens): RADIAL
        f, cx, cy, k1, k2 (k2 = 0 for a one-term lens), the model Tiepoint
        reconstructs with by default, so that the truth can stand in for a
        reconstruction of the survey's databases (``triangulate_points``
        requires the same camera model)."""
        f, cx, cy = self.focal_px * scale, self.width * scale / 2, self.height * scale / 2
        return pycolmap.Camera(model="RADIAL", width=self.width * scale, height=self.height * scale,
                               params=[f, cx, cy, self.k1, self.k2])


def _crs(text: str):
    """A projected CRS in metres from a gcp_list-style header, or ValueError."""
    from ..geo.gcp import projected_crs

    try:
        return projected_crs(text)
    except ValueError as e:
        raise ValueError(f"crs {e}") from None


@dataclass
class Survey:
    root: Path
    spec: SurveySpec
    centres: dict[str, np.ndarray]  # true camera centres, survey frame
    targets: dict[str, np.ndarray]  # survey frame
    crs: str = LOCAL_FRAME  # of gcp_list.txt and the GPS
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the survey frame's origin in ``crs``

    @property
    def bright(self) -> Path:
        return self.root / "bright"

    @property
    def dark(self) -> Path:
        return self.root / "dark"

    @property
    def truth(self) -> Path:
        return self.root / "truth"

    def to_crs(self, xyz: np.ndarray) -> np.ndarray:
        """Survey-frame points (N x 3; truth/, terrain.npz, targets.csv) in ``crs``."""
        return np.asarray(xyz, float) + self.origin

    def from_crs(self, xyz: np.ndarray) -> np.ndarray:
        """Points in ``crs`` (gcp_list.txt, GPS, a georeferenced model) in the survey frame."""
        return np.asarray(xyz, float) - self.origin


def _dem() -> np.ndarray:
    dem = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float32)
    return (dem - dem.min()) / (dem.max() - dem.min())


def _photo() -> np.ndarray:
    photo = np.asarray(Image.open(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)).convert("RGB"))
    return photo.astype(np.float32) / 255.0


def _shade(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Hillshade from the slopes (gx east, gy towards the bottom of the grid)."""
    return np.clip(0.9 + 0.3 * (-(gx * 0.6) + (gy * 0.8)) / np.sqrt(1 + gx ** 2 + gy ** 2), 0.5, 1.1)


def _target_grey(dx: np.ndarray, dy: np.ndarray, r: float) -> np.ndarray:
    """A quadrant target of half-width ``r`` in a black ring to 1.4 r, at
    offsets ``dx`` (east) and ``dy`` (down the grid) from its centre; NaN
    outside."""
    inside = (np.abs(dx) <= r) & (np.abs(dy) <= r)
    ring = (np.abs(dx) <= r * 1.4) & (np.abs(dy) <= r * 1.4) & ~inside
    white = ((dx >= 0) == (dy >= 0)).astype(np.float32)
    return np.where(inside, white * 0.95 + 0.02, np.where(ring, 0.02, np.nan)).astype(np.float32)


class _Heights:
    """What both kinds of terrain answer from their ``z``."""

    def height_at(self, x: float, y: float) -> float:
        return float(self.z(np.array([[x]]), np.array([[y]])).ravel()[0])


class Terrain(_Heights):
    """The raster terrain: height field and texture on a regular ground grid
    (metres, X east, Y north, Z up); ``origin`` is the north-west corner."""

    def __init__(self, spec: SurveySpec, extent: tuple[float, float, float, float]):
        rng = np.random.default_rng(spec.seed)
        x0, y0, x1, y1 = extent
        self.res = spec.ground_resolution
        self.x0, self.y1 = x0, y1
        w = int(math.ceil((x1 - x0) / self.res))
        h = int(math.ceil((y1 - y0) / self.res))
        self.height = cv2.resize(_dem(), (w, h), interpolation=cv2.INTER_CUBIC) * np.float32(spec.relief)
        self.texture = self._texture(rng, w, h)
        self.shape = (h, w)
        self.mean_z = self.height.mean()

    def _texture(self, rng: np.random.Generator, w: int, h: int) -> np.ndarray:
        photo = _photo()
        tex = np.empty((h, w, 3), np.float32)
        field = int(FIELD_M / self.res)
        for ty in range(0, h, field):
            for tx in range(0, w, field):
                crop = int(min(photo.shape[:2]) * rng.uniform(0.12, 0.3))
                cy = rng.integers(0, photo.shape[0] - crop + 1)
                cx = rng.integers(0, photo.shape[1] - crop + 1)
                patch = photo[cy:cy + crop, cx:cx + crop]
                patch = np.rot90(patch, rng.integers(0, 4))
                if rng.random() < 0.5:
                    patch = patch[:, ::-1]
                patch = cv2.resize(np.ascontiguousarray(patch), (field, field), interpolation=cv2.INTER_CUBIC)
                grey = patch.mean(axis=2, keepdims=True)
                grey = (grey - grey.mean()) / (grey.std() + 1e-3)
                colour = _PALETTE[rng.integers(0, len(_PALETTE))] * rng.uniform(0.85, 1.15)
                field_img = colour * (1.0 + 0.35 * grey) + 0.08 * (patch - patch.mean((0, 1)))
                hh, ww = min(field, h - ty), min(field, w - tx)
                tex[ty:ty + hh, tx:tx + ww] = field_img[:hh, :ww]
        gy, gx = np.gradient(self.height, self.res)
        detail = rng.normal(0.0, 0.06, size=(h // 2 + 1, w // 2 + 1)).astype(np.float32)
        detail = cv2.resize(detail, (w, h), interpolation=cv2.INTER_LINEAR)[..., None]
        return np.clip(tex * _shade(gx, gy)[..., None] + detail, 0.0, 1.0)

    def to_grid(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return ((x - self.x0) / self.res - 0.5).astype(np.float32), ((self.y1 - y) / self.res - 0.5).astype(np.float32)

    def z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        gx, gy = self.to_grid(x, y)
        return cv2.remap(self.height, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def cast(self, centre: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the rays (world directions from ``centre``) meet the
        ground: ``CAST_ITERATIONS`` fixed-point steps from the mean height."""
        z = np.full(rays.shape[:2], float(self.mean_z))
        for _ in range(CAST_ITERATIONS):
            t = (z - centre[2]) / rays[..., 2]
            x = centre[0] + t * rays[..., 0]
            y = centre[1] + t * rays[..., 1]
            z = self.z(x, y).astype(np.float64)
        return x, y

    def colour(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The ground's RGB (float32, 0-1) at ``x``, ``y``."""
        gx, gy = self.to_grid(x, y)
        return cv2.remap(self.texture, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


    def paint_target(self, x: float, y: float, size: float = 1.2) -> None:
        """A black-and-white quadrant target centred on (x, y)."""
        cx, cy, r = (x - self.x0) / self.res, (self.y1 - y) / self.res, size / self.res / 2.0
        y0, y1 = int(cy - r * 1.4), int(cy + r * 1.4) + 1
        x0, x1 = int(cx - r * 1.4), int(cx + r * 1.4) + 1
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32) + 0.5
        grey = _target_grey(xx - cx, yy - cy, r)
        region = self.texture[y0:y1, x0:x1]
        on = ~np.isnan(grey)
        region[on] = grey[on][:, None]

    def truth_grid(self) -> tuple[np.ndarray, float]:
        """The true heights on a 5x coarser grid (cell means) and its cell size."""
        k = 5
        h, w = self.shape
        return cv2.resize(self.height, (w // k, h // k), interpolation=cv2.INTER_AREA), self.res * w / (w // k)


class ProceduralTerrain(_Heights):
    """The same kind of ground as :class:`Terrain`, evaluated where each ray
    lands (compiled loops below): memory and time per image do not grow with
    the block."""

    def __init__(self, spec: SurveySpec, extent: tuple[float, float, float, float]):
        rng = np.random.default_rng(spec.seed)
        x0, y0, x1, y1 = extent
        self.res = spec.ground_resolution
        self.x0, self.y1 = x0, y1
        self.shape = (int(math.ceil((y1 - y0) / self.res)), int(math.ceil((x1 - x0) / self.res)))
        # relief: the DEM mirrored into a periodic tile, bicubic to a quarter of its cell once (then
        # bilinear per ray, as the raster's), and the hillshade on the DEM's cells
        dem = _dem()
        tile = np.ascontiguousarray(np.block([[dem, dem[:, ::-1]], [dem[::-1], dem[::-1, ::-1]]])
                                    * np.float32(spec.relief))
        h, w = tile.shape
        gx, gy = np.meshgrid((np.arange(4 * w, dtype=np.float32) + 0.5) / 4 - 0.5,
                             (np.arange(4 * h, dtype=np.float32) + 0.5) / 4 - 0.5)
        self.dem = cv2.remap(tile, gx, gy, cv2.INTER_CUBIC, borderMode=cv2.BORDER_WRAP)
        self.dem_cell = DEM_CELL_M / 4
        gx = (np.roll(tile, -1, 1) - np.roll(tile, 1, 1)) / (2 * DEM_CELL_M)
        gy = (np.roll(tile, -1, 0) - np.roll(tile, 1, 0)) / (2 * DEM_CELL_M)
        self.shade = _shade(gx, gy).astype(np.float32)
        self.mean_z = float(tile.mean())
        # fields: a photo crop in one of the 8 orientations, a tint, and the crop's grey mean and
        # spread and its mean colour
        self.photo = _photo()
        ph, pw = self.photo.shape[:2]
        self.nx, ny = int(math.ceil((x1 - x0) / FIELD_M)), int(math.ceil((y1 - y0) / FIELD_M))
        n = self.nx * ny
        size = (min(ph, pw) * rng.uniform(0.12, 0.3, n)).astype(np.int64)
        cx = (rng.random(n) * (pw - size + 1)).astype(np.int64)
        cy = (rng.random(n) * (ph - size + 1)).astype(np.int64)
        orient = rng.integers(0, 8, n)
        tint = _PALETTE[rng.integers(0, len(_PALETTE), n)] * rng.uniform(0.85, 1.15, (n, 1))
        grey = self.photo.mean(axis=2)
        sums = [cv2.integral(np.ascontiguousarray(c, np.float64)) for c in
                (grey, grey * grey, self.photo[..., 0], self.photo[..., 1], self.photo[..., 2])]
        area = (size * size).astype(np.float64)
        mean = [(s[cy + size, cx + size] - s[cy, cx + size] - s[cy + size, cx] + s[cy, cx]) / area for s in sums]
        gain = 0.35 / (np.sqrt(np.maximum(mean[1] - mean[0] ** 2, 0.0)) + 1e-3)
        self.fields = np.concatenate([np.stack([cx, cy, size, orient], 1), tint, gain[:, None], mean[0][:, None],
                                      np.stack(mean[2:], 1)], 1).astype(np.float64)
        # fine detail: two wrapped noise tiles on a 2 x ground_resolution lattice
        self.noise = [rng.normal(0.0, 0.06 / math.sqrt(2), (m, m)).astype(np.float32) for m in _NOISE_TILES]
        self.targets = np.zeros((0, 3))

    def z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.empty(x.shape, np.float32)
        _ground_z(self.dem, self.dem_cell, np.ravel(x - self.x0), np.ravel(self.y1 - y), out.ravel())
        return out

    def cast(self, centre: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`Terrain.cast`, in one compiled pass."""
        x, y = np.empty(rays.shape[:2]), np.empty(rays.shape[:2])
        _cast(self.dem, self.dem_cell, self.x0, self.y1, np.asarray(centre, float), self.mean_z,
              rays.reshape(-1, 3), x.ravel(), y.ravel())
        return x, y

    def colour(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The ground's RGB (float32, 0-1) at ``x``, ``y``."""
        out = np.empty(x.shape + (3,), np.float32)
        _ground_colour(np.ravel(x - self.x0), np.ravel(self.y1 - y), self.fields, self.nx, self.photo, self.shade,
                       DEM_CELL_M, self.noise[0], self.noise[1], 2 * self.res, self.targets, out.reshape(-1, 3))
        return out


    def paint_target(self, x: float, y: float, size: float = 1.2) -> None:
        """A black-and-white quadrant target centred on (x, y)."""
        self.targets = np.vstack([self.targets, [x - self.x0, self.y1 - y, size / 2.0]])

    def truth_grid(self) -> tuple[np.ndarray, float]:
        """The true heights at the centres of 5 x ``ground_resolution``
        cells and that cell size."""
        res = 5 * self.res
        h, w = self.shape[0] // 5, self.shape[1] // 5
        xs = self.x0 + (np.arange(w) + 0.5) * res
        out = np.empty((h, w), np.float32)
        for r in range(0, h, 256):  # in strips: the grid of a large block is large
            gx, gy = np.meshgrid(xs, self.y1 - (np.arange(r, min(r + 256, h)) + 0.5) * res)
            out[r:r + len(gy)] = self.z(gx, gy)
        return out, res


_JIT = dict(cache=True, nogil=True, error_model="numpy")


@nb.njit(inline="always", **_JIT)
def _bilinear_wrap(a, gx, gy):
    """``a`` at grid coordinates (``gx``, ``gy``; cell centres at integers), periodic."""
    h, w = a.shape
    if not 0.0 <= gx < w:
        gx -= w * math.floor(gx / w)
    if not 0.0 <= gy < h:
        gy -= h * math.floor(gy / h)
    i, j = min(int(gx), w - 1), min(int(gy), h - 1)
    fx, fy = gx - i, gy - j
    i1 = i + 1 if i + 1 < w else 0
    j1 = j + 1 if j + 1 < h else 0
    return (a[j, i] * (1 - fx) + a[j, i1] * fx) * (1 - fy) + (a[j1, i] * (1 - fx) + a[j1, i1] * fx) * fy


@nb.njit(inline="always", **_JIT)
def _photo_at(photo, r0, c0, fx, fy, c):
    """Channel ``c`` of the photo between its pixels (r0, c0) and (r0 + 1, c0 + 1)."""
    return ((photo[r0, c0, c] * (1 - fx) + photo[r0, c0 + 1, c] * fx) * (1 - fy)
            + (photo[r0 + 1, c0, c] * (1 - fx) + photo[r0 + 1, c0 + 1, c] * fx) * fy)


@nb.njit(**_JIT)
def _ground_z(dem, cell, e, s, out):
    """The height at ``e`` metres east and ``s`` metres south of the block's
    north-west corner (flat arrays), from ``dem`` of ``cell`` metres."""
    for k in range(out.size):
        out[k] = _bilinear_wrap(dem, e[k] / cell - 0.5, s[k] / cell - 0.5)


@nb.njit(**_JIT)
def _cast(dem, cell, x0, y1, centre, z0, rays, x, y):
    """The fixed-point ray/height-field intersection of :meth:`Terrain.cast`
    on the procedural relief (flat arrays)."""
    cx, cy, cz = centre[0], centre[1], centre[2]
    for k in range(x.size):
        z, px, py = z0, 0.0, 0.0
        for _ in range(CAST_ITERATIONS):
            t = (z - cz) / rays[k, 2]
            px, py = cx + t * rays[k, 0], cy + t * rays[k, 1]
            before, z = z, _bilinear_wrap(dem, (px - x0) / cell - 0.5, (y1 - py) / cell - 0.5)
            if abs(z - before) < 1e-6:  # converged: a further step moves the point by less than a micron
                break
        x[k], y[k] = px, py


@nb.njit(**_JIT)
def _ground_colour(e, s, fields, nx, photo, shade, shade_cell, noise_a, noise_b, noise_cell, targets, out):
    """The procedural ground's RGB at ``e`` metres east and ``s`` metres south
    of the block's north-west corner (flat arrays): the field's photo crop
    (bilinear, in its orientation), tinted and contrast-normalised as the
    raster's fields, times the hillshade, plus the detail; targets over it."""
    ph, pw = photo.shape[0], photo.shape[1]
    ny = fields.shape[0] // nx
    for k in range(e.size):
        u, v = e[k] / FIELD_M, s[k] / FIELD_M
        i, j = min(max(int(math.floor(u)), 0), nx - 1), min(max(int(math.floor(v)), 0), ny - 1)
        n = j * nx + i
        a, b = u - i, v - j
        o = int(fields[n, 3])
        if o & 1:
            a = 1.0 - a
        if o & 2:
            b = 1.0 - b
        if o & 4:
            a, b = b, a
        px = min(max(fields[n, 0] + a * fields[n, 2] - 0.5, 0.0), pw - 1.0)
        py = min(max(fields[n, 1] + b * fields[n, 2] - 0.5, 0.0), ph - 1.0)
        c0, r0 = min(int(px), pw - 2), min(int(py), ph - 2)
        fx, fy = px - c0, py - r0
        sh = _bilinear_wrap(shade, e[k] / shade_cell - 0.5, s[k] / shade_cell - 0.5)
        d = (_bilinear_wrap(noise_a, e[k] / noise_cell - 0.5, s[k] / noise_cell - 0.5)
             + _bilinear_wrap(noise_b, e[k] / noise_cell - 0.5, s[k] / noise_cell - 0.5))
        r, g, bl = (_photo_at(photo, r0, c0, fx, fy, 0), _photo_at(photo, r0, c0, fx, fy, 1),
                    _photo_at(photo, r0, c0, fx, fy, 2))
        lift = 1.0 + fields[n, 7] * ((r + g + bl) / 3.0 - fields[n, 8])
        out[k, 0] = min(max((fields[n, 4] * lift + 0.08 * (r - fields[n, 9])) * sh + d, 0.0), 1.0)
        out[k, 1] = min(max((fields[n, 5] * lift + 0.08 * (g - fields[n, 10])) * sh + d, 0.0), 1.0)
        out[k, 2] = min(max((fields[n, 6] * lift + 0.08 * (bl - fields[n, 11])) * sh + d, 0.0), 1.0)
        for t in range(targets.shape[0]):  # as _target_grey
            dx, dy, rt = e[k] - targets[t, 0], s[k] - targets[t, 1], targets[t, 2]
            if abs(dx) <= 1.4 * rt and abs(dy) <= 1.4 * rt:
                grey = 0.02
                if abs(dx) <= rt and abs(dy) <= rt and (dx >= 0) == (dy >= 0):
                    grey = 0.97
                out[k, 0] = out[k, 1] = out[k, 2] = grey


def _rotation(yaw: float, tilt_x: float, tilt_y: float) -> np.ndarray:
    """cam_from_world for a nadir camera, image top towards north, then
    small yaw and tilts (radians)."""
    nadir = np.diag([1.0, -1.0, -1.0])
    cz, sz = math.cos(yaw), math.sin(yaw)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    cx, sx = math.cos(tilt_x), math.sin(tilt_x)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    cy, sy = math.cos(tilt_y), math.sin(tilt_y)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return rx @ ry @ rz @ nadir


def camera_rays(spec: SurveySpec, supersample: int = 2) -> np.ndarray:
    """The ray (x, y, 1) in the camera frame through the centre of each
    supersampled pixel: through the lens, COLMAP's undistortion of the
    pixel (its iterative inverse of the distortion)."""
    w, h, f = spec.width * supersample, spec.height * supersample, spec.focal_px * supersample
    u, v = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5, np.arange(h, dtype=np.float64) + 0.5)
    if spec.k1 or spec.k2:
        xy = spec.camera(supersample).cam_from_img(np.stack([u.ravel(), v.ravel()], 1)).reshape(h, w, 2)
        return np.concatenate([xy, np.ones_like(u)[..., None]], -1)
    return np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1)


def render(terrain: Terrain | ProceduralTerrain, centre: np.ndarray, r_cw: np.ndarray, spec: SurveySpec,
           supersample: int = 2, rays: np.ndarray | None = None) -> np.ndarray:
    """Ray-cast one image (float32 RGB) of the terrain; ``rays``:
    :func:`camera_rays` of the spec, when already at hand."""
    rays = (camera_rays(spec, supersample) if rays is None else rays) @ r_cw  # world directions
    img = terrain.colour(*terrain.cast(centre, rays))
    return cv2.resize(img, (spec.width, spec.height), interpolation=cv2.INTER_AREA)


def _dms(degrees: float) -> tuple:
    """Degrees, minutes, seconds as EXIF rationals (seconds to a millionth)."""
    d = abs(degrees)
    whole, minutes = int(d), int((d - int(d)) * 60)
    seconds = round((d - whole - minutes / 60) * 3600 * 1_000_000)
    if seconds >= 60_000_000:  # rounding carried into the next minute
        seconds -= 60_000_000
        minutes += 1
        if minutes == 60:
            whole, minutes = whole + 1, 0
    R = TiffImagePlugin.IFDRational
    return R(whole, 1), R(minutes, 1), R(seconds, 1_000_000)


def _jpeg(pixels: np.ndarray, spec: SurveySpec, gps: tuple[float, float, float] | None = None) -> bytes:
    """A JPEG with the camera's EXIF and, given (latitude, longitude,
    altitude), a GPS IFD as a DJI drone writes it."""
    exif = Image.Exif()
    exif[0x010F] = "Tiepoint"  # Make
    exif[0x0110] = "Synthetic survey camera"  # Model
    sub = exif.get_ifd(0x8769)
    sub[0x920A] = spec.focal_35mm * 0.25  # FocalLength (mm), a 4x crop sensor
    sub[0xA405] = int(round(spec.focal_35mm))  # FocalLengthIn35mmFilm
    if gps is not None:
        lat, lon, alt = gps
        g = exif.get_ifd(0x8825)
        g[0x0000] = b"\x02\x03\x00\x00"  # GPSVersionID 2.3
        g[0x0001], g[0x0002] = ("N" if lat >= 0 else "S"), _dms(lat)
        g[0x0003], g[0x0004] = ("E" if lon >= 0 else "W"), _dms(lon)
        g[0x0005] = b"\x00" if alt >= 0 else b"\x01"  # above / below sea level
        g[0x0006] = TiffImagePlugin.IFDRational(round(abs(alt) * 1000), 1000)
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, "JPEG", quality=95, exif=exif.tobytes())
    return buf.getvalue()


def gps_fixes(spec: SurveySpec, centres: np.ndarray) -> np.ndarray:
    """The GPS latitude, longitude (degrees) and altitude (metres) of true
    camera centres (N x 3, survey frame): placed at ``origin`` in ``crs``,
    each axis off by ``gps_noise_m`` (seeded, a stream of its own so the
    rendering does not change)."""
    import pyproj

    noise = np.random.default_rng([spec.seed, 14]).normal(0.0, 1.0, centres.shape) * spec.gps_noise_m
    e, n, h = (np.asarray(centres, float) + spec.origin + noise).T
    lon, lat = pyproj.Transformer.from_crs(_crs(spec.crs), "EPSG:4326", always_xy=True).transform(e, n)
    return np.stack([lat, lon, h], 1)


def _extent(spec: SurveySpec) -> tuple[tuple[float, float, float, float], float, float, float, float]:
    f = spec.focal_px
    foot_w = spec.altitude * spec.width / f
    foot_h = spec.altitude * spec.height / f
    dx = foot_w * (1 - spec.side_overlap)
    dy = foot_h * (1 - spec.forward_overlap)
    margin = 0.8 * max(foot_w, foot_h)
    return (-margin, -margin, (spec.cols - 1) * dx + margin, (spec.rows - 1) * dy + margin), foot_w, foot_h, dx, dy


def terrain_kind(spec: SurveySpec) -> str:
    """The terrain ``spec`` renders on (``auto`` resolved)."""
    if spec.terrain != "auto":
        return spec.terrain
    (x0, y0, x1, y1), *_ = _extent(spec)
    cells = math.ceil((x1 - x0) / spec.ground_resolution) * math.ceil((y1 - y0) / spec.ground_resolution)
    return "raster" if cells <= RASTER_MAX_CELLS else "procedural"


def _image_files(terrain: Terrain | ProceduralTerrain, spec: SurveySpec, rays: np.ndarray, image_id: int,
                 centre: np.ndarray, r_cw: np.ndarray, gps: tuple | None) -> tuple[bytes, bytes]:
    """One image's bright and dark JPEGs."""
    img = render(terrain, centre, r_cw, spec, rays=rays)
    bright = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    dark = vignette(low_light(bright, a=1.0, beta=spec.dark_beta, gamma=spec.dark_gamma,
                              peak=spec.dark_peak, sigma=spec.dark_sigma, seed=spec.seed * 1000 + image_id),
                    strength=spec.dark_vignette)
    return _jpeg(bright, spec, gps), _jpeg(dark, spec, gps)


_WORKER: dict = {}


def _start_worker(spec: SurveySpec, extent: tuple, targets: list[tuple[float, float]]) -> None:
    """A rendering worker: its own copy of the procedural terrain (the same,
    from the same seed)."""
    terrain = ProceduralTerrain(spec, extent)
    for x, y in targets:
        terrain.paint_target(x, y)
    _WORKER.update(terrain=terrain, spec=spec, rays=camera_rays(spec))


def _render_in_worker(job: tuple) -> tuple[bytes, bytes]:
    return _image_files(_WORKER["terrain"], _WORKER["spec"], _WORKER["rays"], *job)


def _targets(spec: SurveySpec, terrain, rng: np.random.Generator, dx: float, dy: float) -> dict[str, np.ndarray]:
    """The targets, on a jittered grid over the block inside the image
    footprints, painted onto the terrain."""
    targets = {}
    k = int(math.ceil(math.sqrt(spec.targets)))
    xs = np.linspace(0.05 * dx, (spec.cols - 1) * dx - 0.05 * dx, k)
    ys = np.linspace(0.05 * dy, (spec.rows - 1) * dy - 0.05 * dy, k)
    for i, (tx, ty) in enumerate([(x, y) for y in ys for x in xs][:spec.targets]):
        tx += rng.uniform(-1, 1)
        ty += rng.uniform(-1, 1)
        terrain.paint_target(tx, ty)
        targets[f"gcp{i + 1:02d}"] = np.array([tx, ty, terrain.height_at(tx, ty)])
    return targets


def _flight(spec: SurveySpec, terrain, rng: np.random.Generator, dx: float, dy: float) -> list[tuple]:
    """The flight: serpentine lines, each pose ``(name, centre, rotation)``
    drawn in flight order."""
    tilt = math.radians(spec.tilt_deg)
    poses = []
    for r in range(spec.rows):
        cols = range(spec.cols) if r % 2 == 0 else reversed(range(spec.cols))  # serpentine flight lines
        for c in cols:
            centre = np.array([c * dx + rng.normal(0, 0.5), r * dy + rng.normal(0, 0.5),
                               spec.altitude + terrain.mean_z + rng.normal(0, 0.5)])
            poses.append((f"IMG_{len(poses) + 1:04d}.jpg", centre,
                           _rotation(rng.normal(0, tilt), rng.normal(0, tilt), rng.normal(0, tilt))))
    return poses


def _seen(cam: pycolmap.Camera, spec: SurveySpec, name: str, centre: np.ndarray, r_cw: np.ndarray,
          targets: dict[str, np.ndarray]) -> list[tuple]:
    """The targets an image sees, with their pixel positions (gcp_list.txt rows)."""
    rows = []
    for tname, t in targets.items():
        pc = r_cw @ (t - centre)
        if pc[2] <= 0:
            continue
        px, py = cam.img_from_cam(pc)
        if 8 <= px < spec.width - 8 and 8 <= py < spec.height - 8:
            rows.append((t, px, py, name, tname))
    return rows


def _images(spec: SurveySpec, terrain, extent, targets, work: list[tuple], jobs: int, kind: str):
    """Each image's bright and dark JPEG, in order: in this process, or on
    the procedural terrain in ``jobs`` processes."""
    # a worker costs a few seconds to start: one per 10 images at most
    jobs = pool_size(jobs, len(work) // 10) if kind == "procedural" else 1
    if jobs > 1:
        with process_pool(jobs, initializer=_start_worker,
                          initargs=(spec, extent, [(t[0], t[1]) for t in targets.values()])) as pool:
            yield from pool.map(_render_in_worker, work)
        return
    rays = camera_rays(spec)
    yield from (_image_files(terrain, spec, rays, *job) for job in work)


def _gcp_text(spec: SurveySpec, origin: np.ndarray, rows: list[tuple]) -> bytes:
    lines = [spec.crs or LOCAL_FRAME]
    lines += [f"{g[0]:.4f}\t{g[1]:.4f}\t{g[2]:.4f}\t{px:.3f}\t{py:.3f}\t{n}\t{tn}"
              for g, px, py, n, tn in ((t + origin, px, py, n, tn) for t, px, py, n, tn in rows)]
    return ("\n".join(lines) + "\n").encode()


def _targets_csv(targets: dict[str, np.ndarray]) -> bytes:
    buf = io.StringIO()
    wr = csv.writer(buf)
    wr.writerow(["name", "x", "y", "z"])
    for n, t in targets.items():
        wr.writerow([n, f"{t[0]:.4f}", f"{t[1]:.4f}", f"{t[2]:.4f}"])
    return buf.getvalue().encode()


def make_survey(root: str | Path, spec: SurveySpec | None = None,
                progress: Callable[[int, int], None] | None = None, jobs: int = 1) -> Survey:
    """Render the survey into ``root`` (see the module docstring);
    ``progress(done, total)`` after each image.  On the procedural terrain
    ``jobs`` processes render images at once (0: one per core; no more than
    one per 10 images), writing the same files as one."""
    spec = spec or SurveySpec()
    root = Path(root)
    foreign = foreign_image(root)
    if foreign:  # an experiment on the folder would read it; the renderer deletes only what it wrote
        raise SurveyFolderError(foreign)
    (root / "survey.json").unlink(missing_ok=True)  # the survey is complete again when it is rewritten
    rng = np.random.default_rng(spec.seed + 1)
    extent, foot_w, foot_h, dx, dy = _extent(spec)
    kind = terrain_kind(spec)
    terrain = (Terrain if kind == "raster" else ProceduralTerrain)(spec, extent)
    targets = _targets(spec, terrain, rng, dx, dy)
    poses = _flight(spec, terrain, rng, dx, dy)
    gps = ([tuple(float(v) for v in fix) for fix in gps_fixes(spec, np.array([c for _, c, _ in poses]))]
           if spec.crs else [None] * len(poses))
    truth = pycolmap.Reconstruction()
    cam = spec.camera()
    cam.camera_id = 1
    truth.add_camera_with_trivial_rig(cam)
    files: dict[str, dict] = {}

    def write(rel: str, data: bytes) -> None:
        write_atomic(root / rel, data)
        files[rel] = _record(data)

    work = [(i, centre, r_cw, g) for i, ((_, centre, r_cw), g) in enumerate(zip(poses, gps), 1)]
    centres, cameras, gcp_rows = {}, {}, []
    images = _images(spec, terrain, extent, targets, work, jobs, kind)
    for image_id, ((name, centre, r_cw), fix, (bright, dark)) in enumerate(zip(poses, gps, images), 1):
        write(f"bright/{name}", bright)
        write(f"dark/{name}", dark)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(r_cw), -r_cw @ centre)
        truth.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=image_id), pose)
        centres[name] = centre
        cameras[name] = {"centre": centre.tolist(), "gps": None if fix is None else list(fix)}
        gcp_rows += _seen(cam, spec, name, centre, r_cw, targets)
        if progress is not None:
            progress(image_id, len(poses))
    for rel in _images_under(root):  # images of an earlier, larger survey in this folder
        if rel not in files and _rendered_name(rel):
            (root / rel).unlink()
    (root / "truth").mkdir(parents=True, exist_ok=True)
    truth.write(root / "truth")
    for p in sorted((root / "truth").iterdir()):
        files[f"truth/{p.name}"] = _record(p.read_bytes())
    height, res = terrain.truth_grid()
    buf = io.BytesIO()
    np.savez_compressed(buf, height=height, x0=terrain.x0, y_top=terrain.y1, res=res)
    write("terrain.npz", buf.getvalue())
    origin = np.array(spec.origin) if spec.crs else np.zeros(3)
    write("gcp_list.txt", _gcp_text(spec, origin, gcp_rows))
    write("targets.csv", _targets_csv(targets))
    gps_error = _in_crs(spec, np.array(gps)) - (np.array(list(centres.values())) + origin) if spec.crs else None
    f = spec.focal_px
    meta = {"spec": asdict(spec), "focal_px": f, "footprint_m": [foot_w, foot_h], "spacing_m": [dx, dy],
            "gsd_m": spec.altitude / f, "images": len(centres), "renderer": RENDERER, "terrain": kind,
            "camera": {"model": cam.model.name, "params": list(cam.params)},
            "crs": spec.crs or LOCAL_FRAME, "origin": origin.tolist(),
            "gps": None if gps_error is None else {
                "noise_m": spec.gps_noise_m,
                "rmse_xy_m": float(np.sqrt(np.mean(np.sum(gps_error[:, :2] ** 2, 1)))),
                "rmse_z_m": float(np.sqrt(np.mean(gps_error[:, 2] ** 2)))},
            "targets": {n: t.tolist() for n, t in targets.items()}, "cameras": cameras, "files": files}
    write_atomic(root / "survey.json", json.dumps(meta, indent=2).encode())
    return Survey(root, spec, centres, targets, spec.crs or LOCAL_FRAME, origin)


def _record(data: bytes) -> dict[str, Any]:
    """What ``survey.json`` keeps of a file it wrote, to know it again."""
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _in_crs(spec: SurveySpec, fixes: np.ndarray) -> np.ndarray:
    """GPS fixes (N x 3: latitude, longitude, altitude) in the survey's crs."""
    import pyproj

    e, n = pyproj.Transformer.from_crs("EPSG:4326", _crs(spec.crs), always_xy=True).transform(fixes[:, 1], fixes[:, 0])
    return np.stack([e, n, fixes[:, 2]], 1)


def _spec_record(spec: SurveySpec) -> dict:
    return json.loads(json.dumps(asdict(spec)))


def open_survey(root: str | Path) -> Survey:
    """The survey a folder holds, from its ``survey.json``."""
    root = Path(root)
    doc = json.loads((root / "survey.json").read_text())
    return Survey(root, SurveySpec(**doc["spec"]), {n: np.array(c["centre"]) for n, c in doc["cameras"].items()},
                  {n: np.array(t) for n, t in doc["targets"].items()}, doc["crs"], np.array(doc["origin"]))


def survey_problem(root: str | Path, spec: SurveySpec) -> str | None:
    """Why the folder does not hold the survey ``spec`` renders (None: it
    does, every file as ``survey.json`` records it, no image more)."""
    root = Path(root)
    try:
        doc = json.loads((root / "survey.json").read_text())
        recorded, files = doc.get("spec"), doc.get("files")
        renderer = doc.get("renderer")
    except FileNotFoundError:
        return "no survey.json"
    except (OSError, ValueError, AttributeError) as e:
        return f"survey.json is not readable ({type(e).__name__})"
    if renderer != RENDERER:
        return f"rendered by another version (renderer {renderer}, now {RENDERER})"
    want = _spec_record(spec)
    if recorded != want or not isinstance(files, dict):
        changed = [f"{k} {recorded.get(k) if isinstance(recorded, dict) else None!r} -> {v!r}" for k, v in want.items()
                   if not isinstance(recorded, dict) or recorded.get(k) != v]
        return "another survey (" + ", ".join(changed[:4]) + ")"
    for rel, rec in files.items():
        p = root / rel
        if not p.is_file():
            return f"{rel} is missing"
        if p.stat().st_size != rec.get("bytes") or _record(p.read_bytes())["sha256"] != rec.get("sha256"):
            return f"{rel} has changed"
    extra = [rel for rel in _images_under(root) if rel not in files]
    if extra:
        return f"{extra[0].split('/')[0]}/ holds images the survey did not render ({extra[0]} ...)"
    return None


def _images_under(root: Path) -> list[str]:
    """Every image an experiment on ``bright/`` or ``dark/`` would read
    (:func:`list_images`: recursive, any image suffix), relative to ``root``
    as ``survey.json`` names them."""
    return [p.relative_to(root).as_posix() for folder in ("bright", "dark") if (root / folder).is_dir()
            for p in list_images(root / folder)]


class SurveyFolderError(ValueError):
    """The survey's folders hold an image the renderer did not write (one line)."""


def foreign_image(root: str | Path) -> str | None:
    """Why ``make_survey`` would refuse ``root``: an image in ``bright/`` or
    ``dark/`` that the experiment would read and the renderer never writes,
    named (None: there is none).  Such a file is the user's, never deleted."""
    root = Path(root)
    rel = next((r for r in _images_under(root) if not _rendered_name(r)), None)
    return None if rel is None else (f"{root / rel}: not an image the survey renders; move it out of "
                                     f"{root / rel.split('/')[0]} (the experiment would read it)")


def _rendered_name(rel: str) -> bool:
    """Whether ``rel`` is a name the renderer writes (``bright/IMG_0001.jpg``)."""
    folder, _, name = rel.partition("/")
    return folder in ("bright", "dark") and _IMAGE.fullmatch(name) is not None


# ------------------------------------------------------------ checking clouds


def _terrain(terrain_npz: str | Path):
    t = np.load(terrain_npz)
    return t["height"].astype(np.float64), float(t["x0"]), float(t["y_top"]), float(t["res"])


def _bilinear(a: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    x = np.clip(gx, 0, a.shape[1] - 1.000001)
    y = np.clip(gy, 0, a.shape[0] - 1.000001)
    i, j = y.astype(np.int64), x.astype(np.int64)
    fy, fx = y - i, x - j
    return (a[i, j] * (1 - fx) * (1 - fy) + a[i, j + 1] * fx * (1 - fy) + a[i + 1, j] * (1 - fx) * fy
            + a[i + 1, j + 1] * fx * fy)


def surface_distance(xyz: np.ndarray, terrain_npz: str | Path) -> np.ndarray:
    """Distance of each world point (survey frame, N x 3) to the true
    surface of ``terrain.npz``: the vertical offset from the bilinear height
    times the cosine of the local slope (exact for a locally planar
    surface)."""
    h, x0, y_top, res = _terrain(terrain_npz)
    gx = (xyz[:, 0] - x0) / res - 0.5
    gy = (y_top - xyz[:, 1]) / res - 0.5
    dz_dy, dz_dx = np.gradient(h, res)
    secant = np.sqrt(1.0 + dz_dx ** 2 + dz_dy ** 2)
    return np.abs(xyz[:, 2] - _bilinear(h, gx, gy)) / _bilinear(secant, gx, gy)


def surface_coverage(xyz: np.ndarray, terrain_npz: str | Path, truth: pycolmap.Reconstruction,
                     min_views: int = 2) -> float:
    """Fraction of the cells of ``terrain.npz``'s grid seen by ``min_views``
    or more true cameras that hold at least one of the points."""
    h, x0, y_top, res = _terrain(terrain_npz)
    rows, cols = h.shape
    yy, xx = np.mgrid[0:rows, 0:cols]
    ground = np.stack([x0 + (xx.ravel() + 0.5) * res, y_top - (yy.ravel() + 0.5) * res, h.ravel()], 1)
    seen = np.zeros(len(ground), np.int64)
    for i in truth.reg_image_ids():
        im = truth.image(i)
        cam = truth.camera(im.camera_id)
        m = np.asarray(im.cam_from_world().matrix(), float)
        pc = ground @ m[:, :3].T + m[:, 3]
        front = pc[:, 2] > 0
        uv = np.full((len(ground), 2), -1.0)
        uv[front] = cam.img_from_cam(pc[front])
        seen += front & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] < cam.height)
    c = np.floor((xyz[:, 0] - x0) / res).astype(np.int64)
    r = np.floor((y_top - xyz[:, 1]) / res).astype(np.int64)
    ok = (c >= 0) & (r >= 0) & (c < cols) & (r < rows)
    covered = np.zeros(rows * cols, bool)
    covered[r[ok] * cols + c[ok]] = True
    wanted = seen >= min_views
    return float((covered & wanted).sum() / max(wanted.sum(), 1))
