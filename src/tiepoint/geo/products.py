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
from typing import Any

import pycolmap

from ..io.files import remove_stale_parts, replace_folder, write_atomic, write_json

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
