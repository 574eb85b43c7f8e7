"""``tiepoint georeference``: one COLMAP model georeferenced to ground
control (check point accuracy) or to its images' EXIF GPS."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..geo.products import georeference_model, summary
from ..geo.service import GeoOptions
from .common import SEED, add_geo_options, check_names, command, from_args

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


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    fitted, control, record = georeference_model(
        Path(args.model), Path(args.gcp_list) if args.gcp_list else None, Path(args.images) if args.images else None,
        out, check_names(args), args.check_auto or "corners", from_args(GeoOptions, args), args.seed,
        warn=lambda w: print(f"tiepoint: warning: {w}", file=sys.stderr))
    acc = fitted.accuracy if fitted.accuracy is not None else fitted.record
    if acc.get("warning"):
        print(f"tiepoint: warning: {acc['warning']}", file=sys.stderr)
    print(record.read_text() if args.json else summary(fitted, control, out))
    return 0
