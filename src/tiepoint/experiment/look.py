"""The workspace's own stages, done once per image set whatever the
variants: the *look* (low-resolution features of every original, with the
GPS pose priors of their EXIF), each original's neighbours by appearance,
and the pairs every variant matches, chosen from the originals so that the
variants differ only in their features.  Recorded in the workspace's
``stages.json`` like a variant's stages (:mod:`tiepoint.sfm.ledger`).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pycolmap

from ..io.files import fingerprint
from ..sfm import pairs as P
from ..sfm import reconstruct as R
from ..runtime import cores
from ..sfm.ledger import StageError, listing, run_stage
from .workspace import Workspace

#: the look: low-resolution features of every original, a low threshold so that dark images have some too
LOOK_SIZE, LOOK_FEATURES, LOOK_THRESHOLD = 640, 1024, 0.002
#: the look's detector, whatever the run's (COLMAP's SIFT from the doubled first octave, whole images)
LOOK_DETECTOR = {"extractor": "colmap", "first_octave": -1, "dsp": False, "window": 1.0}


def look(ws: Workspace, images: Path, names: list[str], sfm: R.SfmOptions, log: Callable[[str], None]) -> Path:
    """A database of low-resolution features of the original images, with
    the GPS pose priors of their EXIF: what choosing pairs and samples
    needs (done once per image set)."""
    db = ws.look
    key = fingerprint(["look", pycolmap.__version__, listing(images, names, ws.digests), LOOK_SIZE, LOOK_FEATURES,
                       LOOK_THRESHOLD, sfm.camera_model, sfm.single_camera])

    def check(rec: dict) -> str | None:
        held = set(R.database_images(db))
        lost = [n for n in names if n not in held]
        return None if not lost else (f"{len(lost)} image(s) could not be read by COLMAP: {lost[0]}"
                                      + (" ..." if len(lost) > 1 else ""))

    def work() -> dict[str, Any]:
        # every core: an image's features do not depend on how many threads extract the set (tested), and
        # nothing else runs yet
        R.extract(db, images, names, replace(sfm, max_image_size=LOOK_SIZE, max_features=LOOK_FEATURES,
                                             camera_params="", peak_threshold=LOOK_THRESHOLD,
                                             threads=max(sfm.threads, cores()), **LOOK_DETECTOR))
        log(f"  look: low-resolution features of {len(names)} images")
        return {"images": len(names)}

    run_stage(ws, "look", key, check, work, log, "workspace")
    return db


def neighbours(ws: Workspace, images: Path, names: list[str], sfm: R.SfmOptions, count: int,
               log: Callable[[str], None]) -> dict[tuple[str, str], int]:
    """Each original's verified neighbours by appearance (a vocabulary tree
    trained on the look's features, :func:`tiepoint.sfm.pairs.appearance_pairs`),
    with their inlier counts."""
    db = look(ws, images, names, sfm, log)
    key = fingerprint(["neighbours", ws.stages()["look"]["fingerprint"], count, sfm.seed])

    def check(rec: dict) -> str | None:
        pairs = rec.get("pairs")
        ok = isinstance(pairs, list) and all(
            isinstance(p, list) and len(p) == 3 and isinstance(p[0], str) and isinstance(p[1], str)
            and type(p[2]) is int and 0 <= p[2] < 2**31 for p in pairs)
        return None if ok else "its pairs are missing or malformed"

    def work() -> dict[str, Any]:
        try:
            weights = P.appearance_pairs(db, ws.vocab_tree, count=count, seed=sfm.seed)
        except ValueError as e:
            raise StageError(f"{images}: {e}") from None
        log(f"  neighbours: {len(weights)} verified pairs by appearance")
        return {"pairs": [[a, b, w] for (a, b), w in sorted(weights.items())]}

    rec = run_stage(ws, "neighbours", key, check, work, log, "workspace").record
    return {(a, b): int(w) for a, b, w in rec["pairs"]}


#: neighbours each image is matched with: by GPS (spatial), by appearance (retrieval)
SPATIAL_NEIGHBOURS, RETRIEVAL_NEIGHBOURS = 20, 20  # the defaults of SfmOptions.neighbours


def shared_pairs(ws: Workspace, images: Path, names: list[str], sfm: R.SfmOptions, matcher: str,
                 positions: dict[str, np.ndarray] | None, log: Callable[[str], None]) -> Path:
    """The pairs file every variant matches, chosen from the originals:
    each image's nearest by GPS (``spatial``), its verified appearance
    neighbours (``retrieval``), or its next frames (``sequential``) and,
    with loop detection, the frames that look like it far apart in time."""
    if matcher == "spatial":
        pairs = P.spatial(positions or {}, sfm.neighbours)
    elif matcher == "sequential":
        pairs = P.sequential(names, sfm.sequential_overlap)
        if sfm.loop_detection:
            order = {n: i for i, n in enumerate(P.frame_order(names))}
            loops = [pr for pr in neighbours(ws, images, names, sfm, sfm.neighbours, log)
                     if abs(order[pr[0]] - order[pr[1]]) > sfm.sequential_overlap]
            pairs = sorted(set(pairs) | set(loops))
    else:
        pairs = sorted(neighbours(ws, images, names, sfm, sfm.neighbours, log))
    path = ws.pairs(f"{matcher}-{fingerprint(pairs)}")
    if not path.is_file():
        P.write_pairs(path, pairs)
    log(f"  {matcher} pairs: {len(pairs)}, shared by every variant")
    return path
