"""The workspace: the one owner of every path of an experiment.

    WORKSPACE/
      .lock                      held by the run in progress (one at a time)
      experiment.json            options, versions, the command line
      results.json, tables.md    what the experiment measured
      report.html
      stages.json                workspace stages (look, neighbours)
      look.db, vocab-tree.bin    low-resolution features of the originals, and a vocabulary tree trained on them
      pairs/KEY.txt              image pairs to match, chosen once per image set
      tune/, tune.json           ``tiepoint tune`` (its own workspace, its choice)
      variants/NAME/
        images/                  enhanced images (enhancement variants only)
        database.db              COLMAP database (features, matches)
        sparse/SEED/0, 1, ...    COLMAP models, largest first
        sparse-seedSEED.ply      largest model's sparse cloud
        dense/SEED/              COLMAP dense workspace (fused.ply, meshed-poisson.ply)
        geo/                     georeferenced model, DSM, orthophoto (first seed)
        stages.json              per stage: options fingerprint, wall time, outputs

A stage whose record in ``stages.json`` carries the same fingerprint, and
whose outputs still pass the stage's check, is skipped on a second run, so
an interrupted experiment resumes; a stage's record is removed before it
starts and written only after its outputs are complete and checked.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

from ..io.images import write_atomic
from ..runtime import FolderLock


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


class Ledger:
    """``stages.json`` of a folder: per stage its fingerprint and what it
    recorded.  Updates are read-modify-write under a lock, so stages of one
    variant that run at once (mapping seeds on a cluster) lose nothing."""

    def __init__(self, root: Path):
        self.root = root

    @property
    def _stages_file(self) -> Path:
        return self.root / "stages.json"

    def stages(self) -> dict[str, Any]:
        try:
            doc = json.loads(self._stages_file.read_text())
        except (FileNotFoundError, ValueError):
            return {}
        return doc if isinstance(doc, dict) else {}

    def done(self, stage: str, key: str) -> dict[str, Any] | None:
        rec = self.stages().get(stage)
        return rec if isinstance(rec, dict) and rec.get("fingerprint") == key else None

    def record(self, stage: str, key: str, **info: Any) -> dict[str, Any]:
        self.root.mkdir(parents=True, exist_ok=True)
        with FolderLock(self.root, ".stages.lock", wait=True):
            stages = self.stages()
            stages[stage] = {"fingerprint": key, **info}
            write_json(self._stages_file, stages)
        return stages[stage]

    def forget(self, *stages: str) -> None:
        if not self._stages_file.exists():
            return
        with FolderLock(self.root, ".stages.lock", wait=True):
            all_ = self.stages()
            if any(s in all_ for s in stages):
                for s in stages:
                    all_.pop(s, None)
                write_json(self._stages_file, all_)


class Variant(Ledger):
    def __init__(self, root: Path, name: str):
        super().__init__(root)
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

    def dense(self, seed: int) -> Path:
        return self.root / "dense" / str(seed)

    @property
    def geo(self) -> Path:
        return self.root / "geo"


class Workspace(Ledger):
    def __init__(self, root: str | Path):
        super().__init__(Path(root))

    def lock(self) -> FolderLock:
        """The workspace's lock: ``with ws.lock():`` around a run."""
        return FolderLock(self.root, ".lock")

    def pairs(self, key: str) -> Path:
        return self.root / "pairs" / f"{key}.txt"

    @property
    def look(self) -> Path:
        return self.root / "look.db"

    @property
    def digests(self) -> Path:
        """The SHA-256 of each image file the stages read, by its inode and times (a cache)."""
        return self.root / "digests.json"

    @property
    def vocab_tree(self) -> Path:
        return self.root / "vocab-tree.bin"

    @property
    def tune(self) -> Path:
        return self.root / "tune"

    @property
    def tune_json(self) -> Path:
        return self.root / "tune.json"

    @property
    def report(self) -> Path:
        return self.root / "report.html"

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
