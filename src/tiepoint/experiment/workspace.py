"""The workspace: the one owner of every path of an experiment.

    WORKSPACE/
      .lock                      held by the run in progress (one at a time)
      .tiepoint-workspace        the mark of a folder Tiepoint made its workspace
      experiment.json            options, versions, the command line
      results.json, tables.md    what the experiment measured
      report.html
      stages.json                workspace stages (look, neighbours)
      digests.json               SHA-256 of each image file read, by its inode and times (a cache)
      look.db, vocab-tree.bin    low-resolution features of the originals, and a vocabulary tree trained on them
      pairs/KEY.txt              image pairs to match, chosen once per image set
      features/                  OpenCV's detections and the reads of tune's sample images, by content (caches)
      tune/, tune.json           ``tiepoint tune`` (its own workspace, its choice)
      variants/NAME/             one variant (:mod:`tiepoint.sfm.workspace`)

A stage whose record in ``stages.json`` carries the same fingerprint, and
whose outputs still pass the stage's check, is skipped on a second run, so
an interrupted experiment resumes (:mod:`tiepoint.sfm.ledger`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..io.files import write_atomic
from ..runtime import FolderLock
from ..sfm.ledger import Ledger
from ..sfm.workspace import Variant, own_folder


#: what Tiepoint writes at the top of a workspace (the files a folder of someone else's must not hold)
WORKSPACE_NAMES = ("experiment.json", "results.json", "tables.md", "report.html", "stages.json", "digests.json",
                   "look.db", "vocab-tree.bin", "tune.json", "variants", "pairs", "tune", "features")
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
    def features(self) -> Path:
        """OpenCV's detections and the reads of ``tune``'s sample images, by
        content (caches); refused where it is a symbolic link."""
        return own_folder(self.root / "features")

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
