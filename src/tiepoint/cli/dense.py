"""``tiepoint dense`` and ``tiepoint report``: dense clouds and meshes of an
experiment's models or of one model, and the HTML report."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..experiment.compare import densify
from ..experiment.workspace import Workspace
from ..io.files import strict_json, writable_folder
from ..sfm.dense import dense_reconstruct, summary
from ..sfm.reconstruct import MAPPERS
from .common import (JOBS, UsageError, add_dense_options, command, command_line, dense_options, quiet_colmap,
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
    quiet_colmap(args.verbose)
    target = Path(args.workspace)
    if not target.is_dir():
        raise UsageError(f"{target}: no such folder (an experiment workspace or a COLMAP model)")
    dopts = dense_options(args, jobs=args.jobs or 1)
    if Workspace(target).experiment.is_file():
        densify(target, dopts, args.mapper, bool(args.jobs), command_line())
        return tables_and_report(target, args.no_report)
    if not args.images:
        raise UsageError(f"{target}: not an experiment workspace (no experiment.json); for a COLMAP model give --images")
    for option, folder in (("--images", args.images), ("--colour-images", args.colour_images)):
        if folder and not Path(folder).is_dir():
            raise UsageError(f"{option} {folder}: not a folder")
    writable_folder(args.out, "--out")
    res = dense_reconstruct(target, Path(args.images), Path(args.colour_images or args.images), Path(args.out), dopts,
                            log=lambda m: print(m, file=sys.stderr))
    print(json.dumps(strict_json(res), indent=2) if args.json else summary(res))
    return 0


def run_report(args: argparse.Namespace) -> int:
    if not Path(args.workspace, "results.json").is_file():
        raise UsageError(f"{args.workspace}: no results.json (run tiepoint compare first)")
    from ..report.html import build_report  # here: matplotlib.pyplot, a quarter of every start
    print(build_report(args.workspace))
    return 0
