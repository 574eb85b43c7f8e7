"""``results.json`` as the report takes it: untrusted input, checked up
front.  Every key the report reads has its type checked (numbers finite and
within bounds, "inf" only where the writer puts it), so a malformed file
gets one line naming the file and what is wrong, never a traceback; and
every path the report follows from the file must lie inside a folder it
names (:func:`inside`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

from ..experiment.results import finite

#: No measure of an experiment comes near this; a bigger number is a crafted or broken file.
LIMIT = 1e15
KINDS = ("original", "enhanced", "control", "sweep", "reference")


class ReportError(ValueError):
    """A results.json the report cannot take; the message is one line: the
    file, where in it, and what is wrong."""


class _Bad(Exception):
    def __init__(self, where: str, what: str):
        super().__init__(where, what)
        self.where, self.what = where, what


Check = Callable[[Any, str], None]


def _got(v: Any) -> str:
    if isinstance(v, dict):
        return "an object"
    if isinstance(v, list):
        return "a list"
    text = ascii(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _at(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _key(k: str) -> str:
    """A key as an error message may print it: plain, or escaped and cut short."""
    text = k if k.isascii() and k.isprintable() and "." not in k else ascii(k)
    return text if len(text) <= 40 else text[:37] + "..."


def _num(v: Any, where: str) -> None:
    if not finite(v):
        raise _Bad(where, f"expected a finite number, got {_got(v)}")
    if abs(v) > LIMIT:
        raise _Bad(where, f"number out of range: {_got(v)}")


def _count(v: Any, where: str) -> None:
    _num(v, where)
    if v < 0:
        raise _Bad(where, f"expected a count (0 or more), got {_got(v)}")


def _qnum(v: Any, where: str) -> None:
    """A quality mean: a number, null (NaN) or "inf"/"-inf" as strict JSON writes an infinite PSNR."""
    if v is not None and v not in ("inf", "-inf"):
        _num(v, where)


def _str(v: Any, where: str) -> None:
    if not isinstance(v, str):
        raise _Bad(where, f"expected a string, got {_got(v)}")


def _bool(v: Any, where: str) -> None:
    if not isinstance(v, bool):
        raise _Bad(where, f"expected true or false, got {_got(v)}")


def _any(v: Any, where: str) -> None:
    pass


def _opt(check: Check) -> Check:
    def f(v: Any, where: str) -> None:
        if v is not None:
            check(v, where)
    return f


def _one_of(*values: str) -> Check:
    def f(v: Any, where: str) -> None:
        if v not in values:
            raise _Bad(where, f"expected one of {', '.join(values)}, got {_got(v)}")
    return f


def _list(item: Check) -> Check:
    def f(v: Any, where: str) -> None:
        if not isinstance(v, list):
            raise _Bad(where, f"expected a list, got {_got(v)}")
        for i, x in enumerate(v):
            item(x, f"{where}[{i}]")
    return f


def _map(item: Check) -> Check:
    def f(v: Any, where: str) -> None:
        if not isinstance(v, dict):
            raise _Bad(where, f"expected an object, got {_got(v)}")
        for k, x in v.items():
            item(x, _at(where, _key(k)))
    return f


def _obj(required: dict[str, Check], optional: dict[str, Check] | None = None) -> Check:
    def f(v: Any, where: str) -> None:
        if not isinstance(v, dict):
            raise _Bad(where, f"expected an object, got {_got(v)}")
        for k, check in required.items():
            if k not in v:
                raise _Bad(where, f"missing key {k!r}")
            check(v[k], _at(where, k))
        for k, check in (optional or {}).items():
            if k in v:
                check(v[k], _at(where, k))
    return f


_POINT = _obj({"name": _str, "x": _num, "y": _num, "e_xy": _num, "e_z": _num})
_FIT = _obj({"rmse_xy": _opt(_num), "rmse_z": _opt(_num), "control_rmse_xy": _opt(_num),
             "control_rmse_z": _opt(_num)},
            {"dsm_resolution_cm": _opt(_num), "check": _list(_POINT), "control": _list(_POINT), "warning": _str,
             "untriangulated": _list(_obj({"name": _str, "reason": _str})), "rejected_control": _list(_str),
             "dsm": _opt(_str), "orthophoto": _opt(_str)})


def _accuracy(v: Any, where: str) -> None:
    if isinstance(v, dict) and "error" in v:
        _str(v["error"], f"{where}.error")
    else:
        _FIT(v, where)


_VARIANT = _obj(
    {"name": _str, "kind": _one_of(*KINDS), "peak_threshold": _num, "colmap_seconds": _num,
     "images": _count, "keypoints": _count, "matches": _count, "models": _count, "registered": _count,
     "points3D": _count, "observations": _count, "track_length": _opt(_num), "reprojection_error": _opt(_num),
     "unregistered": _list(_str),
     "paths": _obj({"images": _str, "models": _list(_str)}, {"dense_cloud": _opt(_str)})},
    {"pipeline": _opt(_str), "spread": _map(_opt(_num)), "repeats": _list(_any),
     "keypoints_per_image": _map(_count),
     "quality": _obj({}, {"original": _map(_qnum), "enhanced": _map(_qnum), "psnr": _qnum, "ambe": _qnum,
                          "cef": _qnum}),
     "pose": _opt(_obj({k: _opt(_num) for k in ("position_median", "position_median_pct",
                                                  "rotation_median_deg")})),
     "accuracy": _opt(_accuracy),
     "georeference": _opt(_obj({}, {"method": _str, "crs": _opt(_str), "gps_rmse": _opt(_num),
                                    "gps_images": _opt(_count), "gps_inliers": _opt(_count), "dsm": _opt(_str),
                                    "orthophoto": _opt(_str), "dsm_resolution_cm": _opt(_num),
                                    "gps_residuals": _opt(_list(_obj({"name": _str, "x": _num, "y": _num,
                                                                      "e_xy": _num}, {"gps": _list(_num)})))})),
     "dense_points": _opt(_count), "mesh_vertices": _opt(_count),
     "mesh_faces": _opt(_count), "dense_seconds": _opt(_num)})
_DOC = _obj(
    {"tiepoint": _str, "images": _str, "options": _map(_any), "versions": _obj({"pycolmap": _str}),
     "variants": _list(_VARIANT),
     "timing": _obj({k: _num for k in ("wall_seconds", "busy_seconds", "colmap_seconds", "enhance_seconds",
                                       "other_seconds")})},
    {"command": _opt(_str), "control": _opt(_str),
     "gcp": _opt(_obj({"file": _str, "targets": _count, "control": _list(_str), "check": _list(_str),
                       "split": _str, "z_meaningful": _bool})),
     "tune": _opt(_obj({"choice": _obj({"name": _str, "pipeline": _str, "peak_threshold": _num}),
                        # version 7 ranks by tracks behind the joined images; earlier ones by keypoints
                        # behind registration (null where the candidate's sample was not mapped)
                        "ranking": _list(_obj({"name": _str, "pipeline": _str, "peak_threshold": _num},
                                              {"keypoints": _count, "score": _opt(_num), "passes": _opt(_bool),
                                               "connected": _count, "tracks": _count, "tracks3": _count,
                                               "registered": _opt(_count),
                                               "points3D": _opt(_count), "observations": _opt(_count),
                                               "mapped": _bool})),
                        "sample": _obj({"how": _str, "images": _list(_str), "patches": _list(_list(_str)),
                                        "pairs": _count, "of": _count}, {"image_size": _count, "window": _num}),
                        "seconds": _num}, {"options": _obj({}, {"top": _count})})),
     "tune_check": _opt(_obj({"choice": _str, "best": _str, "full_order": _list(_str)},
                             {"spearman": _opt(_num), "choice_full_rank": _count}))})


def _whole(doc: dict[str, Any]) -> None:
    """What holds across keys: unique names, one original, a control that is a variant."""
    names = [v["name"] for v in doc["variants"]]
    if len(set(names)) != len(names):
        raise _Bad("variants", "two variants share a name")
    if [v["kind"] for v in doc["variants"]].count("original") != 1:
        raise _Bad("variants", "expected exactly one variant of kind 'original'")
    if doc.get("control") is not None and doc["control"] not in names:
        raise _Bad("control", f"names no variant: {_got(doc['control'])}")


def _constant(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number")


def load_results(path: str | Path) -> dict[str, Any]:
    """``results.json`` read and checked, or a :class:`ReportError`."""
    path = Path(path)
    try:
        doc = json.loads(path.read_bytes(), parse_constant=_constant)
    except OSError as e:
        raise ReportError(f"{path}: cannot be read ({e.strerror or e})") from None
    except RecursionError:
        raise ReportError(f"{path}: not valid results (nested too deeply)") from None
    except ValueError as e:  # not JSON, not UTF-8, NaN or Infinity, an integer too long to read
        raise ReportError(f"{path}: not valid JSON ({str(e).splitlines()[0]})") from None
    try:
        if not isinstance(doc, dict):
            raise _Bad("the document", f"expected an object, got {_got(doc)}")
        _DOC(doc, "")
        _whole(doc)
    except _Bad as e:
        raise ReportError(f"{path}: {e.where}: {e.what}" if e.where else f"{path}: {e.what}") from None
    return doc


def inside(path: Any, root: str | Path) -> Path | None:
    """``path`` resolved (symbolic links followed) when it lies inside
    ``root`` (resolved too), else None."""
    if not isinstance(path, str) or not path or "\x00" in path or not str(root):
        return None
    p, r = Path(path).resolve(), Path(root).resolve()
    return p if p.is_relative_to(r) else None
