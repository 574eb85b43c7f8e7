"""The command line, and nothing else: every command parses its arguments
and calls the library.  Each command's parser is built beside the command
(:mod:`.enhance`, :mod:`.measure`, :mod:`.compare`, :mod:`.dense`,
:mod:`.georeference`, :mod:`.demo`); what they share is in :mod:`.common`.

Exit status: 0 done; 1 the work failed (some files, a fit, a write, output
cut off by a closed pipe); 2 the command line cannot run as given (an
unknown method, a bad option value or --param, a missing or unusable input,
an output that cannot be written, a folder in use); 130 interrupted (Ctrl-C;
a rerun resumes).  Every error is one line on stderr that starts with
``tiepoint: `` (argparse's usage line may come first).
"""

from __future__ import annotations

import argparse
import os
import sys

from .. import __version__
from ..runtime import INTERRUPTED, FolderInUse
from ..text import printable
from . import compare, demo, dense, georeference, images
from .common import HelpFormatter, Parser, UsageError, add_camera_model

__all__ = ["add_camera_model", "build_parser", "exit_status", "main", "UsageError"]

#: the modules of the commands, in the order ``tiepoint --help`` lists them
COMMANDS = (images, compare, dense, georeference, demo)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="tiepoint", formatter_class=HelpFormatter, description="Enhance dark, hazy or low-contrast "
               "survey images for Structure-from-Motion, and measure whether it helped.",
               epilog="exit status: 0 done, 1 the work failed, 2 the command line cannot run as given, 130 Ctrl-C")
    p.add_argument("--version", action="version", version=f"tiepoint {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for module in COMMANDS:
        module.add(sub)
    return p


def exit_status(e: BaseException) -> int | None:
    """The exit status of an error a command lets through: the library's
    errors say theirs (``exit_status``: 1 the work failed, 2 the command line
    cannot run as given), a bad value (ValueError) and a folder in use are the
    command line's, an OSError (disk full, permissions) the work's, Ctrl-C
    130; None for anything else, a bug, which shows its traceback."""
    if hasattr(e, "exit_status"):
        return int(e.exit_status)
    if isinstance(e, (UsageError, FolderInUse, ValueError)):
        return 2
    return 1 if isinstance(e, OSError) else 130 if isinstance(e, KeyboardInterrupt) else None


def main(argv: list[str] | None = None) -> int:
    """Run a command line; returns the exit status (0 done, 1 the work
    failed, 2 the command line cannot run as given, 130 interrupted)."""
    args = build_parser().parse_args(argv)
    try:
        status = int(args.func(args) or 0)
        sys.stdout.flush()  # a reader that went away shows here, not as Python exits
    except BrokenPipeError:  # e.g. tiepoint methods --json | head -1
        # the Python documentation's way: point stdout at devnull so the flush at exit does not fail again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except (Exception, KeyboardInterrupt) as e:
        status = exit_status(e)
        if status is None:
            raise
        reason = f"{e.filename}: {e.strerror}" if isinstance(e, OSError) and e.filename and e.strerror else str(e)
        print(f"tiepoint: {INTERRUPTED if status == 130 else printable(reason)}", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
