"""``tiepoint georeference``: one COLMAP model georeferenced to ground
control (check point accuracy) or to its images' EXIF GPS."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import SEED, UsageError, add_geo_options, check_names, command, geo_options, output_folder

EXAMPLES = """\
  tiepoint georeference ws/variants/original/sparse/0/0 gcp_list.txt --images photos/ --out geo/
  tiepoint georeference model/ gcp_list.txt --check gcp02,gcp07 --json
  tiepoint georeference model/ gcp_list.txt --gcp-mode similarity     # one similarity, no adjustment
  tiepoint georeference model/ --images drone/ --out geo/              # no control: the images' EXIF GPS
"""


def add(sub) -> None:
    gr = command(sub, "georeference", "georeference one COLMAP model with control points, measure check points",
                 "Triangulate the targets of an OpenDroneMap gcp_list.txt in MODEL, fit a similarity on the control "
                 "points (robust, at least 3), adjust the model with them in a bundle adjustment (--gcp-mode), and "
                 "report check point errors; without GCP_LIST, align the model to the EXIF GPS of the --images "
                 "(robust, in their UTM zone); with --images also a DSM and an orthophoto (GeoTIFF).", EXAMPLES)
    gr.add_argument("model", help="a COLMAP model folder (cameras, images, points3D)")
    gr.add_argument("gcp_list", nargs="?", help="OpenDroneMap ground control file (none: the images' GPS)")
    gr.add_argument("--images", help="the original images, for the orthophoto's colours (and the DSM)")
    gr.add_argument("--out", default="georeferenced", help="output folder")
    gr.add_argument("--seed", type=SEED, default=0, help="seed of the robust fit and the automatic split")
    gr.add_argument("--json", action="store_true", help="print accuracy.json")
    add_geo_options(gr, gcp_option=False)
    gr.set_defaults(func=run)


def _inputs(args: argparse.Namespace):
    """The model and its control, checked before any work (UsageError)."""
    from ..geo.service import Control
    from ..sfm.reconstruct import read_model

    out = Path(args.out)
    output_folder(out, "--out")
    model_in = Path(args.model).resolve()
    if model_in == (out / "model").resolve() or (out / "model").resolve() in model_in.parents:
        raise UsageError(f"--out {out}: its model/ is the input model {args.model}, which would be replaced; "
                         "choose another output folder")
    if args.images and not Path(args.images).is_dir():
        raise UsageError(f"--images {args.images}: not a folder")
    if args.gcp_list is None and not args.images:
        raise UsageError("without a GCP_LIST, --images is needed: the model is georeferenced to their EXIF GPS")
    try:
        rec = read_model(args.model)
    except ValueError as e:
        raise UsageError(f"{args.model}: not a COLMAP model ({e})") from None
    images = Path(args.images) if args.images else None
    names = sorted(rec.image(i).name for i in rec.reg_image_ids())
    try:
        control = Control.load(Path(args.gcp_list) if args.gcp_list else None, check_names(args),
                               args.check_auto or "corners", args.seed, images,
                               [n for n in names if images is not None and (images / n).is_file()],
                               gps=args.gcp_list is None)
    except ValueError as e:
        raise UsageError(str(e)) from None
    for w in (control.gcp.warnings if control.gcp is not None else control.gps_warnings):
        print(f"tiepoint: warning: {w}", file=sys.stderr)
    return out, rec, images, control


def run(args: argparse.Namespace) -> int:
    from ..geo.georeference import GeoError
    from ..geo.products import georeference_folder, summary
    from ..runtime import FolderInUse, FolderLock
    from ..text import printable

    out, rec, images, control = _inputs(args)
    out.mkdir(parents=True, exist_ok=True)
    try:
        lock = FolderLock(out).acquire()  # one run at a time per output folder
    except FolderInUse as e:
        raise UsageError(printable(e)) from None
    try:
        fitted, record = georeference_folder(rec, control, out, images, geo_options(args), args.seed)
    except GeoError as e:
        print(f"tiepoint: {e}", file=sys.stderr)
        return 1
    except ValueError as e:
        raise UsageError(str(e)) from None
    finally:
        lock.release()
    acc = fitted.accuracy if fitted.accuracy is not None else fitted.record
    if acc.get("warning"):
        print(f"tiepoint: warning: {acc['warning']}", file=sys.stderr)
    print(record.read_text() if args.json else summary(fitted, control, out))
    return 0
