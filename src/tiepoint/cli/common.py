"""What the commands share: the errors and help of the command line, the
argument types that check a value when it is parsed, and the option groups
of the reconstruction, georeferencing, dense and tune options, each with
its defaults taken from the option dataclass it fills."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import textwrap
from pathlib import Path
from typing import Any, Callable, NoReturn

from ..methods.registry import POSITIVE, Range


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


def number(kind: type, valid: Range) -> Callable[[str], Any]:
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


QUALITY = number(int, Range(1, 100))
JOBS = number(int, Range(0))
COUNT = number(int, Range(1))
POSITIVE_FLOAT = number(float, POSITIVE)
#: a random seed: what NumPy and COLMAP take (0 to 2^32 - 1)
SEED = number(int, Range(0, 2**32 - 1))
def checked(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """An argparse type from a library's parser: its ValueError is the
    argument's one-line error."""

    def f(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    f.__name__ = parse.__name__
    return f


def _scheduler(text: str) -> str:
    from ..runtime import scheduler_address

    return scheduler_address(text)


scheduler = checked(_scheduler)
#: the help of --overwrite, for every command that writes images into a folder the user names
OVERWRITE_HELP = ("replace files in the output folder that Tiepoint did not write (without it such a file is "
                  "never replaced: the run is refused, naming it)")


def params(items: list[str] | None) -> dict[str, str]:
    """``--param KEY=VALUE`` items as a dictionary."""
    out = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise UsageError(f"--param expects KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def output_folder(path: Path, option: str) -> None:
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


def tables_and_report(workspace: Path, no_report: bool) -> int:
    """Print an experiment's tables.md, and write its report unless ``no_report``."""
    print((workspace / "tables.md").read_text())
    if not no_report:
        from ..report.html import build_report

        print(f"report: {build_report(workspace)}", file=sys.stderr)
    return 0


def quiet_colmap(verbose: bool) -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 0 if verbose else 2


# ------------------------------------------------ options from the dataclasses


def add_fields(g, cls: type, only: tuple[str, ...] | None = None) -> None:
    """The arguments of the fields of option dataclass ``cls`` that the
    command line offers (:func:`tiepoint.options.option`), with their
    defaults, help and checked values; ``only`` these fields, where given."""
    from ..options import offered

    defaults = cls()
    for f, cli in offered(cls):
        if only is not None and f.name not in only:
            continue
        dest, default = cli.dest or f.name, getattr(defaults, f.name)
        if cli.off:
            g.add_argument(cli.off, action="store_false", dest=dest, help=cli.help)
            continue
        if default is None and cli.kind is bool:  # on, off, or the library's choice
            g.add_argument(cli.flag or "--" + f.name.replace("_", "-"), action=argparse.BooleanOptionalAction,
                           default=None, dest=dest, help=cli.help)
            continue
        kw: dict[str, Any] = {"dest": dest, "help": cli.help, "default": None if default == "" else default}
        if isinstance(default, bool):
            kw["action"] = "store_true"
        elif cli.choices:
            kw["choices"] = cli.choices
        elif cli.parse is not None:
            kw["type"] = checked(cli.parse)
        else:
            kind = cli.kind or type(default)
            kw["type"] = number(kind, cli.valid) if cli.valid is not None else kind
        flag = cli.flag or "--" + f.name.replace("_", "-")
        if not cli.choices and not isinstance(default, bool):
            kw["metavar"] = cli.metavar or flag.lstrip("-").replace("-", "_").upper()
        g.add_argument(flag, *([cli.short] if cli.short else []), **kw)


def from_args(cls: type, args: argparse.Namespace, **more: Any):
    """An option dataclass from the arguments :func:`add_fields` made (a
    field given no value keeps its default), and ``more``."""
    from ..options import offered

    values = {}
    for f, cli in offered(cls):
        v = getattr(args, cli.dest or f.name, None)
        if v is not None:
            values[f.name] = v
    return cls(**values, **more)


def add_camera_model(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--camera-model``, the same for every command and benchmark that reconstructs."""
    from ..sfm.reconstruct import SfmOptions

    add_fields(p, SfmOptions, ("camera_model",))


def add_sfm_options(p: argparse.ArgumentParser) -> None:
    from ..sfm.reconstruct import SfmOptions

    g = p.add_argument_group("reconstruction (pycolmap, the same for every variant)")
    add_fields(g, SfmOptions)
    g.add_argument("--jobs", type=JOBS, default=0, help="variants reconstructed at once in separate processes, "
                   "0: one per core (never more than the cores, nor than the memory holds)")
    g.add_argument("--quality", type=QUALITY, default=95, help="JPEG quality of enhanced images, 1-100")
    g.add_argument("--verbose", action="store_true", help="show COLMAP's own log")


def sfm_options(args: argparse.Namespace):
    from ..sfm.reconstruct import SfmOptions

    return from_args(SfmOptions, args)


def pipelines(args: argparse.Namespace) -> dict[str, str]:
    """``--pipeline NAME=PIPELINE`` items as a dictionary; a name given twice
    is refused (the first would be lost)."""
    out: dict[str, str] = {}
    for item in args.pipeline or []:
        name, eq, text = item.partition("=")
        if not eq or not name.strip():
            raise UsageError(f"--pipeline expects NAME=PIPELINE, got {item!r}")
        if name.strip() in out:
            raise UsageError(f"--pipeline {name.strip()!r} is given twice")
        out[name.strip()] = text.strip()
    return out


def add_dense_options(p: argparse.ArgumentParser) -> None:
    from ..sfm.dense import DenseOptions
    from ..stereo import StereoOptions

    g = p.add_argument_group("dense cloud and mesh")
    add_fields(g, DenseOptions)
    add_fields(g, StereoOptions)


def dense_options(args: argparse.Namespace, jobs: int = 1):
    from ..sfm.dense import DenseOptions
    from ..stereo import StereoOptions

    return from_args(DenseOptions, args, jobs=jobs, stereo=from_args(StereoOptions, args))


def add_geo_options(p: argparse.ArgumentParser, gcp_option: bool = True) -> None:
    from ..geo.service import GeoOptions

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


def geo_options(args: argparse.Namespace):
    from ..geo.service import GeoOptions

    return from_args(GeoOptions, args)


def check_names(args: argparse.Namespace) -> list[str] | None:
    """``--check NAME,NAME`` as names."""
    return [c.strip() for c in args.check.split(",") if c.strip()] if args.check else None


def add_tune_options(g) -> None:
    from ..experiment.tune import TuneOptions

    add_fields(g, TuneOptions)


def tune_options(args: argparse.Namespace, sfm):
    from ..experiment.tune import TuneOptions

    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else None
    return from_args(TuneOptions, args, methods=methods, pipelines=pipelines(args), jobs=args.jobs,
                     jpeg_quality=args.quality, sfm=sfm)
