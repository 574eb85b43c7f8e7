"""The workspace: the one owner of every path of an experiment.

    WORKSPACE/
      experiment.json            options, versions, the command line
      results.json, tables.md    what the experiment measured
      variants/NAME/
        images/                  enhanced images (enhancement variants only)
        database.db              COLMAP database (features, matches)
        sparse/SEED/0, 1, ...    COLMAP models, largest first
        sparse-SEEDn.ply         largest model's sparse cloud
        stages.json              per stage: options fingerprint, wall time, outputs

A stage whose record in ``stages.json`` carries the same fingerprint is
skipped on a second run, so an interrupted experiment resumes.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

from ..io.images import write_atomic


def fingerprint(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def write_json(path: Path, obj: Any) -> None:
    """Strict JSON (readable by browsers): infinity as the string "inf",
    NaN as null; written atomically."""
    write_atomic(path, (json.dumps(strict_json(obj), indent=2, allow_nan=False, default=_json_default) + "\n").encode())


def strict_json(o: Any) -> Any:
    """``o`` with infinities as "inf"/"-inf" and NaN as None, for strict JSON."""
    if isinstance(o, float):
        if math.isnan(o):
            return None
        if math.isinf(o):
            return "inf" if o > 0 else "-inf"
        return o
    if isinstance(o, dict):
        return {k: strict_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [strict_json(v) for v in o]
    return o


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot write {type(o).__name__} as JSON")


class Variant:
    def __init__(self, root: Path, name: str):
        self.root = root
        self.name = name

    @property
    def images(self) -> Path:
        return self.root / "images"

    @property
    def database(self) -> Path:
        return self.root / "database.db"

    def sparse(self, seed: int) -> Path:
        return self.root / "sparse" / str(seed)

    def ply(self, seed: int) -> Path:
        return self.root / f"sparse-seed{seed}.ply"

    @property
    def _stages_file(self) -> Path:
        return self.root / "stages.json"

    def stages(self) -> dict[str, Any]:
        try:
            return json.loads(self._stages_file.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def done(self, stage: str, key: str) -> dict[str, Any] | None:
        rec = self.stages().get(stage)
        return rec if rec and rec.get("fingerprint") == key else None

    def record(self, stage: str, key: str, **info: Any) -> dict[str, Any]:
        stages = self.stages()
        stages[stage] = {"fingerprint": key, **info}
        self.root.mkdir(parents=True, exist_ok=True)
        write_json(self._stages_file, stages)
        return stages[stage]

    def forget(self, *stages: str) -> None:
        all_ = self.stages()
        for s in stages:
            all_.pop(s, None)
        if self._stages_file.exists():
            write_json(self._stages_file, all_)


class Workspace:
    def __init__(self, root: str | Path):
        self.root = Path(root)

    def variant(self, name: str) -> Variant:
        if not name or "/" in name or name.startswith("."):
            raise ValueError(f"bad variant name {name!r}")
        return Variant(self.root / "variants" / name, name)

    @property
    def experiment(self) -> Path:
        return self.root / "experiment.json"

    @property
    def results(self) -> Path:
        return self.root / "results.json"

    @property
    def tables(self) -> Path:
        return self.root / "tables.md"
