"""``tiepoint dense`` and ``tiepoint report``: dense clouds and meshes of an
experiment's models or of one model, and the HTML report."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .common import (JOBS, UsageError, add_dense_options, command, dense_options, output_folder, quiet_colmap,
                     tables_and_report)

DENSE = """\
  tiepoint dense ws-sofa                          # every variant of an experiment that has its sparse models
  tiepoint dense ws-sofa --dense-max-image-size 500 --poisson-depth 10 --poisson-trim 7
  tiepoint dense sparse/0 --images photos/ --out dense/ --jobs 2   # any COLMAP model
"""
REPORT = """\
  tiepoint report ws-sofa            # writes ws-sofa/report.html
"""


def add(sub) -> None:
    from ..sfm.reconstruct import MAPPERS

    dn = command(sub, "dense", "dense clouds and Poisson meshes of an experiment's models (CPU)",
                 "Undistort, compute a depth and normal map per image on the CPU (plane sweep with NCC, coarse to "
                 "fine, checked against the neighbours' maps), fuse them with COLMAP's stereo fusion and mesh the "
                 "cloud (Poisson). WORKSPACE is an experiment workspace (every variant, results.json updated, "
                 "sparse stages reused) or a COLMAP model with --images.", DENSE)
    dn.add_argument("workspace", help="experiment workspace, or a COLMAP model folder")
    dn.add_argument("--images", help="for a COLMAP model: the images it was made from")
    dn.add_argument("--colour-images", help="for a COLMAP model: take colours from these instead (same names)")
    dn.add_argument("--out", default="dense", help="for a COLMAP model: output folder")
    dn.add_argument("--jobs", type=JOBS, default=0, help="images at once in separate processes, 0: one")
    dn.add_argument("--json", action="store_true", help="for a COLMAP model: print the result as JSON")
    dn.add_argument("--no-report", action="store_true", help="skip report.html")
    dn.add_argument("--verbose", action="store_true", help="show COLMAP's own log")
    dn.add_argument("--mapper", choices=MAPPERS,
                    help="for an experiment: map its variants again with this mapper first (default: as they were)")
    add_dense_options(dn)
    dn.set_defaults(func=run_dense)
    rp = command(sub, "report", "write report.html for an experiment workspace", "One self-contained HTML page "
                 "(figures embedded, readable offline) from WORKSPACE/results.json and the models and images "
                 "beside it.", REPORT)
    rp.add_argument("workspace")
    rp.set_defaults(func=run_report)


def run_dense(args: argparse.Namespace) -> int:
    from ..experiment.compare import densify
    from ..experiment.options import ExperimentError, WorkFailed
    from ..experiment.workspace import Workspace
    from ..io.files import strict_json
    from ..sfm.dense import DenseError, dense_reconstruct
    from ..text import printable

    quiet_colmap(args.verbose)
    target = Path(args.workspace)
    if not target.is_dir():
        raise UsageError(f"{target}: no such folder (an experiment workspace or a COLMAP model)")
    try:
        dopts = dense_options(args, jobs=args.jobs or 1)
        if Workspace(target).experiment.is_file():
            densify(target, dopts, args.mapper, bool(args.jobs), " ".join(["tiepoint"] + sys.argv[1:]))
            return tables_and_report(target, args.no_report)
        if not args.images:
            raise UsageError(f"{target}: not an experiment workspace (no experiment.json); for a COLMAP model "
                             "give --images")
        for option, folder in (("--images", args.images), ("--colour-images", args.colour_images)):
            if folder and not Path(folder).is_dir():
                raise UsageError(f"{option} {folder}: not a folder")
        output_folder(Path(args.out), "--out")
        res = dense_reconstruct(target, Path(args.images), Path(args.colour_images or args.images), Path(args.out),
                                dopts, log=lambda m: print(m, file=sys.stderr))
    except (DenseError, WorkFailed) as e:
        print(f"tiepoint: {printable(e)}", file=sys.stderr)
        return 1
    except (ExperimentError, ValueError) as e:
        raise UsageError(str(e)) from None
    if args.json:
        print(json.dumps(strict_json(res), indent=2))
    else:
        print(f"{res['dense_points']} dense points from {res['dense_images']} images; mesh {res['mesh_vertices']} "
              f"vertices, {res['mesh_faces']} faces; {res['dense_seconds']:.1f} s\ncloud: {res['paths']['cloud']}"
              + (f"\nmesh: {res['paths']['mesh']}" if "mesh" in res["paths"] else ""))
    return 0


def run_report(args: argparse.Namespace) -> int:
    from ..report.html import build_report
    from ..report.schema import ReportError

    if not Path(args.workspace, "results.json").is_file():
        print(f"tiepoint: {args.workspace}: no results.json (run tiepoint compare first)", file=sys.stderr)
        return 2
    try:
        print(build_report(args.workspace))
    except ReportError as e:
        print(f"tiepoint: {e}", file=sys.stderr)
        return 2
    return 0
