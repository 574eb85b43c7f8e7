"""The noise-limited validation sets of docs/tune.md: night exposures of
well-lit sets made with ``tiepoint degrade --kind night`` (docs/methods.md,
section 8) at two light levels, about 200 and about 40 photons at white.

    python benchmarks/night_sets.py OUT [--shared ../shared/data] [--demo DEMO_SURVEY]

Writes OUT/NAME-night200 and OUT/NAME-night40 for

* the lom scenes' normal-light twins (``lom/SCENE/high``, 500 x 375);
* brighton (18 DJI images, 1600 x 900, GPS in the EXIF);
* the first 16 images of copr (4272 x 2848);
* the built-in survey's bright renders, where ``--demo`` names a
  ``tiepoint demo WS --render-only`` survey folder (``WS/survey``).

Every set is made by the same command line, printed as it runs, with the
noise seeded by ``--seed`` and each file's name, so the sets can be made
again byte for byte.  A set already made is kept (``degrade`` resumes).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from tiepoint.cli import main as tiepoint

#: the light levels (photons a pixel white by day collects at night) and the rest of the model
LEVELS = (200, 40)
NIGHT = {"gain": "0.015", "read_noise": "2", "vignetting": "0.5"}
QUALITY = 90


def make(src: Path, out: Path, seed: int) -> None:
    for photons in LEVELS:
        dst = out.with_name(f"{out.name}-night{photons}")
        argv = (["degrade", str(src), str(dst), "--kind", "night", "--seed", str(seed), "--quality", str(QUALITY)]
                + [a for k, v in {**NIGHT, "photons": str(photons)}.items() for a in ("--param", f"{k}={v}")])
        print("tiepoint " + " ".join(argv), file=sys.stderr, flush=True)
        if tiepoint(argv) != 0:
            raise SystemExit(f"{src}: degrade failed")


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument("--demo", help="a rendered survey folder (tiepoint demo WS --render-only: WS/survey)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    out, shared = Path(a.out), Path(a.shared)
    out.mkdir(parents=True, exist_ok=True)
    for scene in ("buu", "sofa", "bike", "chair", "shrub"):
        make(shared / "lom" / scene / "high", out / f"lom-{scene}", a.seed)
    make(shared / "brighton" / "images", out / "brighton", a.seed)
    copr16 = out / "copr16-day"  # the first 16 copr images, linked (never copied)
    copr16.mkdir(exist_ok=True)
    for name in sorted(os.listdir(shared / "copr" / "images"))[:16]:
        link = copr16 / name
        if not link.exists():
            link.symlink_to((shared / "copr" / "images" / name).resolve())
    make(copr16, out / "copr16", a.seed)
    if a.demo:
        make(Path(a.demo) / "bright", out / "demo", a.seed)


if __name__ == "__main__":
    main(sys.argv[1:])
