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
import os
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


def own_folder(path: Path) -> Path:
    """``path``, a folder Tiepoint makes in its workspace, refused where it
    is a symbolic link: Tiepoint never writes through a link it did not make
    (a variant's images folder pointed at someone's photos would have them
    replaced)."""
    if path.is_symlink():
        raise ValueError(f"{path}: a symbolic link (to {os.readlink(path)}) where Tiepoint keeps a folder of its "
                         "own; remove the link (Tiepoint never writes through one in its workspace)")
    return path


class Variant(Ledger):
    def __init__(self, root: Path, name: str):
        super().__init__(root)
        self.name = name

    @property
    def images(self) -> Path:
        return own_folder(self.root / "images")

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


#: what Tiepoint writes at the top of a workspace (the files a folder of someone else's must not hold)
WORKSPACE_NAMES = ("experiment.json", "results.json", "tables.md", "report.html", "stages.json", "digests.json",
                   "look.db", "vocab-tree.bin", "tune.json", "variants", "pairs", "tune")
#: the mark of a folder Tiepoint made its workspace
WORKSPACE_MARK = ".tiepoint-workspace"


class Workspace(Ledger):
    def __init__(self, root: str | Path):
        super().__init__(Path(root))

    def claim(self) -> None:
        """Make the folder this workspace, or refuse it: a folder that holds
        any of :data:`WORKSPACE_NAMES` must be Tiepoint's (its mark, or a
        record of an earlier version that reads as Tiepoint's), or its files
        would be replaced.  Held under the workspace's lock."""
        mark = self.root / WORKSPACE_MARK
        if mark.is_file() and not mark.is_symlink():
            return
        parent = Workspace(self.root.parent)
        if self.root.name == "tune" and ((parent.root / WORKSPACE_MARK).is_file() or parent.tune_json.is_file()):
            raise ValueError(f"{self.root}: the sample workspace of tiepoint tune in {parent.root}; choose another "
                             "folder")
        found = [n for n in WORKSPACE_NAMES if os.path.lexists(self.root / n)]
        if found and not self._earlier():
            raise ValueError(f"{self.root}: not a Tiepoint workspace, and it holds {found[0]}, which Tiepoint "
                             "did not write and would replace; choose a new or empty folder")
        write_atomic(mark, b'{"tiepoint workspace": 1}\n')

    def _earlier(self) -> bool:
        """Whether the folder holds a record that only Tiepoint writes (a
        workspace of a version from before :data:`WORKSPACE_MARK`)."""
        for name, keys in (("experiment.json", ("images", "options", "versions")),
                           ("results.json", ("tiepoint", "variants", "timing")), ("tune.json", ("tiepoint", "version")),
                           ("stages.json", ())):
            try:
                path = self.root / name
                if path.is_symlink():
                    continue
                doc = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            if not isinstance(doc, dict):
                continue
            if keys and all(k in doc for k in keys):
                return True
            if not keys and doc and all(isinstance(v, dict) and "fingerprint" in v for v in doc.values()):
                return True
        return False

    def lock(self) -> FolderLock:
        """The workspace's lock: ``with ws.lock():`` around a run."""
        return FolderLock(self.root, ".lock")

    def pairs(self, key: str) -> Path:
        return own_folder(self.root / "pairs") / f"{key}.txt"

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
        return own_folder(self.root / "tune")

    @property
    def tune_json(self) -> Path:
        return self.root / "tune.json"

    @property
    def report(self) -> Path:
        return self.root / "report.html"

    def variant(self, name: str) -> Variant:
        if not name or "/" in name or name.startswith("."):
            raise ValueError(f"bad variant name {name!r}")
        return Variant(own_folder(own_folder(self.root / "variants") / name), name)

    @property
    def experiment(self) -> Path:
        return self.root / "experiment.json"

    @property
    def results(self) -> Path:
        return self.root / "results.json"

    @property
    def tables(self) -> Path:
        return self.root / "tables.md"
