"""``tiepoint demo``: render the built-in survey and run the experiment on it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import UsageError, add_camera_model, add_fields, command, from_args, output_folder, quiet_colmap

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
    from ..survey.demo import DemoOptions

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
    from ..batch import progress_bar
    from ..survey.demo import DemoError, DemoOptions, run_demo

    quiet_colmap(args.verbose)
    root = Path(args.workspace)
    output_folder(root, "workspace")
    bars: list = []  # a bar on a terminal, made when the rendering starts; elsewhere the library's log lines

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(progress_bar(total, None, sys.stderr))
        bars[0].update(1)

    try:
        demo = run_demo(root, from_args(DemoOptions, args), camera_model=args.camera_model,
                        command=" ".join(["tiepoint"] + sys.argv[1:]), progress=progress if sys.stderr.isatty() else None)
    except (DemoError, ValueError) as e:
        raise UsageError(str(e)) from None
    finally:
        for bar in bars:
            bar.close()
    print(demo.text)
    return 0
