"""What the commands share: the errors and help of the command line, the
argument types that check a value when it is parsed, and the option groups
of the reconstruction, georeferencing, dense and tune options, each with
its defaults taken from the option dataclass it fills."""

from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path
from typing import NoReturn

import pycolmap

from ..experiment.tune import TuneOptions
from ..geo.service import GeoOptions
from ..methods.registry import POSITIVE, Range
from ..options import add_fields, from_args, number
from ..sfm.dense import DenseOptions
from ..sfm.reconstruct import SfmOptions
from ..stereo import StereoOptions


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


def command(sub, name: str, help: str, description: str, examples: str) -> argparse.ArgumentParser:
    """A command's parser, with its description, examples and Tiepoint's help."""
    return sub.add_parser(name, help=help, description=description, epilog="examples:\n" + examples,
                          formatter_class=HelpFormatter)


QUALITY = number(int, Range(1, 100))
JOBS = number(int, Range(0))
COUNT = number(int, Range(1))
POSITIVE_FLOAT = number(float, POSITIVE)
#: a random seed: what NumPy and COLMAP take (0 to 2^32 - 1)
SEED = number(int, Range(0, 2**32 - 1))


#: the help of --overwrite, for every command that writes images into a folder the user names
OVERWRITE_HELP = ("replace files in the output folder that Tiepoint did not write (without it such a file is "
                  "never replaced: the run is refused, naming it)")


def key_values(items: list[str] | None, option: str = "--param", key: str = "KEY", value: str = "VALUE",
               unique: bool = False) -> dict[str, str]:
    """``option KEY=VALUE`` items as a dictionary; with ``unique`` a key
    given twice is refused (the first would be lost)."""
    out: dict[str, str] = {}
    for item in items or []:
        k, eq, v = item.partition("=")
        if not eq or not k.strip():
            raise UsageError(f"{option} expects {key}={value}, got {item!r}")
        if unique and k.strip() in out:
            raise UsageError(f"{option} {k.strip()!r} is given twice")
        out[k.strip()] = v.strip()
    return out


def pipelines(args: argparse.Namespace) -> dict[str, str]:
    """``--pipeline NAME=PIPELINE`` items, each name once."""
    return key_values(args.pipeline, "--pipeline", "NAME", "PIPELINE", unique=True)


def tables_and_report(workspace: Path, no_report: bool) -> int:
    """Print an experiment's tables.md, and write its report unless ``no_report``."""
    print((workspace / "tables.md").read_text())
    if not no_report:
        from ..report.html import build_report  # here: matplotlib.pyplot, a quarter of every start
        print(f"report: {build_report(workspace)}", file=sys.stderr)
    return 0


def command_line() -> str:
    """The command as typed, for the experiment's record."""
    return " ".join(["tiepoint"] + sys.argv[1:])


def quiet_colmap(verbose: bool) -> None:
    pycolmap.logging.minloglevel = 0 if verbose else 2


def add_camera_model(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--camera-model``, the same for every command and benchmark that reconstructs."""
    add_fields(p, SfmOptions, ("camera_model",))


def add_sfm_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("reconstruction (pycolmap, the same for every variant)")
    add_fields(g, SfmOptions)
    g.add_argument("--jobs", type=JOBS, default=0, help="processes the variants' stages run on, 0: one per core "
                   "(never more than the cores, the memory holds, or the variants times the seeds)")
    g.add_argument("--quality", type=QUALITY, default=95, help="JPEG quality of enhanced images, 1-100")
    g.add_argument("--verbose", action="store_true", help="show COLMAP's own log")


def add_dense_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("dense cloud and mesh")
    add_fields(g, DenseOptions)
    add_fields(g, StereoOptions)


def dense_options(args: argparse.Namespace, jobs: int = 1):
    return from_args(DenseOptions, args, jobs=jobs, stereo=from_args(StereoOptions, args))


def add_geo_options(p: argparse.ArgumentParser, gcp_option: bool = True) -> None:
    g = p.add_argument_group("georeferencing: ground control (OpenDroneMap gcp_list.txt), else the images' EXIF GPS")
    if gcp_option:
        g.add_argument("--gcp", metavar="GCP_LIST", help="georeference every variant to these control points and "
                       "measure check points (without it, images with GPS are georeferenced to their positions)")
    ck = g.add_mutually_exclusive_group()
    ck.add_argument("--check", metavar="NAME,NAME", help="these targets are check points; the rest control")
    ck.add_argument("--check-auto", choices=("corners", "spread"),
                    help="half the targets as check points: at the block's corners (default, as the first "
                         "paper) or spread evenly")
    add_fields(g, GeoOptions)


def check_names(args: argparse.Namespace) -> list[str] | None:
    """``--check NAME,NAME`` as names."""
    return [c.strip() for c in args.check.split(",") if c.strip()] if args.check else None


def tune_options(args: argparse.Namespace, sfm):
    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods is not None else None
    return from_args(TuneOptions, args, methods=methods, pipelines=pipelines(args), jobs=args.jobs,
                     jpeg_quality=args.quality, sfm=sfm)
