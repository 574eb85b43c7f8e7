"""``tiepoint demo``: render the built-in survey and run the experiment on it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..batch import progress_bar
from ..io.files import writable_folder
from ..survey.demo import DemoOptions, run_demo
from .common import add_camera_model, add_fields, command, command_line, from_args, quiet_colmap

EXAMPLES = """\
  tiepoint demo                  # renders a survey and runs the experiment in ./tiepoint-demo
  tiepoint demo /tmp/demo --images 12
  tiepoint demo --dense          # with dense clouds, meshes and DSMs from the dense clouds
  tiepoint demo big --images 400 # a larger block (procedural terrain, bounded memory); a rerun keeps it
  tiepoint demo lens --lens      # through a consumer drone lens: doming for the mapper to remove
  tiepoint demo exact --gps-noise 0   # GPS in the EXIF without error
  tiepoint demo s800 --images 800 --render-only   # only the survey, for compare runs of your own
"""


def add(sub) -> None:
    dm = command(sub, "demo", "render the built-in synthetic survey and run the experiment on it",
                 "Render a synthetic survey (dark, vignetted, noisy images; their bright twins; true poses; control "
                 "targets) into WORKSPACE/survey and run the experiment on it: original, CLAHE, the proposed method "
                 "and the threshold control.", EXAMPLES)
    dm.add_argument("workspace", nargs="?", default="tiepoint-demo", help="output folder")
    add_fields(dm, DemoOptions)
    add_camera_model(dm)
    dm.add_argument("--verbose", action="store_true", help="show COLMAP's own log")
    dm.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    quiet_colmap(args.verbose)
    writable_folder(args.workspace, "workspace")
    bars: list = []  # a bar on a terminal, made when the rendering starts; elsewhere the library's log lines

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(progress_bar(total, None, sys.stderr))
        bars[0].update(1)

    try:
        demo = run_demo(Path(args.workspace), from_args(DemoOptions, args), camera_model=args.camera_model,
                        command=command_line(), progress=progress if sys.stderr.isatty() else None)
    finally:
        for bar in bars:
            bar.close()
    print(demo.text)
    return 0
