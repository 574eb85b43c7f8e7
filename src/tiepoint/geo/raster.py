"""DSM and orthophoto from a georeferenced model, written as GeoTIFF.

* DSM: the median height of the points in each cell, nodata where a cell
  holds none; the cell size follows the point density
  (``2 sqrt(occupied area / points)``, about four points a cell), reported
  in cm per pixel as the first paper does.
* Orthophoto: every ground cell (on the DSM, holes filled from the nearest
  cell with a height) is projected into each registered image; the cell
  takes its colour from the most nadir view that sees it (smallest angle
  between the ray and the vertical), sampled from the original image.

GeoTIFFs are written with rasterio (GDAL), in the ground control file's CRS.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from ..io.images import read_image

NODATA = -9999.0


def dsm_from_points(xyz: np.ndarray, resolution: float | None = None) -> tuple[np.ndarray, tuple[float, float, float]]:
    """``(grid, (x0, y_top, res))``: a float32 DSM (NODATA where empty) and
    its north-up grid."""
    if len(xyz) < 3:
        raise ValueError("too few points for a DSM")
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    x0, x1, y0, y1 = float(x.min()), float(x.max()), float(y.min()), float(y.max())
    area = max((x1 - x0) * (y1 - y0), 1e-12)
    if resolution is None:
        r0 = math.sqrt(area / len(xyz))
        occ = _occupancy(x, y, x0, y1, 4 * r0)
        resolution = 2.0 * math.sqrt(occ * area / len(xyz))
        resolution = max(round(resolution, 2), 0.01) if resolution >= 0.01 else resolution
    res = float(resolution)
    w = max(1, int(math.floor((x1 - x0) / res)) + 1)
    h = max(1, int(math.floor((y1 - y0) / res)) + 1)
    col = np.clip(((x - x0) / res).astype(np.int64), 0, w - 1)
    row = np.clip(((y1 - y) / res).astype(np.int64), 0, h - 1)
    cell = row * w + col
    order = np.lexsort((z, cell))
    cell_s, z_s = cell[order], z[order]
    starts = np.flatnonzero(np.r_[True, cell_s[1:] != cell_s[:-1]])
    ends = np.r_[starts[1:], len(cell_s)]
    med = (z_s[(starts + ends - 1) // 2] + z_s[(starts + ends) // 2]) / 2.0
    grid = np.full(h * w, NODATA, np.float32)
    grid[cell_s[starts]] = med
    return grid.reshape(h, w), (x0, y1, res)


def _occupancy(x, y, x0, y1, r) -> float:
    cols = ((x - x0) / r).astype(np.int64)
    rows = ((y1 - y) / r).astype(np.int64)
    occupied = len(np.unique(rows * (cols.max() + 1) + cols))
    total = (rows.max() + 1) * (cols.max() + 1)
    return occupied / max(total, 1)


def fill_holes(grid: np.ndarray) -> np.ndarray:
    """Each NODATA cell takes the value of the nearest cell with data."""
    holes = grid == NODATA
    if not holes.any():
        return grid.copy()
    if holes.all():
        raise ValueError("the DSM is empty")
    _, labels = cv2.distanceTransformWithLabels(holes.astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    valid = ~holes
    lut = np.zeros(labels.max() + 1, np.float32)
    lut[labels[valid]] = grid[valid]
    return lut[labels]


def write_geotiff(path: Path, data: np.ndarray, grid: tuple[float, float, float], crs_wkt: str | None,
                  nodata: float | None = None) -> None:
    """A north-up GeoTIFF (one band float, or RGB/RGBA uint8), written to a
    temporary name and renamed."""
    import rasterio
    from rasterio.transform import from_origin

    x0, ytop, res = grid
    bands = data[None] if data.ndim == 2 else np.moveaxis(data, 2, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tiepoint-{path.name}.part")
    profile = dict(driver="GTiff", width=data.shape[1], height=data.shape[0], count=bands.shape[0],
                   dtype=str(bands.dtype), transform=from_origin(x0, ytop, res, res), compress="deflate",
                   tiled=data.shape[0] >= 256 and data.shape[1] >= 256, crs=crs_wkt)
    if nodata is not None:
        profile["nodata"] = nodata
    if bands.shape[0] == 4:
        profile["photometric"] = "RGB"
    with rasterio.open(tmp, "w", **profile) as dst:
        dst.write(bands)
        if bands.shape[0] in (3, 4):
            from rasterio.enums import ColorInterp

            ci = [ColorInterp.red, ColorInterp.green, ColorInterp.blue]
            dst.colorinterp = ci + ([ColorInterp.alpha] if bands.shape[0] == 4 else [])
    tmp.replace(path)


def orthophoto(rec: pycolmap.Reconstruction, image_dir: Path, dsm: np.ndarray, grid: tuple[float, float, float],
               resolution: float, max_side: int = 6000) -> tuple[np.ndarray, tuple[float, float, float]]:
    """RGBA uint8 orthophoto (alpha 0 where no image sees the ground) and
    its grid.  ``rec`` must be georeferenced (Z up)."""
    x0, ytop, dres = grid
    h_d, w_d = dsm.shape
    width_m, height_m = w_d * dres, h_d * dres
    res = max(resolution, max(width_m, height_m) / max_side)
    w, h = max(1, int(round(width_m / res))), max(1, int(round(height_m / res)))
    filled = fill_holes(dsm)
    z = cv2.resize(filled, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float64)
    xs = x0 + (np.arange(w) + 0.5) * res
    ys = ytop - (np.arange(h) + 0.5) * res
    gx, gy = np.meshgrid(xs, ys)
    # a local origin keeps float precision with UTM coordinates
    origin = np.array([xs.mean(), ys.mean(), float(np.median(z))])
    px2, py2, pz2 = gx - origin[0], gy - origin[1], z - origin[2]
    n = w * h
    best_cos = np.full((h, w), -1.0)
    best_img = np.full((h, w), -1, np.int64)
    best_uv = np.zeros((h, w, 2), np.float32)
    images = [rec.image(i) for i in sorted(rec.reg_image_ids())]
    relief = float(pz2.max() - pz2.min())
    ground = float(np.median(pz2))
    for k, im in enumerate(images):
        m = np.asarray(im.cam_from_world().matrix(), float)
        cam = rec.camera(im.camera_id)
        c = np.asarray(im.projection_center(), float) - origin
        win = _footprint_window(m, cam, c, ground, relief, xs - origin[0], ys - origin[1])
        if win is None:
            continue
        r0, r1, c0, c1 = win
        px, py, pz = px2[r0:r1, c0:c1].ravel(), py2[r0:r1, c0:c1].ravel(), pz2[r0:r1, c0:c1].ravel()
        rx, ry, rz = c[0] - px, c[1] - py, c[2] - pz
        cos = rz / np.maximum(np.sqrt(rx * rx + ry * ry + rz * rz), 1e-12)
        # only a cell this view sees more nadir than the best so far can change: project those alone (the
        # same cells, values and order as projecting every cell of the window, for less work)
        cand = np.flatnonzero(cos > best_cos[r0:r1, c0:c1].ravel())
        if not cand.size:
            continue
        qx, qy, qz = px[cand], py[cand], pz[cand]
        t_local = m[:, :3] @ origin + m[:, 3]  # cam_from_world applied to world = local + origin
        pc = np.empty((cand.size, 3))
        for r in range(3):  # column by column: a skinny matmul is slow with some BLAS builds
            pc[:, r] = m[r, 0] * qx + m[r, 1] * qy + m[r, 2] * qz + t_local[r]
        front = pc[:, 2] > 1e-9
        uv = np.full((cand.size, 2), -1.0)
        if front.any():
            uv[front] = cam.img_from_cam(pc[front], False)
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height - 1)
        better = np.zeros(px.size, bool)
        better[cand[inside]] = True
        sel = better.reshape(r1 - r0, c1 - c0)  # the same cells in the window (views: written in place)
        best_cos[r0:r1, c0:c1][sel] = cos[better]
        best_img[r0:r1, c0:c1][sel] = k
        best_uv[r0:r1, c0:c1][sel] = uv[inside]
    best_img = best_img.reshape(-1)
    best_uv = best_uv.reshape(-1, 2)
    out = np.zeros((n, 4), np.uint8)
    for k, im in enumerate(images):
        sel = np.flatnonzero(best_img == k)
        if not len(sel):
            continue
        pix = read_image(image_dir / im.name).pixels
        if pix.dtype != np.uint8:
            pix = (pix / 257).astype(np.uint8) if pix.dtype == np.uint16 else (pix * 255).astype(np.uint8)
        if pix.ndim == 2:
            pix = np.repeat(pix[..., None], 3, 2)
        n, cols = len(sel), 4096  # remap wants maps under 32767 on a side
        rows = -(-n // cols)
        uv = np.zeros((rows * cols, 2), np.float32)
        uv[:n] = best_uv[sel]
        uv = uv.reshape(rows, cols, 2)
        sampled = cv2.remap(np.ascontiguousarray(pix[..., :3]), uv[..., 0], uv[..., 1], cv2.INTER_LINEAR)
        out[sel, :3] = sampled.reshape(-1, 3)[:n]
        out[sel, 3] = 255
    return out.reshape(h, w, 4), (x0, ytop, res)


def _footprint_window(m: np.ndarray, cam, centre: np.ndarray, ground: float, relief: float,
                      xs: np.ndarray, ys: np.ndarray) -> tuple[int, int, int, int] | None:
    """Rows and columns of the grid that an image can see: its corners'
    rays cut the mean ground plane, widened by the relief; the whole grid
    where a ray misses the ground (an oblique view)."""
    r = m[:, :3]
    corners = np.array([[0, 0], [cam.width, 0], [0, cam.height], [cam.width, cam.height],
                        [cam.width / 2, cam.height / 2]], float)
    rays = np.c_[cam.cam_from_img(corners), np.ones(len(corners))] @ r  # world directions (R^T d)
    whole = (0, len(ys), 0, len(xs))
    if (rays[:, 2] >= -1e-9).any():
        return whole
    t = (ground - centre[2]) / rays[:, 2]
    gx, gy = centre[0] + t * rays[:, 0], centre[1] + t * rays[:, 1]
    height = max(centre[2] - ground, 1e-9)
    pad = relief * max(float(np.hypot(gx - centre[0], gy - centre[1]).max()) / height, 1.0) + 2 * abs(xs[1] - xs[0])
    x0, x1, y0, y1 = gx.min() - pad, gx.max() + pad, gy.min() - pad, gy.max() + pad
    c0, c1 = int(np.searchsorted(xs, x0)), int(np.searchsorted(xs, x1)) + 1
    r0, r1 = int(np.searchsorted(-ys, -y1)), int(np.searchsorted(-ys, -y0)) + 1
    c0, r0 = max(c0, 0), max(r0, 0)
    c1, r1 = min(c1, len(xs)), min(r1, len(ys))
    if c1 <= c0 or r1 <= r0:
        return None
    return r0, r1, c0, c1


def ground_sampling_distance(rec: pycolmap.Reconstruction, ground_z: float) -> float:
    """Median ground size of a pixel (georeferenced model, Z up)."""
    gsd = []
    for i in rec.reg_image_ids():
        im = rec.image(i)
        cam = rec.camera(im.camera_id)
        height = float(np.asarray(im.projection_center())[2]) - ground_z
        if height > 0:
            gsd.append(height / cam.mean_focal_length())
    return float(np.median(gsd)) if gsd else math.nan


def dsm_and_ortho(rec_geo: pycolmap.Reconstruction, image_dir: Path, out_dir: Path, crs_wkt: str | None,
                  xyz: np.ndarray | None = None) -> dict[str, Any]:
    """Write ``dsm.tif`` and ``orthophoto.tif`` for a georeferenced model
    (its sparse points, or the dense ``xyz`` given) and say what they are."""
    t0 = time.perf_counter()
    if xyz is None:
        xyz = np.array([p.xyz for p in rec_geo.points3D.values()], float)
    # outliers stretch the grid and spike the surface: drop the 1 % of points farthest from
    # the median in plan, and heights outside 3 interquartile ranges of the quartiles
    med = np.median(xyz, 0)
    d = np.linalg.norm(xyz[:, :2] - med[:2], axis=1)
    xyz = xyz[d <= np.quantile(d, 0.99)]
    q1, q3 = np.quantile(xyz[:, 2], [0.25, 0.75])
    xyz = xyz[(xyz[:, 2] >= q1 - 3 * (q3 - q1)) & (xyz[:, 2] <= q3 + 3 * (q3 - q1))]
    dsm, grid = dsm_from_points(xyz)
    write_geotiff(out_dir / "dsm.tif", dsm, grid, crs_wkt, NODATA)
    t1 = time.perf_counter()
    gsd = ground_sampling_distance(rec_geo, float(np.median(xyz[:, 2])))
    ortho, ogrid = orthophoto(rec_geo, image_dir, dsm, grid, gsd if math.isfinite(gsd) else grid[2] / 4)
    write_geotiff(out_dir / "orthophoto.tif", ortho, ogrid, crs_wkt)
    t2 = time.perf_counter()
    return {"dsm": str(out_dir / "dsm.tif"), "orthophoto": str(out_dir / "orthophoto.tif"),
            "dsm_resolution_cm": 100.0 * grid[2], "orthophoto_resolution_cm": 100.0 * ogrid[2],
            "dsm_cells": int(dsm.size), "dsm_filled_fraction": float((dsm != NODATA).mean()),
            "orthophoto_pixels": int(ortho.shape[0] * ortho.shape[1]), "points": int(len(xyz)),
            "dsm_seconds": t1 - t0, "orthophoto_seconds": t2 - t1}
