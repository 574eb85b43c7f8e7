"""The commands on images: ``enhance`` (enhanced copies), ``frames`` (frames
of a video), ``metrics`` (image quality), ``degrade`` (test inputs) and
``methods`` (the registry)."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from ..batch import BatchOptions, measure_files, run_batch
from ..degrade import DEGRADATIONS, resolve_degradation
from ..degrade import describe as describe_degradations
from ..io.files import writable_folder
from ..io.video import FrameOptions, extract_frames
from ..methods import methods, resolve
from ..methods.registry import describe
from ..metrics import format_results
from .common import SEED, UsageError, add_fields, command, from_args, key_values

ENHANCE = """\
  tiepoint enhance IMG_0022.jpg out/IMG_0022.jpg --method proposed
  tiepoint enhance survey/ enhanced/ --method clahe --param clip=3 --param tiles=16
  tiepoint enhance frames/ frames-clahe/ --method "clahe clip=2 tiles=8 stretch=true"
  tiepoint enhance dark/ out/ --method "sigmoid, clahe clip=3, autocontrast, bilateral on=luma"
  tiepoint enhance survey/ enhanced/ --jobs 8 --json        # a second run skips what is up to date
  tiepoint enhance survey/ enhanced/ --scheduler tcp://10.0.0.5:8786
  tiepoint enhance raw/ tiff/ --method "gamma g=1"         # develop DNG/NEF/CR2 ... to 16-bit TIFF, unchanged
"""
FRAMES = """\
  tiepoint frames tunnel.mp4 frames/ --fps 2            # 2 frames a second from 60 fps video
  tiepoint frames tunnel.mp4 frames/ --every 30 --drop-blurred
"""
METRICS = """\
  tiepoint metrics IMG_0022.jpg                      # one image
  tiepoint metrics IMG_0022.jpg out/IMG_0022.jpg --json
  tiepoint metrics originals/ enhanced/ --csv       # every pair with the same name
"""
DEGRADE = """\
  tiepoint degrade photo.jpg low.jpg --kind lowlight --param gamma=3 --param beta=0.5 --seed 1
  tiepoint degrade copr/images/ copr-flat/ --kind contrast --param alpha=0.5
  tiepoint degrade survey/ survey-night/ --kind night --param photons=40 --quality 90
"""
METHODS = """\
  tiepoint methods
  tiepoint methods --json
"""


def add(sub) -> None:
    e = command(sub, "enhance", "enhance an image or a folder", "Enhance an image file or every image in a folder "
                "(sub-folders mirrored). Outputs keep the input's format, bit depth, size, pixel layout and "
                "metadata; a camera RAW (DNG, CR2, NEF, ARW ...) is developed to a 16-bit TIFF that keeps its "
                "metadata.", ENHANCE)
    e.add_argument("input")
    e.add_argument("output")
    e.add_argument("--method", "-m", default="proposed", help="a method name (tiepoint methods) or a pipeline string")
    e.add_argument("--param", "-p", action="append", metavar="KEY=VALUE", help="set a parameter (repeatable)")
    e.add_argument("--json", action="store_true", help="print a machine-readable summary")
    add_fields(e, BatchOptions)
    e.set_defaults(func=run_enhance)
    fr = command(sub, "frames", "extract video frames for SfM", "Write frames of a video as JPEGs named so that "
                 "they sort in time order (prefix_000123.jpg, the frame number), every N frames or at a target "
                 "rate, optionally dropping blurred ones.", FRAMES)
    fr.add_argument("video")
    fr.add_argument("output")
    fr.add_argument("--json", action="store_true", help="print the counts and names written as JSON")
    add_fields(fr, FrameOptions)
    fr.set_defaults(func=run_frames)
    m = command(sub, "metrics", "image quality metrics", "Entropy, SD, mean, fuzziness, colourfulness and Sobel "
                "edges of an image; with an enhanced image also MSE, PSNR (inf for identical images), AMBE and CEF. "
                "Folders are paired by file name; an image without a partner is named and makes the exit status 1.",
                METRICS)
    m.add_argument("original")
    m.add_argument("enhanced", nargs="?")
    out = m.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="one JSON object (a list for folders); inf as \"inf\"")
    out.add_argument("--csv", action="store_true", help="CSV, one row per image")
    m.add_argument("--no-edges", action="store_true", help="skip the Sobel edge comparison")
    m.set_defaults(func=run_metrics)
    d = command(sub, "degrade", "make test inputs: contrast reduction, low light, vignetting, night",
                "Degrade an image or every image in a folder (sub-folders mirrored) to make test inputs, as the "
                "first paper does, or as a camera takes them at night; outputs keep the input's format and "
                "metadata, and a second run resumes. Noise is seeded per file from --seed and the file's name.",
                DEGRADE)
    d.epilog = describe_degradations() + d.epilog
    d.add_argument("input")
    d.add_argument("output")
    d.add_argument("--kind", choices=tuple(DEGRADATIONS), default="lowlight", help="the degradation")
    d.add_argument("--param", "-p", action="append", metavar="KEY=VALUE",
                   help="set a parameter of the kind (repeatable; listed below)")
    d.add_argument("--seed", type=SEED, default=0, help="noise seed, combined with each file name")
    add_fields(d, BatchOptions, ("quality", "jobs", "overwrite"))
    d.set_defaults(func=run_degrade)
    ms = command(sub, "methods", "list methods and steps with parameters", "List the named methods (each a "
                 "pipeline of steps) and the steps with their parameters, defaults and allowed values.", METHODS)
    ms.add_argument("--json", action="store_true", help="the registry as JSON")
    ms.set_defaults(func=run_methods)


def _batch(args: argparse.Namespace, pipeline, say: str = "") -> int:
    s = run_batch(args.input, args.output, pipeline, **asdict(from_args(BatchOptions, args)))
    if getattr(args, "json", False):
        print(json.dumps(s.todict(), indent=2))
    print(f"{s.done} written, {s.skipped} up to date, {s.failed} failed" + say.format(s=s), file=sys.stderr)
    return 1 if s.failed else 0


def _input(args: argparse.Namespace) -> None:
    if not Path(args.input).exists():
        raise UsageError(f"{args.input}: no such file or folder")


def run_enhance(args: argparse.Namespace) -> int:
    _input(args)
    pipeline = str(resolve(args.method, **key_values(args.param)))
    if not args.json:
        print(f"pipeline: {pipeline}", file=sys.stderr)
    return _batch(args, pipeline, ", {s.not_read} not read in {s.seconds:.1f} s ({s.executor})")


def run_frames(args: argparse.Namespace) -> int:
    writable_folder(args.output, "output")
    r = extract_frames(args.video, args.output, **asdict(from_args(FrameOptions, args)))
    if args.json:
        print(json.dumps(r, indent=2))
    print(f"{r['written']} frames written ({r['dropped_blurred']} blurred dropped) of {r['read']} read",
          file=sys.stderr)
    return 0


def run_metrics(args: argparse.Namespace) -> int:
    results, problems, lonely = measure_files(Path(args.original), Path(args.enhanced) if args.enhanced else None,
                                              edges=not args.no_edges)
    for line in problems:
        print(f"tiepoint: {line}", file=sys.stderr)
    form = "json" if args.json else "csv" if args.csv else "text"
    sys.stdout.write(format_results(results, form, one=len(results) == 1 and not Path(args.original).is_dir()))
    if lonely:
        print(f"tiepoint: {lonely} image(s) without a partner of the same name", file=sys.stderr)
    return 1 if problems else 0


def run_degrade(args: argparse.Namespace) -> int:
    _input(args)
    return _batch(args, resolve_degradation(args.kind, key_values(args.param), args.seed))


def run_methods(args: argparse.Namespace) -> int:
    print(json.dumps(methods(), indent=2) if args.json else describe())
    return 0
