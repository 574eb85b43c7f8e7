"""``tiepoint compare`` and ``tiepoint tune``: the reconstruction
experiment, and the automatic choice from a sample."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from ..batch import preflight, run_batch
from ..experiment.compare import Experiment
from ..experiment.options import ExperimentOptions, control_thresholds
from ..experiment.results import TUNE_RANKED_BY, tune_choice, tune_sample, tune_table
from ..experiment.tune import AUTO_REPEATS, auto_compare, tune
from ..io.files import strict_json, writable_folder
from ..experiment.tune import TuneOptions
from ..geo.service import GeoOptions
from ..sfm.reconstruct import SfmOptions
from .common import (OVERWRITE_HELP, POSITIVE_FLOAT, add_dense_options, add_fields, add_geo_options, add_sfm_options,
                     check_names, command, command_line, dense_options, from_args, pipelines, quiet_colmap,
                     tables_and_report, tune_options)

COMPARE = """\
  tiepoint compare lom/sofa/low ws-sofa --methods clahe,proposed \\
      --reference-images lom/sofa/high --reference-model lom/sofa/colmap_reference
  tiepoint compare frames/ ws-tunnel --methods clahe --camera-model SIMPLE_RADIAL_FISHEYE --matcher sequential
  tiepoint compare copr/images ws-copr --methods proposed --max-image-size 1600 --threshold 0.002 --repeats 3
  tiepoint compare dark/ ws --pipeline mine="sigmoid, clahe clip=3, bilateral on=luma"
  tiepoint compare copr/images ws-copr --methods proposed --gcp copr/gcp_list.txt --check-auto corners
  tiepoint compare lom/bike/low ws-bike --methods amce --dense     # dense clouds and Poisson meshes too
  tiepoint compare copr/images ws-copr --auto --top 2 --max-image-size 1600   # tune, then the best two in full
"""
TUNE = """\
  tiepoint tune survey/ ws-survey                      # rank the candidates on a sample, write ws-survey/tune.json
  tiepoint tune survey/ ws-survey --write enhanced/    # and write the chosen enhancement of every image
  tiepoint tune lom/sofa/low ws-sofa --candidates wide --json
  tiepoint tune frames/ ws-tunnel --matcher sequential --pipeline mine="clahe clip=2 tiles=8 stretch=true"
"""


def add(sub) -> None:
    c = command(sub, "compare", "reconstruct original, enhanced and control variants and compare",
                "Reconstruct the images with COLMAP as they are, after each enhancement, and with a lowered SIFT "
                "threshold (the control), with identical options and seeds; write models, PLY clouds, results.json "
                "and tables.md into WORKSPACE. A second run resumes.", COMPARE)
    c.add_argument("images", help="folder of original images")
    c.add_argument("workspace", help="output folder")
    c.add_argument("--methods", help="comma-separated method names (default clahe,proposed; with --auto every "
                   "registry method is a candidate)")
    c.add_argument("--pipeline", action="append", metavar="NAME=PIPELINE", help="an extra variant from a pipeline")
    auto = c.add_argument_group("automatic choice (tiepoint tune, then the full runs)")
    auto.add_argument("--auto", action="store_true",
                      help="tune on a sample first, then reconstruct in full only the original, the best --top "
                           "candidates and the threshold control")
    add_fields(auto, TuneOptions)
    ctl = c.add_mutually_exclusive_group()
    ctl.add_argument("--sweep", help="SIFT thresholds of the control sweep (default 0.004,0.002,0.001)")
    ctl.add_argument("--threshold", type=POSITIVE_FLOAT, help="one fixed control threshold instead of a sweep")
    ctl.add_argument("--no-control", action="store_true", help="run no threshold control (not recommended)")
    add_fields(c, ExperimentOptions)
    c.set_defaults(repeats=None)  # 1, or with --auto the finalists' AUTO_REPEATS (their verdict has its spread)
    add_geo_options(c)
    c.add_argument("--no-report", action="store_true", help="skip report.html")
    c.add_argument("--dense", action="store_true", help="a dense cloud and Poisson mesh of every variant")
    add_sfm_options(c)
    add_dense_options(c)
    c.set_defaults(func=run_compare)
    tn = command(sub, "tune", "choose the enhancement and SIFT threshold for a survey from a sample",
                 "Rank candidate preparations of the images (the original, a SIFT threshold sweep, every registry "
                 "method, and for the best their parameter neighbours, a lowered threshold and DSP-SIFT) by how "
                 f"their verified matches on a sample hold together ({TUNE_RANKED_BY}), with the full run's options; "
                 "write WORKSPACE/tune.json. A second run resumes.", TUNE)
    tn.add_argument("images", help="folder of original images")
    tn.add_argument("workspace", help="output folder (tune.json, and the sample's reconstructions in tune/)")
    tn.add_argument("--methods", help="comma-separated registry methods to try (default: every one)")
    tn.add_argument("--pipeline", action="append", metavar="NAME=PIPELINE", help="an extra candidate")
    add_fields(tn, TuneOptions)
    tn.add_argument("--write", metavar="DIR",
                    help="write the chosen enhancement of every image to DIR (metadata kept and checked)")
    tn.add_argument("--overwrite", action="store_true", help="with --write: " + OVERWRITE_HELP)
    tn.add_argument("--json", action="store_true", help="print tune.json")
    add_sfm_options(tn)
    tn.set_defaults(func=run_tune)


def experiment_options(args: argparse.Namespace):
    methods = [m.strip() for m in (args.methods if args.methods is not None else "clahe,proposed").split(",")
               if m.strip()]
    geo = from_args(GeoOptions, args)
    return from_args(ExperimentOptions, args, methods=methods, pipelines=pipelines(args),
                     thresholds=control_thresholds(args.sweep, args.threshold, args.no_control),
                     dense=dense_options(args) if args.dense else None, gcp=Path(args.gcp) if args.gcp else None,
                     check=check_names(args), check_auto=args.check_auto or "corners", geo_max_error=geo.max_error,
                     gcp_mode=geo.mode, gcp_std_xy=geo.std_xy, gcp_std_z=geo.std_z, crs=geo.crs,
                     jpeg_quality=args.quality, jobs=args.jobs, sfm=from_args(SfmOptions, args))


def run_compare(args: argparse.Namespace) -> int:
    quiet_colmap(args.verbose)
    opts = experiment_options(args)
    if args.auto:
        if args.repeats is None:
            opts = replace(opts, repeats=AUTO_REPEATS)  # checked again: the seeds they take
        auto_compare(args.images, args.workspace, opts, tune_options(args, opts.sfm), args.top, command_line())
    else:
        Experiment(args.images, args.workspace, opts).run(command=command_line())
    return tables_and_report(Path(args.workspace), args.no_report)


def run_tune(args: argparse.Namespace) -> int:
    quiet_colmap(args.verbose)
    if args.write:  # refused now, not after the tune
        writable_folder(args.write, "--write")
        preflight(args.images, args.write, args.overwrite)
    doc = tune(args.images, args.workspace, tune_options(args, from_args(SfmOptions, args)))
    print(json.dumps(strict_json(doc), indent=2) if args.json else "\n".join([tune_sample(doc), ""] + tune_table(doc)))
    c, status = doc["choice"], 0
    if args.write and not c["pipeline"]:
        print(f"the images are best as they are: nothing written to {args.write}", file=sys.stderr)
    elif args.write:
        s = run_batch(args.images, args.write, c["pipeline"], quality=args.quality, jobs=args.jobs, verify="first",
                      overwrite=args.overwrite)
        print(f"{s.done} written, {s.skipped} up to date, {s.failed} failed to {args.write}", file=sys.stderr)
        status = 1 if s.failed else 0
    print(tune_choice(c), file=sys.stderr)
    return status
