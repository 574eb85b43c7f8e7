"""Which image pairs to match, chosen once per image set.

The pairs come from the original images (their names, the GPS their EXIF
carries, their appearance), so every variant of an experiment matches the
same pairs and differs only in its features.  Four ways, as COLMAP's
matchers, but as lists a variant can share:

* ``exhaustive``: every pair (small sets).
* ``sequential``: each frame with its next ``overlap`` frames by frame
  number (video), plus retrieval neighbours for loop closure where an
  appearance index is given.
* ``spatial``: each image with its ``neighbours`` nearest by GPS position
  (within ``max_distance``), as COLMAP's spatial matcher (positions in
  metres, :mod:`tiepoint.geo.gps`).
* ``retrieval`` (:func:`appearance_pairs`): each image with the neighbours a
  vocabulary tree (Nister and Stewenius 2006) proposes and COLMAP verifies
  on cheap low-resolution features.  COLMAP's vocabulary-tree matcher
  needs a tree trained elsewhere and downloaded; this one is trained on the
  images themselves, offline, in seconds.

Pairs are written in COLMAP's match-list format (``name1 name2`` per line)
for :func:`pycolmap.match_image_pairs`.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pycolmap

from ..io.files import write_atomic

Pair = tuple[str, str]

_FRAME = re.compile(r"(\d+)(?=\.[^.]+$)")


def _pair(a: str, b: str) -> Pair:
    return (a, b) if a < b else (b, a)


def exhaustive(names: list[str]) -> list[Pair]:
    names = sorted(names)
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


def frame_order(names: list[str]) -> list[str]:
    """Names in frame order (by the number before the suffix, then name)."""
    def key(n: str):
        m = _FRAME.search(n)
        return (int(m.group(1)) if m else math.inf, n)
    return sorted(names, key=key)


def sequential(names: list[str], overlap: int = 10) -> list[Pair]:
    order = frame_order(names)
    return sorted({_pair(a, order[j]) for i, a in enumerate(order)
                   for j in range(i + 1, min(i + 1 + overlap, len(order)))})


def spatial(positions: dict[str, np.ndarray], neighbours: int = 10, max_distance: float = math.inf) -> list[Pair]:
    """Each image with its nearest ``neighbours`` by horizontal distance
    (metres), within ``max_distance``; symmetric.  The candidates come from
    a k-d tree (scipy's ``cKDTree``, as OpenSfM finds its GPS neighbours),
    in n log n rather than the n x n distances (800 MB at 10,000 images);
    equal distances go by name, as a stable sort of every distance would
    order them, so the pairs are the same whatever the tree's order."""
    from scipy.spatial import cKDTree

    names = sorted(positions)
    if len(names) < 2:
        return []
    xy = np.array([positions[n][:2] for n in names], float)
    tree = cKDTree(xy)
    out = set()
    k = min(len(names), neighbours + 1)
    for i, n in enumerate(names):
        ask = min(len(names), k + 8)
        while True:  # enough candidates that every one tied with the last neighbour is among them
            _, found = tree.query(xy[i], k=ask)
            found = np.atleast_1d(found)
            d = np.linalg.norm(xy[found] - xy[i], axis=1)
            others = [(float(dj), int(j)) for dj, j in zip(d, found) if j != i and j < len(names)]
            others.sort()
            if ask >= len(names) or len(others) <= neighbours or others[neighbours][0] > others[neighbours - 1][0]:
                break
            ask = min(len(names), ask * 2)
        for dj, j in others[:neighbours]:
            if dj <= max_distance:
                out.add(_pair(n, names[j]))
    return sorted(out)


#: the fewest descriptors a vocabulary tree is trained on (its coarsest has 64 words)
MIN_DESCRIPTORS = 64


def appearance_pairs(database: Path, tree: Path, count: int = 10, seed: int = 0,
                     max_train: int = 200_000) -> dict[Pair, int]:
    """Each image's verified neighbours in a COLMAP database of (cheap)
    features, with their inlier counts: candidate pairs from a vocabulary
    tree (Nister and Stewenius 2006) trained on the database's own
    descriptors with COLMAP's ``VisualIndex`` and written to ``tree``, then
    matched and verified by COLMAP's vocabulary-tree matcher (``count``
    retrieved images each).  The database's matches are replaced."""
    pycolmap.set_random_seed(seed)
    db = pycolmap.Database.open(database)
    try:
        images = db.read_all_images()
        train = np.concatenate([db.read_descriptors(im.image_id).to_float().data for im in images], axis=0)
        db.clear_matches()
        db.clear_two_view_geometries()
    finally:
        db.close()
    if len(train) < MIN_DESCRIPTORS:
        raise ValueError(f"{len(images)} images hold {len(train)} features in all at low resolution, too few to "
                         f"tell which look alike (at least {MIN_DESCRIPTORS}): are they blank, or tiny?")
    if len(train) > max_train:
        train = train[np.sort(np.random.default_rng(seed).choice(len(train), max_train, replace=False))]
    # about 50 descriptors a word, 2^6 to 2^14 words: a small set gets coarse words, not empty ones
    words = int(2 ** min(14, max(6, round(math.log2(max(len(train) / 50, 64))))))
    index = pycolmap.VisualIndex.create(128, 64)
    bo = pycolmap.VisualIndex.BuildOptions()
    bo.num_visual_words, bo.num_iterations, bo.num_rounds, bo.num_threads = words, 20, 1, 1
    index.build(bo, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, train))
    Path(tree).parent.mkdir(parents=True, exist_ok=True)
    index.write(str(tree))
    po = pycolmap.VocabTreePairingOptions()
    po.vocab_tree_path, po.num_images, po.num_threads = str(tree), count + 1, 1
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = 1
    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.random_seed = seed
    pycolmap.match_vocabtree(database, matching_options=mo, pairing_options=po, verification_options=vo,
                             device=pycolmap.Device.cpu)
    return verified_pairs(database)


def ranked_neighbours(weights: dict[Pair, int], name: str, count: int) -> list[tuple[str, int]]:
    """Up to ``count`` neighbours of ``name`` in weighted pairs, heaviest first."""
    out = [(b if a == name else a, w) for (a, b), w in weights.items() if name in (a, b)]
    return sorted(out, key=lambda x: (-x[1], x[0]))[:count]


def verified_pairs(database: Path, min_inliers: int = 15) -> dict[Pair, int]:
    """The image pairs of a database with a verified two-view geometry of at
    least ``min_inliers`` inliers (COLMAP's default minimum), with their
    inlier counts."""
    db = pycolmap.Database.open(database)
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        ids, geoms = db.read_two_view_geometries()
    finally:
        db.close()
    out = {}
    for pid, g in zip(ids, geoms):
        n = int(g.inlier_matches.shape[0])
        if n >= min_inliers:
            a, b = pycolmap.pair_id_to_image_pair(pid)
            out[_pair(names[a], names[b])] = n
    return out


def recall(pairs: list[Pair], reference: dict[Pair, int]) -> dict[str, float]:
    """How many of the ``reference`` verified pairs (say, of exhaustive
    matching) ``pairs`` contains, by count and weighted by inliers."""
    have = set(pairs)
    hit = [w for pr, w in reference.items() if pr in have]
    return {"pairs": len(pairs), "reference_pairs": len(reference),
            "recall": len(hit) / max(len(reference), 1),
            "inlier_recall": sum(hit) / max(sum(reference.values()), 1)}


def write_pairs(path: Path, pairs: list[Pair]) -> None:
    write_atomic(path, "".join(f"{a} {b}\n" for a, b in pairs).encode())


def read_pairs(path: Path) -> list[Pair]:
    out = []
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) == 2:
            out.append(_pair(parts[0], parts[1]))
    return out
