"""A synthetic aerial survey with known truth, rendered by Tiepoint itself.

The terrain's relief is the Jacksboro fault DEM that ships with matplotlib
(``sample_data/jacksboro_fault_dem.npz``), rescaled to a few metres of
relief; the ground texture is a seeded mosaic of fields cut from
matplotlib's ``grace_hopper.jpg`` photograph, tinted, shaded by the DEM's
hillshade and sprinkled with fine detail; black-and-white survey targets sit
at known ground coordinates.  A nadir grid of pinhole cameras with
realistic forward and side overlap looks at it; each image is ray-cast onto
the height field (fixed-point ray/height-field intersection, 2x supersampled
then area-averaged).

Written out: ``bright/`` (the clean renders), ``dark/`` (darkened, vignetted
and noisy like a dusk flight or a lamp-lit tunnel), ``truth/`` (a COLMAP
model with the true cameras), ``terrain.npz`` (the true height grid),
``targets.csv`` and an OpenDroneMap
``gcp_list.txt`` with the targets' true pixel positions, and
``survey.json`` with every setting.  Images are JPEGs with EXIF focal length
(35 mm equivalent), as a camera writes them.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import matplotlib.cbook as cbook
import numpy as np
import pycolmap
from PIL import Image

from ..degrade import low_light, vignette
from ..io.images import write_atomic


@dataclass
class SurveySpec:
    """The flight: a ``cols`` x ``rows`` nadir grid at ``altitude`` metres."""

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

    @property
    def focal_px(self) -> float:
        """Focal length in pixels as COLMAP derives it from the EXIF 35 mm
        equivalent (over the diagonal of a 36 x 24 mm frame)."""
        return self.focal_35mm * math.hypot(self.width, self.height) / math.hypot(36.0, 24.0)


@dataclass
class Survey:
    root: Path
    spec: SurveySpec
    centres: dict[str, np.ndarray]
    targets: dict[str, np.ndarray]

    @property
    def bright(self) -> Path:
        return self.root / "bright"

    @property
    def dark(self) -> Path:
        return self.root / "dark"

    @property
    def truth(self) -> Path:
        return self.root / "truth"


class Terrain:
    """Height field and texture on a regular ground grid (metres, X east,
    Y north, Z up); ``origin`` is the north-west corner."""

    def __init__(self, spec: SurveySpec, extent: tuple[float, float, float, float]):
        rng = np.random.default_rng(spec.seed)
        x0, y0, x1, y1 = extent
        self.res = spec.ground_resolution
        self.x0, self.y1 = x0, y1
        w = int(math.ceil((x1 - x0) / self.res))
        h = int(math.ceil((y1 - y0) / self.res))
        dem = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float32)
        dem = (dem - dem.min()) / (dem.max() - dem.min())
        self.height = cv2.resize(dem, (w, h), interpolation=cv2.INTER_CUBIC) * np.float32(spec.relief)
        self.texture = self._texture(rng, w, h)
        self.shape = (h, w)

    def _texture(self, rng: np.random.Generator, w: int, h: int) -> np.ndarray:
        photo = np.asarray(Image.open(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)).convert("RGB"))
        photo = photo.astype(np.float32) / 255.0
        tex = np.empty((h, w, 3), np.float32)
        field = int(12.0 / self.res)  # 12 m fields
        palette = np.array([[0.55, 0.62, 0.35], [0.62, 0.55, 0.40], [0.45, 0.55, 0.30],
                            [0.70, 0.64, 0.50], [0.50, 0.45, 0.35], [0.60, 0.66, 0.45]], np.float32)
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
                colour = palette[rng.integers(0, len(palette))] * rng.uniform(0.85, 1.15)
                field_img = colour * (1.0 + 0.35 * grey) + 0.08 * (patch - patch.mean((0, 1)))
                hh, ww = min(field, h - ty), min(field, w - tx)
                tex[ty:ty + hh, tx:tx + ww] = field_img[:hh, :ww]
        gy, gx = np.gradient(self.height, self.res)
        shade = np.clip(0.9 + 0.3 * (-(gx * 0.6) + (gy * 0.8)) / np.sqrt(1 + gx ** 2 + gy ** 2), 0.5, 1.1)
        detail = rng.normal(0.0, 0.06, size=(h // 2 + 1, w // 2 + 1)).astype(np.float32)
        detail = cv2.resize(detail, (w, h), interpolation=cv2.INTER_LINEAR)[..., None]
        return np.clip(tex * shade[..., None] + detail, 0.0, 1.0)

    def to_grid(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return ((x - self.x0) / self.res - 0.5).astype(np.float32), ((self.y1 - y) / self.res - 0.5).astype(np.float32)

    def z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        gx, gy = self.to_grid(x, y)
        return cv2.remap(self.height, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def height_at(self, x: float, y: float) -> float:
        return float(self.z(np.array([[x]]), np.array([[y]])).ravel()[0])

    def paint_target(self, x: float, y: float, size: float = 1.2) -> None:
        """A black-and-white quadrant target centred on (x, y)."""
        cx, cy, r = (x - self.x0) / self.res, (self.y1 - y) / self.res, size / self.res / 2.0
        y0, y1 = int(cy - r * 1.4), int(cy + r * 1.4) + 1
        x0, x1 = int(cx - r * 1.4), int(cx + r * 1.4) + 1
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32) + 0.5
        dx, dy = xx - cx, yy - cy
        inside = (np.abs(dx) <= r) & (np.abs(dy) <= r)
        ring = (np.abs(dx) <= r * 1.4) & (np.abs(dy) <= r * 1.4) & ~inside
        white = ((dx >= 0) == (dy >= 0)).astype(np.float32)
        region = self.texture[y0:y1, x0:x1]
        region[inside] = white[inside][:, None] * 0.95 + 0.02
        region[ring] = 0.02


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


def render(terrain: Terrain, centre: np.ndarray, r_cw: np.ndarray, spec: SurveySpec,
           supersample: int = 2) -> np.ndarray:
    """Ray-cast one image (float32 RGB) of the terrain."""
    w, h, f = spec.width * supersample, spec.height * supersample, spec.focal_px * supersample
    u, v = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5, np.arange(h, dtype=np.float64) + 0.5)
    rays = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1) @ r_cw  # world directions
    z = np.full(u.shape, float(terrain.height.mean()))
    for _ in range(8):
        t = (z - centre[2]) / rays[..., 2]
        x = centre[0] + t * rays[..., 0]
        y = centre[1] + t * rays[..., 1]
        z = terrain.z(x, y).astype(np.float64)
    gx, gy = terrain.to_grid(x, y)
    img = cv2.remap(terrain.texture, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return cv2.resize(img, (spec.width, spec.height), interpolation=cv2.INTER_AREA)


def _jpeg(pixels: np.ndarray, spec: SurveySpec) -> bytes:
    exif = Image.Exif()
    exif[0x010F] = "Tiepoint"  # Make
    exif[0x0110] = "Synthetic survey camera"  # Model
    sub = exif.get_ifd(0x8769)
    sub[0x920A] = spec.focal_35mm * 0.25  # FocalLength (mm), a 4x crop sensor
    sub[0xA405] = int(round(spec.focal_35mm))  # FocalLengthIn35mmFilm
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, "JPEG", quality=95, exif=exif.tobytes())
    return buf.getvalue()


def make_survey(root: str | Path, spec: SurveySpec | None = None) -> Survey:
    """Render the survey into ``root`` (see the module docstring)."""
    spec = spec or SurveySpec()
    root = Path(root)
    rng = np.random.default_rng(spec.seed + 1)
    f = spec.focal_px
    foot_w = spec.altitude * spec.width / f
    foot_h = spec.altitude * spec.height / f
    dx = foot_w * (1 - spec.side_overlap)
    dy = foot_h * (1 - spec.forward_overlap)
    margin = 0.8 * max(foot_w, foot_h)
    extent = (-margin, -margin, (spec.cols - 1) * dx + margin, (spec.rows - 1) * dy + margin)
    terrain = Terrain(spec, extent)
    # targets on a jittered grid over the block, inside the image footprints
    targets = {}
    k = int(math.ceil(math.sqrt(spec.targets)))
    xs = np.linspace(0.05 * dx, (spec.cols - 1) * dx - 0.05 * dx, k)
    ys = np.linspace(0.05 * dy, (spec.rows - 1) * dy - 0.05 * dy, k)
    for i, (tx, ty) in enumerate([(x, y) for y in ys for x in xs][:spec.targets]):
        tx += rng.uniform(-1, 1)
        ty += rng.uniform(-1, 1)
        terrain.paint_target(tx, ty)
        targets[f"gcp{i + 1:02d}"] = np.array([tx, ty, terrain.height_at(tx, ty)])

    truth = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=spec.width, height=spec.height,
                          params=[f, spec.width / 2, spec.height / 2, 0.0])
    cam.camera_id = 1
    truth.add_camera_with_trivial_rig(cam)
    centres, gcp_rows = {}, []
    tilt = math.radians(spec.tilt_deg)
    image_id = 0
    for r in range(spec.rows):
        cols = range(spec.cols) if r % 2 == 0 else reversed(range(spec.cols))  # serpentine flight lines
        for c in cols:
            image_id += 1
            name = f"IMG_{image_id:04d}.jpg"
            centre = np.array([c * dx + rng.normal(0, 0.5), r * dy + rng.normal(0, 0.5),
                               spec.altitude + terrain.height.mean() + rng.normal(0, 0.5)])
            r_cw = _rotation(rng.normal(0, tilt), rng.normal(0, tilt), rng.normal(0, tilt))
            img = render(terrain, centre, r_cw, spec)
            bright = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
            dark = vignette(low_light(bright, a=1.0, beta=spec.dark_beta, gamma=spec.dark_gamma,
                                      peak=spec.dark_peak, sigma=spec.dark_sigma, seed=spec.seed * 1000 + image_id),
                            strength=spec.dark_vignette)
            write_atomic(root / "bright" / name, _jpeg(bright, spec))
            write_atomic(root / "dark" / name, _jpeg(dark, spec))
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(r_cw), -r_cw @ centre)
            truth.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=image_id), pose)
            centres[name] = centre
            for tname, t in targets.items():
                pc = r_cw @ (t - centre)
                if pc[2] <= 0:
                    continue
                px, py = f * pc[0] / pc[2] + spec.width / 2, f * pc[1] / pc[2] + spec.height / 2
                if 8 <= px < spec.width - 8 and 8 <= py < spec.height - 8:
                    gcp_rows.append((t, px, py, name, tname))
    (root / "truth").mkdir(parents=True, exist_ok=True)
    truth.write(root / "truth")
    # the true heights on a 5x coarser grid (cell centres), for checking DSMs
    k = 5
    h, w = terrain.shape
    coarse = cv2.resize(terrain.height, (w // k, h // k), interpolation=cv2.INTER_AREA)
    buf = io.BytesIO()
    np.savez_compressed(buf, height=coarse, x0=terrain.x0, y_top=terrain.y1, res=terrain.res * w / (w // k))
    write_atomic(root / "terrain.npz", buf.getvalue())
    lines = ["+proj=tmerc +lat_0=0 +lon_0=0 +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"]
    lines += [f"{t[0]:.4f}\t{t[1]:.4f}\t{t[2]:.4f}\t{px:.3f}\t{py:.3f}\t{n}\t{tn}" for t, px, py, n, tn in gcp_rows]
    write_atomic(root / "gcp_list.txt", ("\n".join(lines) + "\n").encode())
    buf = io.StringIO()
    wr = csv.writer(buf)
    wr.writerow(["name", "x", "y", "z"])
    for n, t in targets.items():
        wr.writerow([n, f"{t[0]:.4f}", f"{t[1]:.4f}", f"{t[2]:.4f}"])
    write_atomic(root / "targets.csv", buf.getvalue().encode())
    meta = {"spec": asdict(spec), "focal_px": f, "footprint_m": [foot_w, foot_h], "spacing_m": [dx, dy],
            "gsd_m": spec.altitude / f, "images": len(centres)}
    write_atomic(root / "survey.json", json.dumps(meta, indent=2).encode())
    return Survey(root, spec, centres, targets)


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
