"""Georeferencing as one service: a model is fitted to ground control
where there is any, else to the EXIF GPS of its images, the same way for
``compare`` (each variant's georeference stage) and ``georeference`` (one
model).

:class:`Control` is what a survey gives: the targets of a
``gcp_list.txt`` with their split into control and check points, and the
GPS fixes of the images, read once.  :func:`fit` chooses between them and
returns a :class:`Fitted`: the record (``method``, ``crs``, and
``gps_rmse`` where the images have GPS), the check point accuracy with
control, the georeferenced model, its frame and the 3x4 transform from the
model's frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pycolmap

from . import gps as G
from .gcp import GcpFile, parse_gcp, projected_crs, split_targets
from ..methods.registry import POSITIVE, Range
from ..options import option
from .georeference import MODES, georeference as fit_control


def frame(text: str) -> str:
    """A GPS output frame as given, checked to be projected in metres (:func:`~.gcp.projected_crs`)."""
    projected_crs(text)
    return text


@dataclass
class GeoOptions:
    """How a model is fitted: the robust fit's threshold (``max_error``, in
    the control file's units or metres for GPS; None: from the data), the
    control's mode (``bundle`` or ``similarity``) and prior standard
    deviations, the GPS frame (``crs``; None: the images' UTM zone)."""

    max_error: float | None = option(None, "robust fit threshold in the file's units, metres for GPS (default: from "
                                     "the data, by least median of squares, at least 2 %% of the control points' "
                                     "spread, or 1 m for GPS)", flag="--geo-max-error", dest="geo_max_error",
                                     kind=float, valid=POSITIVE)
    mode: str = option("bundle", "bundle: the control points in a bundle adjustment with a prior on their surveyed "
                       "coordinates (as OpenSfM and OpenDroneMap); similarity: one similarity fit",
                       flag="--gcp-mode", dest="gcp_mode", choices=MODES)
    std_xy: float | None = option(None, "bundle mode: standard deviation of the surveyed X and Y, in the file's units, "
                                  "held fixed (default: estimated from the data, the control's a posteriori "
                                  "standard deviation about where the images put it, iterated until it settles)",
                                  flag="--gcp-std-xy", dest="gcp_std_xy", kind=float, valid=Range(1e-6, 1e6))
    std_z: float | None = option(None, "bundle mode: standard deviation of the surveyed Z, in the file's units, held "
                                 "fixed (default: estimated, as XY)", flag="--gcp-std-z", dest="gcp_std_z", kind=float,
                                 valid=Range(1e-6, 1e6))
    crs: str | None = option(None, "GPS: the output frame, a projected CRS in metres, e.g. EPSG:32615 (default: the "
                             "images' UTM zone)", parse=frame)


@dataclass
class Control:
    """What a model can be georeferenced to: ground control (``gcp``, split
    into ``control`` and ``check`` names) and the EXIF GPS ``fixes`` of the
    images (with a warning per image whose GPS cannot be read)."""

    gcp: GcpFile | None = None
    control: list[str] = field(default_factory=list)
    check: list[str] = field(default_factory=list)
    fixes: dict[str, G.GpsFix] = field(default_factory=dict)
    gps_warnings: list[str] = field(default_factory=list)

    @classmethod
    def load(cls, gcp: Path | None, check: list[str] | None, check_auto: str, seed: int, images: Path | None,
             names: list[str], gps: bool = True) -> "Control":
        """The control of a survey: ``gcp`` parsed and split (``check``
        names, or ``check_auto``, seeded), and with ``gps`` the GPS of the
        ``names`` in ``images``.  ValueError (:class:`~.gcp.GcpError`) for a
        file that cannot be used."""
        out = cls()
        if gcp is not None:
            out.gcp = parse_gcp(gcp)
            out.control, out.check = split_targets(out.gcp.targets, check, check_auto, seed)
        if gps and images is not None:
            out.fixes, out.gps_warnings = G.image_fixes(images, names)
        return out

    @property
    def split(self) -> tuple[list[str], list[str]]:
        return self.control, self.check

    def fixes_of(self, images: Path, names: list[str], own: Path) -> tuple[dict[str, G.GpsFix], list[str]]:
        """The GPS of ``names`` in ``images``: the fixes read once where they
        are the images read (``own``), else read now (a reference set)."""
        if Path(images) == Path(own):
            return {n: f for n, f in self.fixes.items() if n in set(names)}, list(self.gps_warnings)
        return G.image_fixes(images, names)


@dataclass
class Fitted:
    """A georeferenced model: ``record`` (``method``, ``crs``, ``gps_rmse``
    where the images have GPS, and for GPS the fit's residuals), ``accuracy``
    (with ground control: check points, control residuals, ...; else None),
    ``model``, its frame ``crs_wkt`` and ``transform``, the 3x4 similarity
    from the model's frame."""

    record: dict[str, Any]
    accuracy: dict[str, Any] | None
    model: pycolmap.Reconstruction
    crs_wkt: str | None
    transform: list[list[float]]


def fit(model: pycolmap.Reconstruction, control: Control, fixes: dict[str, G.GpsFix], opts: GeoOptions,
        seed: int = 0) -> Fitted:
    """The model fitted to the ground control where there is any (the GPS
    ``fixes`` then only say how far the cameras are from them), else to
    the GPS ``fixes``; :class:`~.georeference.GeoError` where it cannot be."""
    if control.gcp is not None:
        acc, geo = fit_control(model, control.gcp, control.control, control.check, max_error=opts.max_error,
                               seed=seed, mode=opts.mode, std_xy=opts.std_xy, std_z=opts.std_z)
        crs_wkt = control.gcp.crs_wkt
        record = {"method": acc["method"], "crs": G.crs_name(crs_wkt) if crs_wkt else None}
        if fixes and crs_wkt:
            record["gps_rmse"] = G.rmse_against(geo, G.projected(fixes, crs_wkt)[0])
        return Fitted(record, acc, geo, crs_wkt, acc["transform"])
    record, geo, crs_wkt = G.georeference(model, fixes, opts.crs, opts.max_error, seed)
    return Fitted(record, None, geo, crs_wkt, record["transform"])
