"""Camera positions from EXIF GPS, in the UTM zone of the images, and a
model georeferenced to them (the common case of a drone survey without
ground control, as OpenDroneMap does it).

EXIF keeps GPS in its own IFD (tag 0x8825): latitude and longitude as three
rationals (degrees, minutes, seconds) with a reference ``N``/``S`` and
``E``/``W``, the altitude as one rational in metres with a reference byte (0
above sea level, 1 below).  Heights stay as the camera wrote them (above sea
level), so the frame is the UTM zone with those heights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from .georeference import GeoError, apply_transform, robust_similarity, transformed

GPS_IFD = 0x8825
_LAT_REF, _LAT, _LON_REF, _LON, _ALT_REF, _ALT = 1, 2, 3, 4, 5, 6


#: the altitudes a camera can be at (metres above sea level): the Dead Sea's shore to an airliner's ceiling
ALTITUDES = (-500.0, 20_000.0)


class GpsError(ValueError):
    """EXIF GPS that cannot be read; the message names the file."""


@dataclass(frozen=True)
class GpsFix:
    lat: float  # degrees, north positive
    lon: float  # degrees, east positive
    alt: float | None  # metres above sea level, None where the camera wrote none


def _degrees(value: Any, ref: Any, positive: str, negative: str, what: str, path: Path) -> float:
    try:
        d, m, s = (float(v) for v in value)
    except (TypeError, ValueError, ZeroDivisionError):
        raise GpsError(f"{path}: EXIF GPS {what} is not three rationals ({value!r})") from None
    ref = ref.decode("ascii", "replace") if isinstance(ref, bytes) else str(ref or positive)
    ref = ref.strip("\x00 ").upper() or positive
    if ref not in (positive, negative):
        raise GpsError(f"{path}: EXIF GPS {what} reference is {ref!r}, not {positive} or {negative}")
    deg = d + m / 60.0 + s / 3600.0
    return -deg if ref == negative else deg


def read_gps(path: str | Path) -> GpsFix | None:
    """The GPS position in an image's EXIF, or None where it has none."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            gps = im.getexif().get_ifd(GPS_IFD)
    except (OSError, UnidentifiedImageError) as e:
        raise GpsError(f"{path}: cannot be read ({e})") from None
    if _LAT not in gps or _LON not in gps:
        return None
    lat = _degrees(gps[_LAT], gps.get(_LAT_REF), "N", "S", "latitude", path)
    lon = _degrees(gps[_LON], gps.get(_LON_REF), "E", "W", "longitude", path)
    if not (abs(lat) <= 90 and abs(lon) <= 180):
        raise GpsError(f"{path}: EXIF GPS position {lat:.6f}, {lon:.6f} is not on the Earth")
    alt = None
    if _ALT in gps:
        try:
            alt = float(gps[_ALT])
        except (TypeError, ValueError, ZeroDivisionError):
            raise GpsError(f"{path}: EXIF GPS altitude is not a rational ({gps[_ALT]!r})") from None
        ref = gps.get(_ALT_REF, 0)
        below = (ref[:1] == b"\x01") if isinstance(ref, bytes) else ref == 1
        alt = -alt if below else alt
        if not math.isfinite(alt):
            alt = None
        elif not ALTITUDES[0] <= alt <= ALTITUDES[1]:
            raise GpsError(f"{path}: EXIF GPS altitude {alt:.6g} m is not on or above the Earth (a camera flies "
                           f"from {ALTITUDES[0]:g} to {ALTITUDES[1]:g} m)")
    if (lat, lon) == (0.0, 0.0):  # what a camera without a fix writes
        return None
    return GpsFix(lat, lon, alt)


def utm_crs(lat: float, lon: float):
    """The WGS 84 UTM zone (a pyproj CRS) that holds a position, from the
    EPSG database: six degrees of longitude each, north or south of the
    equator (as OpenDroneMap, without the grid's exceptions over Norway)."""
    import pyproj
    from pyproj.aoi import AreaOfInterest
    from pyproj.database import query_utm_crs_info

    found = query_utm_crs_info(datum_name="WGS 84", area_of_interest=AreaOfInterest(lon, lat, lon, lat))
    # at a zone border two zones touch the point: take the one whose centre is nearer
    found = sorted(found, key=lambda c: abs(((c.area_of_use.west + c.area_of_use.east) / 2) - lon))
    if not found:
        raise ValueError(f"no UTM zone holds {lat:.6f}, {lon:.6f} (beyond 84 N or 80 S)")
    return pyproj.CRS.from_epsg(int(found[0].code))


def image_fixes(image_dir: Path, names: list[str]) -> tuple[dict[str, GpsFix], list[str]]:
    """The GPS fixes of the images that have one, and a one-line warning
    for each whose GPS cannot be read (the rest go on)."""
    fixes, warnings = {}, []
    for n in names:
        try:
            fix = read_gps(image_dir / n)
        except GpsError as e:
            warnings.append(str(e))
            continue
        if fix is not None:
            fixes[n] = fix
    return fixes, warnings


def projected(fixes: dict[str, GpsFix], crs=None) -> tuple[dict[str, np.ndarray], Any]:
    """Positions ``(easting, northing, altitude)`` in ``crs`` (default: the
    UTM zone of the fixes' mean latitude and longitude); fixes without an
    altitude are left out."""
    import pyproj

    with_alt = {n: f for n, f in fixes.items() if f.alt is not None}
    if not with_alt:
        return {}, crs
    lat = float(np.mean([f.lat for f in with_alt.values()]))
    lon = float(np.degrees(np.arctan2(np.mean([np.sin(np.radians(f.lon)) for f in with_alt.values()]),
                                      np.mean([np.cos(np.radians(f.lon)) for f in with_alt.values()]))))
    crs = utm_crs(lat, lon) if crs is None else pyproj.CRS.from_user_input(crs)
    to = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    names = sorted(with_alt)
    x, y = to.transform([with_alt[n].lon for n in names], [with_alt[n].lat for n in names])
    return {n: np.array([x[i], y[i], with_alt[n].alt], float) for i, n in enumerate(names)}, crs


#: positions closer together than this (metres) are one place: GPS that cannot tell the images apart
ONE_PLACE = 1.0


def spread_out(positions: dict[str, np.ndarray]) -> bool:
    """Whether GPS positions tell the images apart (they are not all within
    :data:`ONE_PLACE` of their centre, as a camera that wrote one fix for
    every image would leave them)."""
    if len(positions) < 2:
        return False
    xy = np.array([p[:2] for p in positions.values()], float)
    return float(np.max(np.linalg.norm(xy - xy.mean(0), axis=1))) >= ONE_PLACE


def crs_name(crs) -> str:
    """``EPSG:NNNN`` where the CRS (anything pyproj reads) has a code, else
    its WKT."""
    import pyproj

    crs = pyproj.CRS.from_user_input(crs)
    code = crs.to_epsg()
    return f"EPSG:{code}" if code else crs.to_wkt()


def align_to_gps(rec: pycolmap.Reconstruction, positions: dict[str, np.ndarray], max_error: float | None = None,
                 seed: int = 0) -> dict[str, Any]:
    """A robust similarity of the model's camera centres onto their GPS
    positions (:func:`robust_similarity`: a wrong fix cannot pull it; the
    threshold from the data unless ``max_error`` metres is given, at least
    1 m); ``gps_rmse`` is the RMS distance of the aligned centres from their
    fixes over the inliers, with each camera's residual apart."""
    centres = {rec.image(i).name: np.asarray(rec.image(i).projection_center(), float) for i in rec.reg_image_ids()}
    common = sorted(set(centres) & set(positions))
    if len(common) < 3:
        raise GeoError(f"only {len(common)} registered image(s) have a GPS position; the alignment needs 3")
    src = np.array([centres[n] for n in common])
    dst = np.array([positions[n] for n in common])
    origin = dst.mean(0)  # a local origin keeps the fit's precision with UTM coordinates
    m, inliers, thr = robust_similarity(src, dst - origin, max_error, 1.0, seed)
    if m is None:
        raise GeoError(f"no similarity fits three or more of the {len(common)} GPS positions within {thr:.3g} m; "
                         "are the cameras on one line?")
    m = np.c_[m[:, :3], m[:, 3] + origin]
    got = apply_transform(m, src)
    res = [{"name": n, "e_xy": float(np.hypot(*(got[i, :2] - dst[i, :2]))), "e_z": float(abs(got[i, 2] - dst[i, 2])),
            "inlier": bool(inliers[i]), "x": float(got[i, 0]), "y": float(got[i, 1]), "z": float(got[i, 2]),
            "gps": [float(c) for c in dst[i]]} for i, n in enumerate(common)]
    return {"transform": m.tolist(), "gps_rmse": gps_rmse(got[inliers], dst[inliers]), "gps_images": len(common),
            "gps_inliers": int(inliers.sum()), "gps_max_error": thr, "gps_residuals": res,
            "scale": float(np.cbrt(np.linalg.det(m[:, :3])))}


def gps_rmse(centres: np.ndarray, positions: np.ndarray) -> float:
    """RMS of the 3D distances between camera centres and their fixes."""
    return float(np.sqrt(np.mean(((centres - positions) ** 2).sum(1)))) if len(centres) else math.nan


def rmse_against(rec: pycolmap.Reconstruction, positions: dict[str, np.ndarray]) -> float:
    """``gps_rmse`` of a georeferenced model's cameras against the fixes
    (e.g. of a model fitted to control points)."""
    pairs = [(np.asarray(rec.image(i).projection_center(), float), positions[rec.image(i).name])
             for i in rec.reg_image_ids() if rec.image(i).name in positions]
    return gps_rmse(np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])) if pairs else math.nan


def georeference(rec: pycolmap.Reconstruction, fixes: dict[str, GpsFix], crs=None, max_error: float | None = None,
                 seed: int = 0) -> tuple[dict[str, Any], pycolmap.Reconstruction, str]:
    """``(record, georeferenced model, CRS as WKT)``: the model aligned to
    the GPS ``fixes`` of its images (:func:`align_to_gps`) in ``crs``, by
    default the UTM zone of the fixes."""
    import pyproj

    try:
        positions, crs = projected(fixes, crs)
    except (ValueError, pyproj.exceptions.CRSError) as e:
        raise GeoError(f"no frame for the GPS positions: {e}") from None
    fit = align_to_gps(rec, positions, max_error, seed)
    record = {"method": "gps", "crs": crs_name(crs), **fit}
    return record, transformed(rec, fit["transform"]), crs.to_wkt()
