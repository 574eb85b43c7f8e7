"""The output folder of ``tiepoint georeference``: the georeferenced model
(``model/``), the DSM and orthophoto (with images), and the record
(``accuracy.json`` with ground control, ``georeference.json`` with EXIF
GPS), written so that a folder holding a record is complete.

The new model is written beside the old one and put in its place whole;
the old records go first and the new one is written last, so an
interrupted run leaves no folder that claims a result it does not hold.
Only what an earlier run wrote (its marker, :data:`MARKER`, says what) is
ever removed.  The caller holds the folder's lock.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pycolmap

from ..io.files import remove_stale_parts, replace_folder, write_atomic, write_json

if TYPE_CHECKING:
    from .service import Control, Fitted, GeoOptions

#: what ``georeference`` writes into its output folder besides ``model/``: the rasters (with images) and
#: the record, written last, so that a folder with a record is complete
RASTERS = ("dsm.tif", "orthophoto.tif")
RECORDS = ("accuracy.json", "georeference.json")
#: the names of what the last run wrote into its folder, so that a rerun removes only those
MARKER = ".tiepoint-georeference.json"


def written(out: Path) -> set[str]:
    """What an earlier ``georeference`` wrote into ``out``: the names its
    marker lists; for a folder written before there was a marker, its
    products where ``model/`` stands beside one of its records."""
    known = {"model", *RASTERS, *RECORDS}
    try:
        names = json.loads((out / MARKER).read_text())
        return {n for n in names if n in known} if isinstance(names, list) else set()
    except FileNotFoundError:
        if (out / "model").is_dir() and any((out / r).is_file() for r in RECORDS):
            return {n for n in known if (out / n).exists()}
        return set()
    except (OSError, ValueError):
        return set()


def write_model(geo: pycolmap.Reconstruction, final: Path) -> None:
    """Write the model ``geo`` as the folder ``final``, whole: into a part
    folder beside it (a killed run's is removed first), then put in its
    place (:func:`tiepoint.io.images.replace_folder`)."""
    part = final.parent / ".tiepoint-model-part"
    shutil.rmtree(part, ignore_errors=True)
    part.mkdir(parents=True)
    try:
        geo.write(part)
        replace_folder(part, final)
    finally:
        shutil.rmtree(part, ignore_errors=True)


def write_products(out: Path, geo: pycolmap.Reconstruction, record: dict[str, Any], record_name: str,
                   images: Path | None, crs_wkt: str | None) -> Path:
    """Write the georeferenced model ``geo``, with ``images`` its DSM and
    orthophoto (whose figures join ``record``), and last ``record`` as
    ``record_name`` into ``out`` (see the module docstring); returns the
    record's path."""
    from .raster import dsm_and_ortho

    marker, ours = out / MARKER, written(out)
    for left in [*out.glob(".tiepoint-model-*"), *out.glob(".tiepoint-old-*")]:  # a killed run's (the caller
        shutil.rmtree(left, ignore_errors=True)  # holds the folder's lock)
    remove_stale_parts(out)  # and its half-written record
    names = ["model", record_name] + (list(RASTERS) if images else [])
    for name in RECORDS:
        if name in ours:
            (out / name).unlink(missing_ok=True)
    write_atomic(marker, json.dumps(sorted(ours | set(names))).encode())
    write_model(geo, out / "model")
    if images:
        record.update(dsm_and_ortho(geo, Path(images), out, crs_wkt))
    else:  # an earlier run's DSM and orthophoto belong to its model, not to this one
        for name in RASTERS:
            if name in ours:
                (out / name).unlink(missing_ok=True)
    for name in RECORDS:
        if name in ours and name != record_name:
            (out / name).unlink(missing_ok=True)
    write_atomic(marker, json.dumps(sorted(names)).encode())
    write_json(out / record_name, record)
    return out / record_name


def refuse_foreign(out: Path, names: tuple[str, ...]) -> None:
    """Refuse an output folder that holds, under one of the ``names`` this
    run writes, something an earlier ``georeference`` did not write (its
    marker's list): it would be replaced.  ValueError, one line."""
    ours = written(out)
    for name in names:
        if (out / name).exists() or (out / name).is_symlink():
            if name not in ours:
                shown = "model/" if name == "model" else name
                raise ValueError(f"--out {out}: its {shown} was not written by tiepoint georeference; choose another "
                                 "folder, or remove it")


def georeference_folder(model: pycolmap.Reconstruction, control: "Control", out: Path, images: Path | None,
                        opts: "GeoOptions", seed: int = 0) -> tuple["Fitted", Path]:
    """``tiepoint georeference``: the model fitted to the control points,
    or else to the GPS of its images (:func:`tiepoint.geo.service.fit`),
    written into ``out`` with its DSM and orthophoto (with ``images``) and
    its record, ``accuracy.json`` or ``georeference.json``
    (:func:`write_products`).  The caller holds the folder's lock;
    :class:`~tiepoint.geo.georeference.GeoError` where it cannot be fitted."""
    from .service import fit

    name = "accuracy.json" if control.gcp is not None else "georeference.json"
    refuse_foreign(out, ("model", name) + (RASTERS if images else ()))
    fitted = fit(model, control, control.fixes, opts, seed)
    record = fitted.accuracy if control.gcp is not None else fitted.record
    return fitted, write_products(out, fitted.model, record, name, images, fitted.crs_wkt)


def georeference_model(model: Path, gcp_list: Path | None, images: Path | None, out: Path, check: list[str] | None,
                       check_auto: str, opts: "GeoOptions", seed: int = 0,
                       warn: Any = None) -> tuple["Fitted", "Control", Path]:
    """``tiepoint georeference``: the COLMAP model in ``model`` fitted to the
    ground control of ``gcp_list`` (``check`` names, or ``check_auto``, as
    check points), or without it to the EXIF GPS of its ``images``, and
    written into ``out`` under its lock (:func:`georeference_folder`).  Its
    inputs are checked first (ValueError: nothing is written);
    :class:`~tiepoint.geo.georeference.GeoError` where it cannot be fitted.
    ``warn`` is told what the control file or the GPS warns of."""
    from ..io.files import writable_folder
    from ..runtime import FolderLock
    from ..sfm.reconstruct import read_model
    from .service import Control

    writable_folder(out, "--out")
    model_in = Path(model).resolve()
    if model_in == (out / "model").resolve() or (out / "model").resolve() in model_in.parents:
        raise ValueError(f"--out {out}: its model/ is the input model {model}, which would be replaced; "
                         "choose another output folder")
    if images is not None and not images.is_dir():
        raise ValueError(f"--images {images}: not a folder")
    if gcp_list is None and images is None:
        raise ValueError("without a GCP_LIST, --images is needed: the model is georeferenced to their EXIF GPS")
    try:
        rec = read_model(model)
    except ValueError as e:
        raise ValueError(f"{model}: not a COLMAP model ({e})") from None
    names = sorted(rec.image(i).name for i in rec.reg_image_ids())
    control = Control.load(gcp_list, check, check_auto, seed, images,
                           [n for n in names if images is not None and (images / n).is_file()], gps=gcp_list is None)
    for w in (control.gcp.warnings if control.gcp is not None else control.gps_warnings):
        if warn is not None:
            warn(w)
    out.mkdir(parents=True, exist_ok=True)
    with FolderLock(out):  # one run at a time per output folder
        fitted, record = georeference_folder(rec, control, out, images, opts, seed)
    return fitted, control, record


def summary(fitted: "Fitted", control: "Control", out: Path) -> str:
    """What ``tiepoint georeference`` says of a fit: the GPS alignment, or
    the control and check points with their errors."""
    if control.gcp is None:
        g = fitted.record
        lines = [f"{g['method']}: {g['gps_inliers']} of {g['gps_images']} camera positions fit, GPS RMSE "
                 f"{g['gps_rmse']:.2f} m, frame {g['crs']}"]
    else:
        acc = fitted.accuracy
        lines = [f"{acc['method']}: control: {', '.join(control.control)}; check: {', '.join(control.check) or 'none'}"]
        lines += [f"  {c['name']}: E_XY {c['e_xy']:.3f}  E_Z {c['e_z']:.3f}" for c in acc["check"]]
        lines.append(f"check RMSE XY {acc['rmse_xy']:.3f}  Z {acc['rmse_z']:.3f}; control residual RMSE XY "
                     f"{acc['control_rmse_xy']:.3f}  Z {acc['control_rmse_z']:.3f}")
        lines += [f"  not triangulated: {u['name']}: {u['reason']}" for u in acc["untriangulated"]]
        lines += [f"note: {acc['note']}"] if acc.get("note") else []
    return "\n".join(lines + [f"written: {out}"])
