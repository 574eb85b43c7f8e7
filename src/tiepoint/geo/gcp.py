"""OpenDroneMap ``gcp_list.txt``: reading, and the control/check split.

The first line is the projection: a PROJ string (``+proj=utm +zone=11
...``), ``EPSG:NNNN``, or OpenDroneMap's ``WGS84 UTM 11N``.  Each further
line is ``geo_x geo_y geo_z pixel_x pixel_y image [name]``, tab or space
separated (with tabs, image names may hold spaces); ``#`` starts a comment.
Targets without a name are grouped by their coordinates.  Coordinates stay
in the file's projection.  A line that repeats an earlier observation is
dropped with a warning; a target observed twice in one image at other
pixels is an error.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class GcpError(ValueError):
    """A bad ground control file; the message names the file and line."""


@dataclass
class Observation:
    image: str
    x: float
    y: float
    line: int


@dataclass
class Target:
    name: str
    xyz: np.ndarray
    observations: list[Observation] = field(default_factory=list)


@dataclass
class GcpFile:
    path: Path
    projection: str
    crs_wkt: str | None
    targets: dict[str, Target]
    #: one line each: what was read but not used (repeated observation lines)
    warnings: list[str] = field(default_factory=list)

    @property
    def flat_z(self) -> bool:
        """True where every target has the same Z (copr: all 0), so only XY
        accuracy means anything."""
        zs = {float(t.xyz[2]) for t in self.targets.values()}
        return len(zs) <= 1


_UTM = re.compile(r"^\s*WGS\s*-?84\s+UTM\s+(\d{1,2})\s*([NS])\s*$", re.I)


#: the most targets a ground control file may hold (a survey's has tens; a file of more is not a survey's)
MAX_TARGETS = 10_000
#: the largest coordinate a control point may have, in the file's units (the Earth in metres is 4e7 round)
MAX_COORDINATE = 1e8


def projected_crs(text: str):
    """A projected CRS in metres (a pyproj CRS) from a PROJ string,
    ``EPSG:NNNN`` or ``WGS84 UTM 11N``; ValueError for a geographic CRS
    (degrees), a geocentric one, or one in other units: a DSM in degrees,
    or a check point error in degrees, would be a wrong number."""
    import pyproj

    crs = pyproj.CRS.from_wkt(parse_projection(text, projected=False))
    if not crs.is_projected or crs.axis_info[0].unit_name not in ("metre", "meter"):
        kind = "geographic (degrees)" if crs.is_geographic else "geocentric" if crs.is_geocentric else "not in metres"
        raise ValueError(f"{text.strip()!r} is {kind}, not a projected CRS in metres: give it in the survey's UTM "
                         "zone (EPSG:326NN north, 327NN south), which Tiepoint measures in")
    return crs


def parse_projection(text: str, projected: bool = True) -> str | None:
    """The CRS of a header line as WKT (via pyproj), or None for a local
    frame the file does not name; with ``projected``, refused unless it is
    projected in metres (:func:`projected_crs`)."""
    if projected:
        return projected_crs(text).to_wkt()
    import pyproj

    t = text.strip()
    m = _UTM.match(t)
    if m:
        zone, hemi = int(m.group(1)), m.group(2).upper()
        if not 1 <= zone <= 60:
            raise ValueError(f"UTM zone {zone} is not in 1-60")
        return pyproj.CRS.from_epsg((32600 if hemi == "N" else 32700) + zone).to_wkt()
    if t.upper().startswith("EPSG:") or t.startswith("+proj") or t.startswith("+init"):
        return pyproj.CRS.from_user_input(t).to_wkt()
    raise ValueError(f"not a projection: {t!r} (expected a PROJ string, EPSG:NNNN or 'WGS84 UTM 11N')")


def parse_gcp(path: str | Path) -> GcpFile:
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise GcpError(f"{path}: cannot be read ({e})") from None
    body = [(i + 1, ln.split("#", 1)[0].rstrip("\r\n")) for i, ln in enumerate(lines)]
    body = [(n, ln) for n, ln in body if ln.strip()]
    if not body:
        raise GcpError(f"{path}: empty (expected a projection line and observations)")
    n0, head = body[0]
    try:
        crs = parse_projection(head)
    except Exception as e:
        raise GcpError(f"{path}:{n0}: {e}") from None
    targets: dict[str, Target] = {}
    unnamed: dict[tuple[float, float, float], str] = {}
    named_at: dict[tuple[float, float, float], tuple[str, int]] = {}  # a named target's coordinates: name, line
    first_key: dict[str, tuple[float, float, float]] = {}  # each target's coordinates as first written
    seen: dict[tuple[str, str], Observation] = {}  # (target, image): its first observation
    warnings: list[str] = []
    for n, ln in body[1:]:
        fields = [f.strip() for f in ln.split("\t")] if "\t" in ln else ln.split()
        fields = [f for f in fields if f != ""]
        if len(fields) not in (6, 7):
            raise GcpError(f"{path}:{n}: expected 6 or 7 fields (geo_x geo_y geo_z pixel_x pixel_y image [name]), "
                           f"got {len(fields)}")
        try:
            gx, gy, gz, px, py = (float(f) for f in fields[:5])
        except ValueError:
            raise GcpError(f"{path}:{n}: the first five fields must be numbers, got {' '.join(fields[:5])!r}") from None
        if not all(math.isfinite(v) for v in (gx, gy, gz, px, py)):
            raise GcpError(f"{path}:{n}: coordinates must be finite")
        if max(abs(gx), abs(gy), abs(gz)) > MAX_COORDINATE or max(px, py) > MAX_COORDINATE:
            raise GcpError(f"{path}:{n}: a coordinate of {max(abs(gx), abs(gy), abs(gz), px, py):.3g} is beyond "
                           f"any survey's ({MAX_COORDINATE:.0e} at most)")
        if px < 0 or py < 0:
            raise GcpError(f"{path}:{n}: pixel coordinates must not be negative ({px}, {py})")
        image = fields[5]
        key = (gx, gy, gz)
        if len(fields) == 7:
            name = fields[6]
        else:
            name = unnamed.setdefault(key, f"target{len(unnamed) + 1:02d}")
        t = targets.get(name)
        if t is None:
            if len(fields) == 7:
                other = named_at.setdefault(key, (name, n))
                if other[0] != name:
                    raise GcpError(f"{path}:{n}: target {name} has the coordinates of {other[0]} (line {other[1]}): "
                                   "one target under two names would be checked against itself")
            if len(targets) >= MAX_TARGETS:
                raise GcpError(f"{path}:{n}: more than {MAX_TARGETS:,} targets; a ground control file of a survey "
                               "holds tens")
            t = targets[name] = Target(name, np.array(key, float))
            first_key[name] = key
        elif key != first_key[name] and not np.allclose(t.xyz, key, atol=1e-6):
            raise GcpError(f"{path}:{n}: target {name} has other coordinates on an earlier line")
        first = seen.get((name, image))
        if first is not None:
            if (first.x, first.y) == (px, py):
                warnings.append(f"{path}:{n}: repeats line {first.line} ({name} in {image}); dropped")
                continue
            raise GcpError(f"{path}:{n}: target {name} is observed in {image} twice at different pixels "
                           f"(line {first.line}: {first.x:g} {first.y:g}; line {n}: {px:g} {py:g})")
        seen[(name, image)] = obs = Observation(image, px, py, n)
        t.observations.append(obs)
    if not targets:
        raise GcpError(f"{path}: no observations after the projection line")
    return GcpFile(path, head.strip(), crs, targets, warnings)


def split_targets(targets: dict[str, Target], check: list[str] | None = None, auto: str = "corners",
                  seed: int = 0) -> tuple[list[str], list[str]]:
    """``(control, check)`` names.  Explicit check names, or automatic: half
    of the targets (rounded down, leaving at least three for control) as
    check points, at the ``corners`` of the block (the farthest target in
    each quadrant around the centroid first, then the next farthest, as the
    first paper chose them) or ``spread`` evenly (control and check points
    alternate along a farthest-point order).
    Ties are broken by a seeded shuffle, so the split is reproducible."""
    names = sorted(targets)
    if len(names) < 3:
        raise ValueError(f"{len(names)} target(s) in the ground control ({', '.join(names)}): the fit of a model "
                         "needs 3 control points")
    if check is not None:
        unknown = [c for c in check if c not in targets]
        if unknown:
            raise ValueError(f"unknown check point(s): {', '.join(unknown)} (targets: {', '.join(names)})")
        return [n for n in names if n not in check], sorted(check)
    n_check = min(len(names) // 2, max(len(names) - 3, 0))
    if n_check == 0:
        return names, []
    rng = np.random.default_rng(seed)
    order = list(rng.permutation(names))
    xy = {n: targets[n].xyz[:2] for n in names}
    c = np.mean([xy[n] for n in names], axis=0)
    if auto == "corners":
        dist = {n: float(np.linalg.norm(xy[n] - c)) for n in names}
        picked: list[str] = []
        quads: dict[tuple[bool, bool], list[str]] = {}
        for n in order:
            quads.setdefault((bool(xy[n][0] >= c[0]), bool(xy[n][1] >= c[1])), []).append(n)
        for q in sorted(quads):
            best = max(quads[q], key=lambda n: dist[n])
            if len(picked) < n_check:
                picked.append(best)
        chosen = set(picked)
        for n in sorted(order, key=lambda n: -dist[n]):
            if len(picked) >= n_check:
                break
            if n not in chosen:
                picked.append(n)
                chosen.add(n)
    elif auto == "spread":
        # farthest-point order over all targets, then control and check alternate along it,
        # so that both sets cover the block evenly
        pts = np.array([xy[n] for n in order], float)
        first = max(range(len(order)), key=lambda i: float(np.linalg.norm(pts[i] - c)))
        fps, near = [first], np.linalg.norm(pts - pts[first], axis=1)
        near[first] = -1.0
        while len(fps) < len(order):  # the farthest from every one chosen (the first such in order), kept up to date
            i = int(np.argmax(near))
            fps.append(i)
            near = np.minimum(near, np.linalg.norm(pts - pts[i], axis=1))
            near[fps] = -1.0
        picked = [order[i] for i in fps[1::2][:n_check]]
    else:
        raise ValueError(f"check-auto must be 'corners' or 'spread', not {auto!r}")
    return [n for n in names if n not in picked], sorted(picked)
