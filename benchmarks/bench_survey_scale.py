"""The experiment at survey resolution: what it costs per stage and per
image, today's settings against faster ones, in the same run (docs/scale.md).

    python benchmarks/bench_survey_scale.py SURVEY WORKDIR [--sizes 165] [--configs today,fast]
        [--methods clahe --thresholds 0.002] [--mapper global] [--matcher spatial] [--jobs 2] [--threads 1] [--repeats 1]
        [--subset first|block] [--truth MODEL] [--gcp gcp_list.txt] [--base today]

SURVEY is a folder of GPS-tagged images (the bright renders of ``tiepoint
demo WS --images 400 --image-size 2000x1500 --render-only``, or a real
survey); a size N takes its first N images in name order (``--subset
first``: the first flight lines, which for a few lines is a long, narrow
strip) or the N whose GPS positions are nearest the survey's middle
(``--subset block``: a compact block of several lines).  ``--truth`` (a
COLMAP model of the true cameras: the render's ``truth/``) adds each
variant's camera position and rotation errors against it, so that a model
which registers every image but is bent or folded is seen as such.  Every size and configuration is a ``compare`` of
the same variants with spatial matching (the pairs the GPS gives, at every
size, so that sizes compare), in a workspace of its own; the figures per
stage come from the stages' own records.  Configurations:

* ``today``: the defaults of 22 December 2026 (COLMAP's SIFT from the first
  octave -1, 8,192 features, 20 neighbours, the global mapper on every
  track);
* ``default``: the defaults (COLMAP's first octave -1 since 24 December;
  the global mapper on 1,000 tracks per image);
* ``octave0``: the defaults with the first octave 0 (the default from 1,000
  px on 23 and 24 December: the "default" rows of docs/scale.md measured on
  renders, and the ``default`` rows of its real photographs, ran so);
* ``every``: the defaults but the global mapper on every track (as until
  23 December);
* ``fast``: the levers as given (``--fast``, JSON);
* ``opencv``: OpenCV's SIFT, one detection for the sweep (--extractor opencv);
* ``n12``, ``f4096``: one lever at a time on top of ``default``;
* ``by-variant``: the defaults, each variant whole in one process of the
  pool (the local schedule until 24 December) instead of step by step.

Prints one Markdown row per run, and the ratios against ``today`` (or
``--base``) of the same size; writes WORKDIR/scale.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from tiepoint.experiment.compare import Experiment  # tiepoint first: it loads zlib before pycolmap
from tiepoint.experiment.options import ExperimentOptions
from tiepoint.io.files import write_json
from tiepoint.sfm.reconstruct import SfmOptions

import pycolmap  # noqa: E402

CONFIGS = {
    "today": {"first_octave": -1, "global_tracks": 0},
    "default": {},
    "octave0": {"first_octave": 0},
    "every": {"global_tracks": 0},
    "n12": {"neighbours": 12},
    "f4096": {"max_features": 4096},
    "opencv": {"extractor": "opencv"},
    # the defaults, each variant whole in one process of the pool (the local schedule until 24 December)
    "by-variant": {"schedule": "variants"},
}


def stage_seconds(ws: Path) -> dict[str, float]:
    """Summed recorded seconds per stage kind over every variant."""
    out: dict[str, float] = {}
    for stages in variant_seconds(ws).values():
        for kind, v in stages.items():
            out[kind] = out.get(kind, 0.0) + v
    return out


def variant_seconds(ws: Path) -> dict[str, dict[str, float]]:
    """Each variant's recorded seconds per stage kind."""
    out: dict[str, dict[str, float]] = {}
    for rec in (ws / "variants").glob("*/stages.json"):
        mine = out.setdefault(rec.parent.name, {})
        for name, r in json.loads(rec.read_text()).items():
            kind = name.split("-")[0]
            mine[kind] = mine.get(kind, 0.0) + float(r.get("seconds", 0.0))
    return out


def block(images: Path, every: list[str], size: int) -> list[str]:
    """The ``size`` images whose GPS positions are nearest the middle (the
    median position) of the survey's, in name order."""
    import numpy as np

    from tiepoint.geo.gps import image_fixes, projected

    fixes, _ = image_fixes(images, every)
    if len(fixes) < size:
        sys.exit(f"{images}: {len(fixes)} of {len(every)} images have a GPS position; --subset block needs {size}")
    pos, _ = projected(fixes)
    middle = np.median(np.array(list(pos.values())), axis=0)
    near = sorted(pos, key=lambda n: (float(np.linalg.norm(pos[n][:2] - middle[:2])), n))[:size]
    return sorted(near)


def run(images: Path, names: list[str], ws: Path, sfm: SfmOptions, a, schedule: str = "steps") -> dict:
    thresholds = [float(t) for t in a.thresholds.split(",") if t]
    opts = ExperimentOptions(methods=[m for m in a.methods.split(",") if m], thresholds=thresholds, jobs=a.jobs,
                             repeats=a.repeats,
                             names=names, quality=False, georeference=a.gcp is not None, gcp=a.gcp, sfm=sfm,
                             reference_model=a.truth)
    t = time.perf_counter()
    exp = Experiment(images, ws, opts, log=lambda m: None)
    exp.schedule = schedule
    doc = exp.run(command="bench_survey_scale")
    wall = time.perf_counter() - t
    return {"wall": wall, "resumed": bool(doc["timing"].get("resumed")), "stages": stage_seconds(ws),
            "per_variant": variant_seconds(ws),
            "variants": {v["name"]: {"registered": v["registered"], "points3D": v["points3D"], "images": v["images"],
                                     "keypoints": v["keypoints"], "pairs": v["verified_pairs"],
                                     **({"pose": v["pose"]} if v.get("pose") else {}),
                                     **({"accuracy": {k: v["accuracy"].get(k) for k in ("rmse_xy", "rmse_z")}}
                                        if v.get("accuracy") else {})}
                         for v in doc["variants"]}}


def main(argv: list[str]) -> None:
    from tiepoint.cli import add_camera_model

    ap = argparse.ArgumentParser()
    ap.add_argument("survey")
    ap.add_argument("workdir")
    ap.add_argument("--sizes", default="165")
    ap.add_argument("--configs", default="today,fast")
    ap.add_argument("--fast", default='{"first_octave": 0, "neighbours": 12}', help="the fast configuration (JSON)")
    ap.add_argument("--methods", default="clahe", help="comma-separated, '' for none")
    ap.add_argument("--thresholds", default="0.002", help="the sweep: comma-separated, '' for none")
    ap.add_argument("--mapper", default="global")
    ap.add_argument("--matcher", default="spatial", help="spatial (GPS) or auto (exhaustive up to 100 images)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-image-size", type=int, default=3200)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1, help="mapping seeds per variant")
    ap.add_argument("--subset", choices=("first", "block"), default="first",
                    help="a size N takes the first N images by name, or the N nearest the survey's middle")
    ap.add_argument("--base", default="today", choices=sorted(CONFIGS),
                    help="the configuration the ratios are against (run it first in the same call)")
    ap.add_argument("--truth", type=Path, default=None, help="a COLMAP model of the true cameras: pose errors")
    ap.add_argument("--gcp", type=Path, default=None,
                    help="an OpenDroneMap gcp_list.txt: every variant georeferenced, check point RMSE in every row")
    add_camera_model(ap)
    a = ap.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    images, work = Path(a.survey), Path(a.workdir)
    configs = {**CONFIGS, "fast": json.loads(a.fast)}
    every = sorted(p.name for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".tif", ".png"))
    out_path = work / "scale.json"
    out = json.loads(out_path.read_text()) if out_path.is_file() else {}
    for size in (int(s) for s in a.sizes.split(",")):
        if size > len(every):
            sys.exit(f"{images}: {len(every)} images, fewer than the size {size}")
        names = every[:size] if a.subset == "first" else block(images, every, size)
        for config in a.configs.split(","):
            levers = dict(configs[config])
            schedule = levers.pop("schedule", "steps")
            sfm = SfmOptions(max_image_size=a.max_image_size, matcher=a.matcher, mapper=a.mapper,
                             camera_model=a.camera_model, threads=a.threads, **levers)
            key = f"{size}-{config}" + ("-block" if a.subset == "block" else "")
            out[key] = {"size": size, "config": config, "options": configs[config],
                        **run(images, names, work / key, sfm, a, schedule)}
            write_json(out_path, out)
            r, base = out[key], out.get(key.replace(f"-{config}", f"-{a.base}", 1))
            per = {k: v / size for k, v in r["stages"].items()}
            said = " ".join(f"{k} {v:.1f}" for k, v in sorted(per.items()))
            pts = {n: v["points3D"] for n, v in r["variants"].items()}
            ratio = ""
            if base and config != a.base:
                ratio = (f" | wall {r['wall'] / base['wall']:.2f}x {a.base}; points "
                         + ", ".join(f"{n} {pts[n] / max(base['variants'][n]['points3D'], 1):.2f}" for n in pts))
            print(f"| {size} | {config} | {r['wall']:.0f} s | {said} s/image | "
                  + ", ".join(f"{n} {v['registered']:.0f}/{v['images']} {v['points3D']:.0f}{posed(v)}" for n, v in
                              r["variants"].items()) + ratio + " |", flush=True)


def posed(v: dict) -> str:
    """`` (0.03 m, 0.02 deg)``: the median camera position and rotation errors, and `` (check XY 0.123 m, Z
    0.456 m)``: the check point RMSE, where measured."""
    p, acc = v.get("pose"), v.get("accuracy") or {}
    out = f" ({p['position_median']:.3g} m, {p['rotation_median_deg']:.2g} deg)" if p else ""
    if acc.get("rmse_xy") is not None:
        out += f" (check XY {acc['rmse_xy']:.3f} m, Z {acc['rmse_z']:.3f} m)"
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
