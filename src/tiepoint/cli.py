"""The command line, and nothing else: every command parses its arguments
and calls the library.

Exit status: 0 done; 1 the work failed (some files, a fit, a write, output
cut off by a closed pipe); 2 the command line cannot run as given (an
unknown method, a bad option value or --param, a missing or unusable input,
an output that cannot be written, a folder in use).  Every error is one line
on stderr that starts with ``tiepoint: `` (argparse's usage line may come
first).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile
import textwrap
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, NoReturn

from . import __version__
from .methods.registry import POSITIVE, Range
from .runtime import FolderInUse, FolderLock
from .experiment.workspace import Workspace
from .io.files import strict_json
from .text import printable


class UsageError(Exception):
    """A command line that cannot run as given: one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """argparse with Tiepoint's errors: the usage line, then one line
    ``tiepoint: [command: ]message``, exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        command = self.prog.partition(" ")[2]
        self.exit(2, f"tiepoint: {command + ': ' if command else ''}{message}\n")


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Indented lines (examples) as written, other long lines wrapped, and
    every option's default (a flag's, off, goes without saying; an option
    without one has none)."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return "".join(indent + line if line[:1].isspace() or len(indent + line) <= width
                       else textwrap.fill(line, width, initial_indent=indent, subsequent_indent=indent) + "\n"
                       for line in text.splitlines(keepends=True))

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.nargs == 0 or action.default is None:
            return action.help
        return super()._get_help_string(action)


def _number(kind: type, valid: Range) -> Callable[[str], Any]:
    """An argparse type: ``kind`` of the string, refused outside ``valid``."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if value not in valid:
            raise argparse.ArgumentTypeError(f"must be {valid}, got {text}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


#: the help of --overwrite, for every command that writes images into a folder the user names
OVERWRITE_HELP = ("replace files in the output folder that Tiepoint did not write (without it such a file is "
                  "never replaced: the run is refused, naming it)")
QUALITY = _number(int, Range(1, 100))
JOBS = _number(int, Range(0))
COUNT = _number(int, Range(1))
POSITIVE_FLOAT = _number(float, POSITIVE)

EXAMPLES = {
    "enhance": """examples:
  tiepoint enhance IMG_0022.jpg out/IMG_0022.jpg --method proposed
  tiepoint enhance survey/ enhanced/ --method clahe --param clip=3 --param tiles=16
  tiepoint enhance frames/ frames-clahe/ --method "clahe clip=2 tiles=8 stretch=true"
  tiepoint enhance dark/ out/ --method "sigmoid, clahe clip=3, autocontrast, bilateral on=luma"
  tiepoint enhance survey/ enhanced/ --jobs 8 --json        # a second run skips what is up to date
  tiepoint enhance survey/ enhanced/ --scheduler tcp://10.0.0.5:8786
  tiepoint enhance raw/ tiff/ --method "gamma g=1"         # develop DNG/NEF/CR2 ... to 16-bit TIFF, unchanged
""",
    "frames": """examples:
  tiepoint frames tunnel.mp4 frames/ --fps 2            # 2 frames a second from 60 fps video
  tiepoint frames tunnel.mp4 frames/ --every 30 --drop-blurred
""",
    "metrics": """examples:
  tiepoint metrics IMG_0022.jpg                      # one image
  tiepoint metrics IMG_0022.jpg out/IMG_0022.jpg --json
  tiepoint metrics originals/ enhanced/ --csv       # every pair with the same name
""",
    "degrade": """examples:
  tiepoint degrade photo.jpg low.jpg --kind lowlight --param gamma=3 --param beta=0.5 --seed 1
  tiepoint degrade copr/images/ copr-flat/ --kind contrast --param alpha=0.5
""",
    "methods": """examples:
  tiepoint methods
  tiepoint methods --json
""",
    "compare": """examples:
  tiepoint compare lom/sofa/low ws-sofa --methods clahe,proposed \\
      --reference-images lom/sofa/high --reference-model lom/sofa/colmap_reference
  tiepoint compare frames/ ws-tunnel --methods clahe --camera-model SIMPLE_RADIAL_FISHEYE --matcher sequential
  tiepoint compare copr/images ws-copr --methods proposed --max-image-size 1600 --threshold 0.002 --repeats 3
  tiepoint compare dark/ ws --pipeline mine="sigmoid, clahe clip=3, bilateral on=luma"
  tiepoint compare copr/images ws-copr --methods proposed --gcp copr/gcp_list.txt --check-auto corners
  tiepoint compare lom/bike/low ws-bike --methods amce --dense     # dense clouds and Poisson meshes too
  tiepoint compare copr/images ws-copr --auto --top 2 --max-image-size 1600   # tune, then the best two in full
""",
    "tune": """examples:
  tiepoint tune survey/ ws-survey                      # rank the candidates on a sample, write ws-survey/tune.json
  tiepoint tune survey/ ws-survey --write enhanced/    # and write the chosen enhancement of every image
  tiepoint tune lom/sofa/low ws-sofa --candidates wide --json
  tiepoint tune frames/ ws-tunnel --matcher sequential --pipeline mine="clahe clip=2 tiles=8 stretch=true"
""",
    "dense": """examples:
  tiepoint dense ws-sofa                          # every variant of an experiment that has its sparse models
  tiepoint dense ws-sofa --dense-max-image-size 500 --poisson-depth 10 --poisson-trim 7
  tiepoint dense sparse/0 --images photos/ --out dense/ --jobs 2   # any COLMAP model
""",
    "georeference": """examples:
  tiepoint georeference ws/variants/original/sparse/0/0 gcp_list.txt --images photos/ --out geo/
  tiepoint georeference model/ gcp_list.txt --check gcp02,gcp07 --json
  tiepoint georeference model/ gcp_list.txt --gcp-mode similarity     # one similarity, no adjustment
  tiepoint georeference model/ --images drone/ --out geo/              # no control: the images' EXIF GPS
""",
    "report": """examples:
  tiepoint report ws-sofa            # writes ws-sofa/report.html
""",
    "demo": """examples:
  tiepoint demo                  # renders a survey and runs the experiment in ./tiepoint-demo
  tiepoint demo /tmp/demo --images 12
  tiepoint demo --dense          # with dense clouds, meshes and DSMs from the dense clouds
  tiepoint demo big --images 400 # a larger block (procedural terrain, bounded memory); a rerun keeps it
  tiepoint demo lens --lens      # through a consumer drone lens: doming for the mapper to remove
  tiepoint demo exact --gps-noise 0   # GPS in the EXIF without error
  tiepoint demo s800 --images 800 --render-only   # only the survey, for compare runs of your own
""",
}


def _params(items: list[str] | None) -> dict[str, str]:
    out = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise UsageError(f"--param expects KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _output_folder(path: Path, option: str) -> None:
    """Refuse, before any work, an output folder that cannot be made or
    written into (a file, /proc, a read-only disk, no permission)."""
    base = path
    while not base.exists() and base.parent != base:
        base = base.parent
    if not base.is_dir():
        raise UsageError(f"{option} {path}: {base} is not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".tiepoint-probe-", dir=base))
    except OSError as e:
        raise UsageError(f"{option} {path}: cannot write in {base} ({e.strerror or e})") from None


def _quiet_colmap(verbose: bool) -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 0 if verbose else 2


# ------------------------------------------------------------------ enhance


def cmd_enhance(args: argparse.Namespace) -> int:
    from .batch import BatchError, run_batch
    from .methods import resolve
    from .text import printable

    if not Path(args.input).exists():
        raise UsageError(f"{args.input}: no such file or folder")
    try:
        pipeline = str(resolve(args.method, **_params(args.param)))
    except ValueError as e:
        raise UsageError(str(e)) from None
    if not args.json:
        print(f"pipeline: {pipeline}", file=sys.stderr)
    try:
        summary = run_batch(args.input, args.output, pipeline, quality=args.quality, jobs=args.jobs,
                            scheduler=args.scheduler, verify=args.verify, max_pixels=args.max_pixels,
                            progress=args.progress, overwrite=args.overwrite)
    except BatchError as e:
        print(f"tiepoint: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary.todict(), indent=2))
    print(f"{summary.done} written, {summary.skipped} up to date, {summary.failed} failed, {summary.not_read} not "
          f"read in {summary.seconds:.1f} s ({summary.executor})", file=sys.stderr)
    return 1 if summary.failed else 0


def cmd_frames(args: argparse.Namespace) -> int:
    from .io.video import VideoError, extract_frames

    _output_folder(Path(args.output), "output")
    try:
        r = extract_frames(args.video, args.output, every=args.every, fps=args.fps,
                           drop_blurred=args.drop_blurred, blur_ratio=args.blur_ratio, quality=args.quality,
                           prefix=args.prefix)
    except VideoError as e:
        print(f"tiepoint: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(r, indent=2))
    print(f"{r['written']} frames written ({r['dropped_blurred']} blurred dropped) of {r['read']} read",
          file=sys.stderr)
    return 0


# ------------------------------------------------------------------ metrics


def _unpaired(a: Path, b: Path) -> list[tuple[Path, Path]]:
    """Images in either folder with no file of the same relative name in
    the other: ``(image, the other folder)``."""
    from .io.images import list_images

    return ([(p, b) for p in list_images(a) if not (b / p.relative_to(a)).exists()]
            + [(p, a) for p in list_images(b) if not (a / p.relative_to(b)).exists()])


def cmd_metrics(args: argparse.Namespace) -> int:
    from .batch import same_names
    from .io.images import ImageError, list_images, read_image
    from .metrics import format_csv, format_metrics, format_table, metrics, metrics_row

    a = Path(args.original)
    b = Path(args.enhanced) if args.enhanced else None
    for path in (a, b):
        if path is not None and not path.exists():
            raise UsageError(f"{path}: no such file or folder")
    if b is not None and a.is_dir() != b.is_dir():
        raise UsageError(f"{a}, {b}: give two images or two folders")
    unpaired = _unpaired(a, b) if b is not None and a.is_dir() else []
    for path, other in unpaired:
        print(f"tiepoint: {path}: no image of the same name in {other}", file=sys.stderr)
    if a.is_dir():
        names = same_names(a, b) if b else [(p, None) for p in list_images(a)]
    else:
        names = [(a, b)]
    results, failed = [], 0
    for pa, pb in names:
        try:
            ia = read_image(pa).pixels
            ib = read_image(pb).pixels if pb is not None else None
            m = metrics(ia, ib, edges=not args.no_edges)
        except (ImageError, ValueError) as e:
            print(f"tiepoint: {e}", file=sys.stderr)
            failed += 1
            continue
        results.append((str(pa.relative_to(a)) if a.is_dir() else pa.name, m))
    if args.json:
        if len(results) == 1 and not a.is_dir():
            print(json.dumps(strict_json(results[0][1]), indent=2))
        else:
            print(json.dumps(strict_json([{"image": n, **m} for n, m in results]), indent=2))
    elif results and (args.csv or len(results) > 1):
        rows = [metrics_row(n, m) for n, m in results]
        sys.stdout.write(format_csv(rows) if args.csv else format_table(rows))
    elif results:
        sys.stdout.write(format_metrics(results[0][1]))
    if unpaired:
        print(f"tiepoint: {len(unpaired)} image(s) without a partner of the same name", file=sys.stderr)
    return 1 if failed or unpaired else 0


# ------------------------------------------------------------------ degrade


def cmd_degrade(args: argparse.Namespace) -> int:
    from .batch import map_images, plan
    from .degrade import resolve_degradation

    try:
        degrade = resolve_degradation(args.kind, _params(args.param), args.seed)
        pairs = plan(Path(args.input), Path(args.output))
    except (ValueError, FileNotFoundError) as e:
        raise UsageError(str(e)) from None
    done = failed = 0
    for src, dst in pairs:  # one call per file: each is seeded from its own name
        r = map_images([(src, dst)], functools.partial(degrade, name=src.name), args.quality)
        done += len(r.done)
        failed += len(r.failed)
    print(f"{done} written, {failed} failed", file=sys.stderr)
    return 1 if failed else 0


# ------------------------------------------------------------------ methods


def cmd_methods(args: argparse.Namespace) -> int:
    from .methods import methods

    reg = methods()
    if args.json:
        print(json.dumps(reg, indent=2))
        return 0
    print("Named methods (each is a pipeline of the steps below):\n")
    for m in reg:
        if m["kind"] == "method":
            print(f"  {m['name']:<10} {m['summary']}\n  {'':<10} pipeline: {m['pipeline']}\n"
                  f"  {'':<10} source: {m['reference']}")
            for k, o in m["options"].items():
                print(f"  {'':<10} option {k}={o['default']}  ({o['help']}; {', '.join(o['choices'])})")
            print()
    print("Steps (write pipelines as \"step key=value, step ...\"):\n")
    for s in reg:
        if s["kind"] == "step":
            print(f"  {s['name']:<13} {s['summary']} [{s['domain']}]" + (f" - {s['reference']}" if s["reference"] else ""))
            for k, p in s["params"].items():
                extra = f" ({', '.join(p['choices']) or p['valid']})" if p["choices"] or p["valid"] else ""
                print(f"  {'':<15}{k}={p['default']}  {p['help']}{extra}")
    return 0


# ------------------------------------------------------------------ compare


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"expected comma-separated numbers, got {text!r}") from None


def _sfm_options(args: argparse.Namespace):
    from .sfm.reconstruct import SfmOptions

    return SfmOptions(camera_model=args.camera_model, single_camera=not args.camera_per_image,
                      camera_params=args.camera_params or "", max_image_size=args.max_image_size,
                      max_features=args.max_features, peak_threshold=args.peak_threshold, matcher=args.matcher,
                      sequential_overlap=args.overlap, threads=args.threads, seed=args.seed, mapper=args.mapper,
                      loop_detection=not args.no_loop_detection)


def _pipelines(args: argparse.Namespace) -> dict[str, str]:
    pipelines = {}
    for item in args.pipeline or []:
        name, eq, text = item.partition("=")
        if not eq:
            raise UsageError(f"--pipeline expects NAME=PIPELINE, got {item!r}")
        pipelines[name.strip()] = text.strip()
    return pipelines


def _experiment_options(args: argparse.Namespace):
    from .experiment.options import DEFAULT_SWEEP, ExperimentOptions

    sfm = _sfm_options(args)
    if args.no_control:
        thresholds: list[float] = []
    elif args.threshold is not None:
        thresholds = [args.threshold]
    else:
        thresholds = _floats(args.sweep) if args.sweep else list(DEFAULT_SWEEP)
    pipelines = _pipelines(args)
    methods = [m.strip() for m in (args.methods if args.methods is not None else "clahe,proposed").split(",")
               if m.strip()]
    check = [c.strip() for c in args.check.split(",") if c.strip()] if args.check else None
    return ExperimentOptions(methods=methods, pipelines=pipelines, thresholds=thresholds,
                             dense=_dense_options(args) if args.dense else None,
                             gcp=Path(args.gcp) if args.gcp else None, check=check,
                             check_auto=args.check_auto or "corners", geo_max_error=args.geo_max_error,
                             gcp_mode=args.gcp_mode, gcp_std_xy=args.gcp_std_xy, gcp_std_z=args.gcp_std_z,
                             crs=args.crs, reference_images=Path(args.reference_images) if args.reference_images else None,
                             reference_model=Path(args.reference_model) if args.reference_model else None,
                             repeats=args.repeats, colours=args.colours, jpeg_quality=args.quality,
                             jobs=args.jobs, sfm=sfm, scheduler=getattr(args, "scheduler", None))


def add_camera_model(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--camera-model``, the same for every command and benchmark that reconstructs."""
    from .sfm.reconstruct import CAMERA_MODELS, DEFAULT_CAMERA_MODEL

    p.add_argument("--camera-model", default=DEFAULT_CAMERA_MODEL, choices=CAMERA_MODELS,
                   help="COLMAP camera model (RADIAL: focal length, principal point, k1 and k2); SIMPLE_RADIAL "
                        "(k1 only) was the default before 17 December 2026, and the figures measured before then "
                        "used it; SIMPLE_RADIAL_FISHEYE for wide action cameras")


def _add_sfm_options(p: argparse.ArgumentParser) -> None:
    from .sfm.reconstruct import COLMAP_PEAK_THRESHOLD, GLOBAL_FROM, MAPPERS, MATCHERS

    g = p.add_argument_group("reconstruction (pycolmap, the same for every variant)")
    add_camera_model(g)
    g.add_argument("--camera-per-image", action="store_true", help="one camera per image instead of one for all")
    g.add_argument("--camera-params",
                   help="known intrinsics as COLMAP's list for the camera model, e.g. 'f,cx,cy,k1,k2' for RADIAL "
                        "(default: estimated)")
    g.add_argument("--max-image-size", type=COUNT, default=3200, help="longest side for feature extraction")
    g.add_argument("--max-features", type=COUNT, default=8192, help="SIFT features per image")
    g.add_argument("--peak-threshold", type=POSITIVE_FLOAT, default=COLMAP_PEAK_THRESHOLD,
                   help="SIFT peak threshold of every variant but the sweep (COLMAP's default %(default).5f)")
    g.add_argument("--matcher", default="auto", choices=MATCHERS,
                   help="auto: exhaustive up to 100 images, else spatial with GPS, sequential for numbered frames, "
                        "else retrieval (appearance neighbours from a vocabulary tree trained on the images; the "
                        "pairs are chosen once and shared by every variant)")
    g.add_argument("--overlap", type=COUNT, default=10, help="sequential matcher: neighbours per image")
    g.add_argument("--no-loop-detection", action="store_true",
                   help="sequential matcher: match only the next frames, not the frames that look alike far apart "
                        "in time")
    g.add_argument("--mapper", default="incremental", choices=MAPPERS,
                   help="incremental (COLMAP's, one image at a time), global (COLMAP 4's global mapper, GLOMAP), "
                        f"hierarchical (clusters mapped apart, then merged), or auto (global from {GLOBAL_FROM} "
                        "images)")
    g.add_argument("--threads", type=int, default=1,
                   help="threads per COLMAP call: 1 gives bit-identical results; more is faster for one variant, "
                        "but COLMAP's multi-threaded matching and bundle adjustment are not deterministic")
    g.add_argument("--jobs", type=JOBS, default=0,
                   help="variants reconstructed at once in separate processes, 0: one per core")
    g.add_argument("--seed", type=int, default=0, help="random seed of every COLMAP stage")
    g.add_argument("--quality", type=QUALITY, default=95, help="JPEG quality of enhanced images, 1-100")
    g.add_argument("--verbose", action="store_true", help="show COLMAP's own log")


def _dense_options(args: argparse.Namespace, jobs: int = 1):
    from .sfm.dense import DenseOptions
    from .stereo import StereoOptions

    st = StereoOptions(window_radius=args.window_radius, filter_min_ncc=args.min_ncc,
                       filter_min_num_consistent=args.min_consistent)
    return DenseOptions(max_image_size=args.dense_max_image_size, num_sources=args.sources, backend=args.backend,
                        jobs=jobs, stereo=st, fusion_min_num_pixels=args.fusion_min_pixels, mesh=not args.no_mesh,
                        poisson_depth=args.poisson_depth, poisson_trim=args.poisson_trim)


def _add_dense_options(p: argparse.ArgumentParser) -> None:
    from .sfm.dense import BACKENDS, DenseOptions
    from .stereo import StereoOptions

    d, st = DenseOptions(), StereoOptions()
    g = p.add_argument_group("dense cloud and mesh")
    g.add_argument("--dense-max-image-size", type=int, default=d.max_image_size,
                   help="longest side of the undistorted images and depth maps")
    g.add_argument("--sources", type=int, default=d.num_sources,
                   help="source images per depth map, chosen by shared sparse points")
    g.add_argument("--window-radius", type=int, default=st.window_radius, help="NCC window radius")
    g.add_argument("--min-ncc", type=float, default=st.filter_min_ncc,
                   help="reject depths matched with a lower NCC")
    g.add_argument("--min-consistent", type=int, default=st.filter_min_num_consistent,
                   help="other depth maps that must agree with a depth")
    g.add_argument("--fusion-min-pixels", type=int, default=d.fusion_min_num_pixels,
                   help="depth map pixels a fused point needs (COLMAP's min_num_pixels)")
    g.add_argument("--backend", choices=BACKENDS, default=d.backend,
                   help="depth maps on the CPU (Tiepoint's plane sweep) or with COLMAP's CUDA PatchMatch; "
                        "auto uses CUDA when pycolmap has it (the CUDA path has not run on a GPU here, so cpu is "
                        "the default)")
    g.add_argument("--no-mesh", action="store_true", help="skip the Poisson mesh")
    g.add_argument("--poisson-depth", type=int, default=d.poisson_depth,
                   help="Poisson octree depth")
    g.add_argument("--poisson-trim", type=float, default=d.poisson_trim,
                   help="Poisson trim: drop surface where the point density is low")


def _add_geo_options(p: argparse.ArgumentParser, gcp_option: bool = True) -> None:
    from .geo.georeference import MODES

    g = p.add_argument_group("georeferencing: ground control (OpenDroneMap gcp_list.txt), else the images' EXIF GPS")
    if gcp_option:
        g.add_argument("--gcp", metavar="GCP_LIST", help="georeference every variant to these control points and "
                       "measure check points (without it, images with GPS are georeferenced to their positions)")
    ck = g.add_mutually_exclusive_group()
    ck.add_argument("--check", metavar="NAME,NAME", help="these targets are check points; the rest control")
    ck.add_argument("--check-auto", choices=("corners", "spread"),
                    help="half the targets as check points: at the block's corners (default, as the first "
                         "paper) or spread evenly")
    g.add_argument("--gcp-mode", choices=MODES, default="bundle",
                   help="bundle: the control points in a bundle adjustment with a prior on their surveyed "
                        "coordinates (as OpenSfM and OpenDroneMap); similarity: one similarity fit")
    g.add_argument("--gcp-std-xy", type=POSITIVE_FLOAT, default=0.01,
                   help="bundle mode: standard deviation of the surveyed X and Y, in the file's units")
    g.add_argument("--gcp-std-z", type=POSITIVE_FLOAT, default=0.1,
                   help="bundle mode: standard deviation of the surveyed Z, in the file's units")
    g.add_argument("--geo-max-error", type=POSITIVE_FLOAT, help="robust fit threshold in the file's units, metres "
                   "for GPS (default: from the data, by least median of squares, at least 2 %% of the control "
                   "points' spread, or 1 m for GPS)")
    g.add_argument("--crs", help="GPS: the output frame, e.g. EPSG:32615 (default: the images' UTM zone)")


def cmd_georeference(args: argparse.Namespace) -> int:
    from .geo.gcp import GcpError, parse_gcp, split_targets
    from .geo.products import written as geo_written
    from .sfm.reconstruct import read_model

    out = Path(args.out)
    _output_folder(out, "--out")
    model_in = Path(args.model).resolve()
    if model_in == (out / "model").resolve() or (out / "model").resolve() in model_in.parents:
        raise UsageError(f"--out {out}: its model/ is the input model {args.model}, which would be replaced; "
                         "choose another output folder")
    if args.images and not Path(args.images).is_dir():
        raise UsageError(f"--images {args.images}: not a folder")
    if args.gcp_list is None and not args.images:
        raise UsageError("without a GCP_LIST, --images is needed: the model is georeferenced to their EXIF GPS")
    gcp, control, checks = None, [], []
    if args.gcp_list is not None:
        try:
            gcp = parse_gcp(args.gcp_list)
            check = [c.strip() for c in args.check.split(",") if c.strip()] if args.check else None
            control, checks = split_targets(gcp.targets, check, args.check_auto or "corners", args.seed)
        except (GcpError, ValueError) as e:
            raise UsageError(str(e)) from None
        for w in gcp.warnings:
            print(f"tiepoint: warning: {w}", file=sys.stderr)
    try:
        rec = read_model(args.model)
    except ValueError as e:
        raise UsageError(f"{args.model}: not a COLMAP model ({e})") from None
    out.mkdir(parents=True, exist_ok=True)
    try:
        lock = FolderLock(out).acquire()  # one run at a time per output folder
    except FolderInUse as e:
        raise UsageError(printable(e)) from None
    try:
        if (out / "model").exists() and "model" not in geo_written(out):
            raise UsageError(f"--out {out}: its model/ was not written by tiepoint georeference; choose another "
                             "folder, or remove it")
        return _georeference(args, out, rec, gcp, control, checks)
    finally:
        lock.release()


def _georeference(args: argparse.Namespace, out: Path, rec, gcp, control: list[str], checks: list[str]) -> int:
    from .geo import gps
    from .geo.georeference import GeoError, georeference
    from .geo.products import write_products

    try:
        if gcp is not None:
            acc, geo = georeference(rec, gcp, control, checks, max_error=args.geo_max_error, seed=args.seed,
                                    mode=args.gcp_mode, std_xy=args.gcp_std_xy, std_z=args.gcp_std_z)
            crs_wkt, record_name = gcp.crs_wkt, "accuracy.json"
        else:
            images = Path(args.images)
            names = sorted(rec.image(i).name for i in rec.reg_image_ids())
            fixes, warnings = gps.image_fixes(images, [n for n in names if (images / n).is_file()])
            for w in warnings:
                print(f"tiepoint: warning: {w}", file=sys.stderr)
            acc, geo, crs_wkt = gps.georeference(rec, fixes, args.crs, args.geo_max_error, args.seed)
            record_name = "georeference.json"
    except GeoError as e:
        print(f"tiepoint: {e}", file=sys.stderr)
        return 1
    record = write_products(out, geo, acc, record_name, Path(args.images) if args.images else None, crs_wkt)
    if acc.get("warning"):
        print(f"tiepoint: warning: {acc['warning']}", file=sys.stderr)
    if args.json:
        print(record.read_text())
    elif gcp is None:
        print(f"{acc['method']}: {acc['gps_inliers']} of {acc['gps_images']} camera positions fit, GPS RMSE "
              f"{acc['gps_rmse']:.2f} m, frame {acc['crs']}")
        print(f"written: {out}")
    else:
        print(f"{acc['method']}: control: {', '.join(control)}; check: {', '.join(checks) or 'none'}")
        for c in acc["check"]:
            print(f"  {c['name']}: E_XY {c['e_xy']:.3f}  E_Z {c['e_z']:.3f}")
        print(f"check RMSE XY {acc['rmse_xy']:.3f}  Z {acc['rmse_z']:.3f}; control residual RMSE XY "
              f"{acc['control_rmse_xy']:.3f}  Z {acc['control_rmse_z']:.3f}")
        for u in acc["untriangulated"]:
            print(f"  not triangulated: {u['name']}: {u['reason']}")
        if acc.get("note"):
            print(f"note: {acc['note']}")
        print(f"written: {out}")
    return 0


def _add_tune_options(g) -> None:
    g.add_argument("--candidates", choices=("default", "wide"), default="default",
                   help="the candidate set: the usual one, or wide (adds a grid of the methods' main parameters)")
    g.add_argument("--sample", type=JOBS, default=0,
                   help="images in the sample, 0: a quarter of the set, 12 to 24")
    g.add_argument("--patch", type=COUNT, default=8, help="images per patch of overlapping images in the sample")
    g.add_argument("--sample-image-size", type=JOBS, default=0, metavar="PX",
                   help="longest side of the sample's features, 0: half the size the full run reads the "
                        "images at (the smaller of --max-image-size and their own), at least 256 or that size")
    g.add_argument("--no-refine", action="store_true",
                   help="skip the second round (the best enhancements with a lowered threshold and their "
                        "parameter neighbours)")


def _tune_options(args: argparse.Namespace, sfm):
    from .experiment.tune import TuneOptions

    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else None
    return TuneOptions(candidates=args.candidates, methods=methods, pipelines=_pipelines(args), sample=args.sample,
                       patch=args.patch, image_size=args.sample_image_size, refine=not args.no_refine, top=args.top,
                       jobs=args.jobs,
                       jpeg_quality=args.quality, sfm=sfm)


def cmd_tune(args: argparse.Namespace) -> int:
    from .experiment.options import ExperimentError, WorkFailed
    from .experiment.tune import tune

    _quiet_colmap(args.verbose)
    if args.write:
        from .batch import BatchError, preflight

        _output_folder(Path(args.write), "--write")
        try:  # refused now, not after the tune
            preflight(args.images, args.write, args.overwrite)
        except BatchError as e:
            raise UsageError(str(e)) from None
    try:
        doc = tune(args.images, args.workspace, _tune_options(args, _sfm_options(args)))
    except (ExperimentError, ValueError) as e:
        print(f"tiepoint: {printable(e)}", file=sys.stderr)
        return 1 if isinstance(e, WorkFailed) else 2
    if args.json:
        print(json.dumps(strict_json(doc), indent=2))
    else:
        from .experiment.results import tune_sample, tune_table

        print("\n".join([tune_sample(doc), ""] + tune_table(doc)))
    c = doc["choice"]
    status = 0
    if args.write:
        if not c["pipeline"]:
            print(f"the images are best as they are: nothing written to {args.write}", file=sys.stderr)
        else:
            from .batch import BatchError, run_batch

            try:
                s = run_batch(args.images, args.write, c["pipeline"], quality=args.quality, jobs=args.jobs,
                              verify="first", overwrite=args.overwrite)
            except BatchError as e:
                print(f"tiepoint: {e}", file=sys.stderr)
                return 2
            print(f"{s.done} written, {s.skipped} up to date, {s.failed} failed to {args.write}", file=sys.stderr)
            status = 1 if s.failed else 0
    print(f"choice: {c['name']}" + (f" ({c['pipeline']})" if c["pipeline"] else " (the images as they are)")
          + f"; SIFT peak threshold {c['peak_threshold']:.5g} (COLMAP's sift peak_threshold; its default is "
          "0.00667)", file=sys.stderr)
    return status


def cmd_compare(args: argparse.Namespace) -> int:
    from .experiment.compare import Experiment
    from .experiment.options import ExperimentError, WorkFailed

    _quiet_colmap(args.verbose)
    command = " ".join(["tiepoint"] + sys.argv[1:])
    try:
        opts = _experiment_options(args)
        if args.auto:
            from .experiment.tune import auto_compare

            auto_compare(args.images, args.workspace, opts, _tune_options(args, opts.sfm), args.top, command)
        else:
            Experiment(args.images, args.workspace, opts).run(command=command)
    except (ExperimentError, ValueError) as e:
        print(f"tiepoint: {printable(e)}", file=sys.stderr)
        return 1 if isinstance(e, WorkFailed) else 2
    print(Path(args.workspace, "tables.md").read_text())
    if not args.no_report:
        from .report.html import build_report

        print(f"report: {build_report(args.workspace)}", file=sys.stderr)
    return 0


def cmd_dense(args: argparse.Namespace) -> int:
    from .experiment.compare import Experiment
    from .experiment.options import ExperimentError, WorkFailed
    from .sfm.dense import DenseError, dense_reconstruct

    _quiet_colmap(args.verbose)
    target = Path(args.workspace)
    if not target.is_dir():
        raise UsageError(f"{target}: no such folder (an experiment workspace or a COLMAP model)")
    try:
        dopts = _dense_options(args, jobs=args.jobs or 1)
        if Workspace(target).experiment.is_file():
            changes = {"dense": dopts, **({"jobs": 1} if args.jobs else {})}  # --jobs: one variant's images at once
            exp, command = Experiment.reopen(target, **changes)
            if args.mapper:  # another mapper: the sparse models are made again with it, then densified
                exp.opts = replace(exp.opts, sfm=replace(exp.opts.sfm, mapper=args.mapper))
            exp.run(command=command + " ; " + " ".join(["tiepoint"] + sys.argv[1:]))
            print(Path(target, "tables.md").read_text())
            if not args.no_report:
                from .report.html import build_report

                print(f"report: {build_report(target)}", file=sys.stderr)
            return 0
        if not args.images:
            raise UsageError(f"{target}: not an experiment workspace (no experiment.json); for a COLMAP model "
                             "give --images")
        for option, folder in (("--images", args.images), ("--colour-images", args.colour_images)):
            if folder and not Path(folder).is_dir():
                raise UsageError(f"{option} {folder}: not a folder")
        _output_folder(Path(args.out), "--out")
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


def cmd_report(args: argparse.Namespace) -> int:
    from .report.html import build_report
    from .report.schema import ReportError

    if not Path(args.workspace, "results.json").is_file():
        print(f"tiepoint: {args.workspace}: no results.json (run tiepoint compare first)", file=sys.stderr)
        return 2
    try:
        print(build_report(args.workspace))
    except ReportError as e:
        print(f"tiepoint: {e}", file=sys.stderr)
        return 2
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    import time

    from .batch import progress_bar as _progress
    from .experiment.compare import Experiment
    from .experiment.options import ExperimentOptions
    from .experiment.context import log
    from .experiment.synthetic import DRONE_LENS, SurveySpec, foreign_image, make_survey, open_survey, survey_problem
    from .sfm.reconstruct import SfmOptions

    _quiet_colmap(args.verbose)
    root = Path(args.workspace)
    _output_folder(root, "workspace")
    width, _, height = args.image_size.lower().partition("x")
    if not (width.isdigit() and height.isdigit()):
        raise UsageError(f"--image-size expects WIDTHxHEIGHT, got {args.image_size!r}")
    k1, k2 = DRONE_LENS if args.lens else (0.0, 0.0)
    try:
        spec = SurveySpec.for_images(args.images, width=int(width), height=int(height), seed=args.seed,
                                     terrain=args.terrain, crs="" if args.no_gps else args.crs,
                                     gps_noise_m=0.0 if args.no_gps else args.gps_noise,
                                     k1=k1 if args.k1 is None else args.k1, k2=k2 if args.k2 is None else args.k2)
    except ValueError as e:
        raise UsageError(str(e)) from None
    where, n = root / "survey", spec.cols * spec.rows
    problem = survey_problem(where, spec)
    foreign = problem and foreign_image(where)
    if foreign:  # a file of the user's in the survey's folders: never deleted
        raise UsageError(foreign)
    if problem is None:
        log(f"[1/3] survey: the {n} images in {where} are the ones asked for (survey.json): kept")
        survey = open_survey(where)
    else:
        log(f"[1/3] survey: rendering {n} images ({spec.cols} x {spec.rows}) into {where} ({problem})")
        t0, bar = time.perf_counter(), _progress(n, None, sys.stderr)

        def progress(done: int, total: int) -> None:
            if bar is not None:
                bar.update(1)
            elif done == total or done % max(1, total // 10) == 0:
                log(f"  rendered {done}/{total} images ({time.perf_counter() - t0:.0f} s)")

        try:
            survey = make_survey(where, spec, progress=progress, jobs=args.jobs)
        finally:
            if bar is not None:
                bar.close()
    if args.render_only:
        print(f"survey: {where} ({n} images; survey.json holds the frame, the cameras and the GPS fixes)")
        return 0
    dense = None
    if args.dense:
        from .sfm.dense import DenseOptions

        dense = DenseOptions(poisson_depth=9)  # the renders are 640 x 480: depth 9 resolves their cells
    opts = ExperimentOptions(methods=["clahe", "proposed"], reference_images=survey.bright,
                             reference_model=survey.truth, gcp=survey.root / "gcp_list.txt", jobs=args.jobs,
                             dense=dense, sfm=SfmOptions(seed=args.seed, camera_model=args.camera_model))
    log(f"[2/3] experiment in {root / 'experiment'} (finished stages are kept)")
    Experiment(survey.dark, root / "experiment", opts).run(command=" ".join(["tiepoint"] + sys.argv[1:]))
    from .report.html import build_report

    log("[3/3] report")
    report = build_report(root / "experiment")
    print(Path(root, "experiment", "tables.md").read_text())
    print("The 'dark' images are the survey darkened, vignetted and made noisy; 'reference' is the same flight in\n"
          "good light; camera errors are against the true poses the survey was rendered with.\n"
          f"Everything is in {root}: survey/ (images, truth, gcp_list.txt), experiment/ (models, PLY, results.json).\n"
          f"Open the report in a browser: {report}")
    return 0


# -------------------------------------------------------------------- main


def _degradations_help() -> str:
    """The kinds of ``tiepoint degrade`` and their parameters, from the
    registry."""
    from .degrade import DEGRADATIONS

    lines = ["kinds and parameters (--param KEY=VALUE):"]
    for d in DEGRADATIONS.values():
        lines.append(f"  {d.name:<10} {d.summary}" + (" (seeded per file)" if d.seeded else ""))
        for prm in d.params:
            rule = f"; {prm.valid}" if prm.valid else ""
            lines.append(f"  {'':<10}   {prm.name}={prm.default:g}  {prm.help}{rule}")
    return "\n".join(lines) + "\n\n"


def build_parser() -> argparse.ArgumentParser:
    from .degrade import DEGRADATIONS

    fmt = HelpFormatter
    p = Parser(prog="tiepoint", formatter_class=fmt, description="Enhance dark, hazy or low-contrast survey "
               "images for Structure-from-Motion, and measure whether it helped.",
               epilog="exit status: 0 done, 1 the work failed, 2 the command line cannot run as given")
    p.add_argument("--version", action="version", version=f"tiepoint {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("enhance", help="enhance an image or a folder", epilog=EXAMPLES["enhance"], formatter_class=fmt,
                       description="Enhance an image file or every image in a folder (sub-folders mirrored). "
                       "Outputs keep the input's format, bit depth, size, pixel layout and metadata; a camera "
                       "RAW (DNG, CR2, NEF, ARW ...) is developed to a 16-bit TIFF that keeps its metadata.")
    e.add_argument("input")
    e.add_argument("output")
    e.add_argument("--method", "-m", default="proposed", help="a method name (tiepoint methods) or a pipeline string")
    e.add_argument("--param", "-p", action="append", metavar="KEY=VALUE", help="set a parameter (repeatable)")
    e.add_argument("--quality", type=QUALITY, default=95, help="JPEG quality, 1-100")
    e.add_argument("--jobs", "-j", type=JOBS, default=0, help="local processes, 0: one per core")
    e.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on a Dask distributed cluster (tcp://host:8786); needs a shared file system")
    e.add_argument("--verify", choices=("first", "all", "none"), default="first",
                   help="which outputs get COLMAP's camera check (what COLMAP infers must equal the "
                        "original's): the first of each camera, all, or none; metadata segments are compared "
                        "byte for byte on every output")
    e.add_argument("--max-pixels", type=COUNT, default=200_000_000, help="refuse larger images")
    e.add_argument("--json", action="store_true", help="print a machine-readable summary")
    e.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    e.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bar (default: only on a terminal)")
    e.set_defaults(func=cmd_enhance)

    fr = sub.add_parser("frames", help="extract video frames for SfM", epilog=EXAMPLES["frames"],
                        formatter_class=fmt, description="Write frames of a video as JPEGs named so that "
                        "they sort in time order (prefix_000123.jpg, the frame number), every N frames or "
                        "at a target rate, optionally dropping blurred ones.")
    fr.add_argument("video")
    fr.add_argument("output")
    how = fr.add_mutually_exclusive_group()
    how.add_argument("--every", type=COUNT, help="keep every Nth frame (default: every frame)")
    how.add_argument("--fps", type=POSITIVE_FLOAT, help="keep frames at about this rate")
    fr.add_argument("--drop-blurred", action="store_true",
                    help="drop frames much less sharp than their neighbours (variance of the Laplacian)")
    fr.add_argument("--blur-ratio", type=POSITIVE_FLOAT, default=0.5,
                    help="drop a frame below this fraction of its neighbours' median sharpness")
    fr.add_argument("--prefix", default="frame", help="file name prefix")
    fr.add_argument("--quality", type=QUALITY, default=95, help="JPEG quality, 1-100")
    fr.add_argument("--json", action="store_true", help="print the counts and names written as JSON")
    fr.set_defaults(func=cmd_frames)

    m = sub.add_parser("metrics", help="image quality metrics", epilog=EXAMPLES["metrics"], formatter_class=fmt,
                       description="Entropy, SD, mean, fuzziness, colourfulness and Sobel edges of an image; with "
                       "an enhanced image also MSE, PSNR (inf for identical images), AMBE and CEF. Folders are "
                       "paired by file name; an image without a partner is named and makes the exit status 1.")
    m.add_argument("original")
    m.add_argument("enhanced", nargs="?")
    out = m.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="one JSON object (a list for folders); inf as \"inf\"")
    out.add_argument("--csv", action="store_true", help="CSV, one row per image")
    m.add_argument("--no-edges", action="store_true", help="skip the Sobel edge comparison")
    m.set_defaults(func=cmd_metrics)

    d = sub.add_parser("degrade", help="make test inputs: contrast reduction, low light, vignetting",
                       epilog=_degradations_help() + EXAMPLES["degrade"], formatter_class=fmt,
                       description="Degrade an image or every image in a folder (sub-folders mirrored) to make "
                       "test inputs, as the first paper does; outputs keep the input's format and metadata. "
                       "Noise is seeded per file from --seed and the file's name.")
    d.add_argument("input")
    d.add_argument("output")
    d.add_argument("--kind", choices=tuple(DEGRADATIONS), default="lowlight", help="the degradation")
    d.add_argument("--param", "-p", action="append", metavar="KEY=VALUE",
                   help="set a parameter of the kind (repeatable; listed below)")
    d.add_argument("--seed", type=int, default=0, help="noise seed, combined with each file name")
    d.add_argument("--quality", type=QUALITY, default=95, help="JPEG quality, 1-100")
    d.set_defaults(func=cmd_degrade)

    ms = sub.add_parser("methods", help="list methods and steps with parameters", epilog=EXAMPLES["methods"],
                        formatter_class=fmt, description="List the named methods (each a pipeline of steps) "
                        "and the steps with their parameters, defaults and allowed values.")
    ms.add_argument("--json", action="store_true", help="the registry as JSON")
    ms.set_defaults(func=cmd_methods)

    c = sub.add_parser("compare", help="reconstruct original, enhanced and control variants and compare",
                       epilog=EXAMPLES["compare"], formatter_class=fmt,
                       description="Reconstruct the images with COLMAP as they are, after each enhancement, and "
                       "with a lowered SIFT threshold (the control), with identical options and seeds; write "
                       "models, PLY clouds, results.json and tables.md into WORKSPACE. A second run resumes.")
    c.add_argument("images", help="folder of original images")
    c.add_argument("workspace", help="output folder")
    c.add_argument("--methods", help="comma-separated method names (default clahe,proposed; with --auto every "
                   "registry method is a candidate)")
    c.add_argument("--pipeline", action="append", metavar="NAME=PIPELINE", help="an extra variant from a pipeline")
    auto = c.add_argument_group("automatic choice (tiepoint tune, then the full runs)")
    auto.add_argument("--auto", action="store_true",
                      help="tune on a sample first, then reconstruct in full only the original, the best --top "
                           "candidates and the threshold control")
    auto.add_argument("--top", type=COUNT, default=2, help="with --auto: candidates reconstructed in full")
    _add_tune_options(auto)
    ctl = c.add_mutually_exclusive_group()
    ctl.add_argument("--sweep", help="SIFT thresholds of the control sweep (default 0.004,0.002,0.001)")
    ctl.add_argument("--threshold", type=POSITIVE_FLOAT, help="one fixed control threshold instead of a sweep")
    ctl.add_argument("--no-control", action="store_true", help="run no threshold control (not recommended)")
    c.add_argument("--reference-images", help="a reference set with the same file names (e.g. normal-light twins)")
    c.add_argument("--reference-model", help="a COLMAP model to measure camera pose errors against")
    c.add_argument("--repeats", type=COUNT, default=1,
                   help="mapping runs per variant with seeds seed..seed+N-1")
    c.add_argument("--colours", choices=("original", "enhanced"), default="original",
                   help="point colours of enhanced variants: from the original images or the enhanced ones")
    _add_geo_options(c)
    c.add_argument("--no-report", action="store_true", help="skip report.html")
    c.add_argument("--dense", action="store_true", help="a dense cloud and Poisson mesh of every variant")
    c.add_argument("--scheduler", metavar="ADDRESS",
                   help="run every variant's stages as tasks on a Dask distributed cluster (tcp://host:8786; the "
                        "workers must see the same file system paths); the results are those of a local run")
    _add_sfm_options(c)
    _add_dense_options(c)
    c.set_defaults(func=cmd_compare)

    from .experiment.results import TUNE_RANKED_BY

    tn = sub.add_parser("tune", help="choose the enhancement and SIFT threshold for a survey from a sample",
                        epilog=EXAMPLES["tune"], formatter_class=fmt,
                        description="Rank candidate preparations of the images (the original, a SIFT threshold "
                        "sweep, every registry method, their parameter neighbours and enhancement with a lowered "
                        f"threshold) by how well a sample of them reconstructs with COLMAP ({TUNE_RANKED_BY}), with "
                        "the options a full run would use, but features at --sample-image-size; write "
                        "WORKSPACE/tune.json. A second run resumes. The score predicts the sparse reconstruction, "
                        "not dense points.")
    tn.add_argument("images", help="folder of original images")
    tn.add_argument("workspace", help="output folder (tune.json, and the sample's reconstructions in tune/)")
    tn.add_argument("--methods", help="comma-separated registry methods to try (default: every one)")
    tn.add_argument("--pipeline", action="append", metavar="NAME=PIPELINE", help="an extra candidate")
    _add_tune_options(tn)
    tn.add_argument("--top", type=COUNT, default=2,
                    help="candidates besides the original whose places are settled exactly, as compare --auto's "
                         "--top: the sample is mapped only for the candidates that could change them, the choice "
                         "or the best lowered threshold (as many as there are candidates: every one but the original, "
                         "which compare --auto runs in full anyway)")
    tn.add_argument("--write", metavar="DIR",
                    help="write the chosen enhancement of every image to DIR (metadata kept and checked)")
    tn.add_argument("--overwrite", action="store_true", help="with --write: " + OVERWRITE_HELP)
    tn.add_argument("--json", action="store_true", help="print tune.json")
    _add_sfm_options(tn)
    tn.set_defaults(func=cmd_tune)

    dn = sub.add_parser("dense", help="dense clouds and Poisson meshes of an experiment's models (CPU)",
                        epilog=EXAMPLES["dense"], formatter_class=fmt,
                        description="Undistort, compute a depth and normal map per image on the CPU (plane sweep "
                        "with NCC, coarse to fine, checked against the neighbours' maps), fuse them with COLMAP's "
                        "stereo fusion and mesh the cloud (Poisson). WORKSPACE is an experiment workspace (every "
                        "variant, results.json updated, sparse stages reused) or a COLMAP model with --images.")
    dn.add_argument("workspace", help="experiment workspace, or a COLMAP model folder")
    dn.add_argument("--images", help="for a COLMAP model: the images it was made from")
    dn.add_argument("--colour-images", help="for a COLMAP model: take colours from these instead (same names)")
    dn.add_argument("--out", default="dense", help="for a COLMAP model: output folder")
    dn.add_argument("--jobs", type=JOBS, default=0,
                    help="images at once in separate processes, 0: one")
    dn.add_argument("--json", action="store_true", help="for a COLMAP model: print the result as JSON")
    dn.add_argument("--no-report", action="store_true", help="skip report.html")
    dn.add_argument("--verbose", action="store_true", help="show COLMAP's own log")
    from .sfm.reconstruct import MAPPERS

    dn.add_argument("--mapper", choices=MAPPERS,
                    help="for an experiment: map its variants again with this mapper first (default: as they were)")
    _add_dense_options(dn)
    dn.set_defaults(func=cmd_dense)

    gr = sub.add_parser("georeference", help="georeference one COLMAP model with control points, measure check points",
                        epilog=EXAMPLES["georeference"], formatter_class=fmt,
                        description="Triangulate the targets of an OpenDroneMap gcp_list.txt in MODEL, fit a "
                        "similarity on the control points (robust, at least 3), adjust the model with them in a "
                        "bundle adjustment (--gcp-mode), and report check point errors; without GCP_LIST, align "
                        "the model to the EXIF GPS of the --images (robust, in their UTM zone); with --images "
                        "also a DSM and an orthophoto (GeoTIFF).")
    gr.add_argument("model", help="a COLMAP model folder (cameras, images, points3D)")
    gr.add_argument("gcp_list", nargs="?", help="OpenDroneMap ground control file (none: the images' GPS)")
    gr.add_argument("--images", help="the original images, for the orthophoto's colours (and the DSM)")
    gr.add_argument("--out", default="georeferenced", help="output folder")
    gr.add_argument("--seed", type=int, default=0, help="seed of the robust fit and the automatic split")
    gr.add_argument("--json", action="store_true", help="print accuracy.json")
    _add_geo_options(gr, gcp_option=False)
    gr.set_defaults(func=cmd_georeference)

    rp = sub.add_parser("report", help="write report.html for an experiment workspace", epilog=EXAMPLES["report"],
                        formatter_class=fmt, description="One self-contained HTML page (figures embedded, "
                        "readable offline) from WORKSPACE/results.json and the models and images beside it.")
    rp.add_argument("workspace")
    rp.set_defaults(func=cmd_report)

    dm = sub.add_parser("demo", help="render the built-in synthetic survey and run the experiment on it",
                        epilog=EXAMPLES["demo"], formatter_class=fmt,
                        description="Render a synthetic survey (dark, vignetted, noisy images; their bright twins; "
                        "true poses; control targets) into WORKSPACE/survey and run the experiment on it: "
                        "original, CLAHE, the proposed method and the threshold control.")
    dm.add_argument("workspace", nargs="?", default="tiepoint-demo", help="output folder")
    dm.add_argument("--images", type=COUNT, default=20, help="at least this many images (a block about 4:3)")
    dm.add_argument("--image-size", default="640x480", metavar="WxH", help="pixels of each image")
    dm.add_argument("--terrain", choices=("auto", "raster", "procedural"), default="auto",
                    help="raster: the block as one ground grid (small blocks); procedural: evaluated per ray, "
                    "memory of one image at any size; auto: raster up to about 20 images")
    dm.add_argument("--crs", default="EPSG:32632",
                    help="projected CRS the block lies in (UTM 32N, 47.8 N 9.0 E): GPS in the EXIF, "
                    "gcp_list.txt in it")
    dm.add_argument("--gps-noise", type=_number(float, Range(0)), default=2.0, metavar="M",
                    help="GPS error, standard deviation per axis in metres (seeded)")
    dm.add_argument("--no-gps", action="store_true",
                    help="no GPS, the survey in a local frame (the images of earlier versions)")
    dm.add_argument("--lens", action="store_true",
                    help="radial distortion of a consumer drone lens (COLMAP RADIAL, about 3 %% barrel in the "
                    "corners; k1, k2 in survey.json)")
    dm.add_argument("--k1", type=float, help="radial distortion k1 (COLMAP's RADIAL model)")
    dm.add_argument("--k2", type=float, help="radial distortion k2")
    dm.add_argument("--seed", type=int, default=0, help="seed of the rendering and of COLMAP")
    add_camera_model(dm)
    dm.add_argument("--render-only", action="store_true",
                    help="render the survey into WORKSPACE/survey and stop (for tiepoint compare with options "
                    "of your own)")
    dm.add_argument("--jobs", type=JOBS, default=0,
                    help="variants at once (and images rendered at once on the procedural terrain), 0: one per core")
    dm.add_argument("--dense", action="store_true",
                    help="also dense clouds and Poisson meshes for every variant (DSMs from the dense clouds)")
    dm.add_argument("--verbose", action="store_true", help="show COLMAP's own log")
    dm.set_defaults(func=cmd_demo)
    return p


def _os_reason(e: OSError) -> str:
    return f"{e.filename}: {e.strerror}" if e.filename and e.strerror else str(e)


def main(argv: list[str] | None = None) -> int:
    """Run a command line; returns the exit status (0 done, 1 the work
    failed, 2 the command line cannot run as given)."""
    args = build_parser().parse_args(argv)
    try:
        status = int(args.func(args) or 0)
        sys.stdout.flush()  # a reader that went away shows here, not as Python exits
    except BrokenPipeError:  # e.g. tiepoint methods --json | head -1
        # the Python documentation's way: point stdout at devnull so the flush at exit does not fail again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except (UsageError, FolderInUse) as e:
        print(f"tiepoint: {printable(e)}", file=sys.stderr)
        return 2
    except OSError as e:  # disk full, permissions, a folder gone: the work failed, in one line
        print(f"tiepoint: {printable(_os_reason(e))}", file=sys.stderr)
        return 1
    return status


if __name__ == "__main__":
    sys.exit(main())
