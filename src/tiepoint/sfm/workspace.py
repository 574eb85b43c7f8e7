"""Where a variant's files lie (the experiment's workspace holds one folder
per variant, :class:`tiepoint.experiment.workspace.Workspace`):

    variants/NAME/
      images/                  enhanced images (enhancement variants only)
      database.db              COLMAP database (features, matches)
      sparse/SEED/0, 1, ...    COLMAP models, largest first
      sparse-seedSEED.ply      largest model's sparse cloud
      dense/SEED/              COLMAP dense workspace (fused.ply, meshed-poisson.ply)
      geo/                     georeferenced model, DSM, orthophoto (first seed)
      stages.json              per stage: options fingerprint, wall time, outputs (:mod:`tiepoint.sfm.ledger`)

A folder Tiepoint makes there is never a symbolic link (:func:`own_folder`).
"""

from __future__ import annotations

import os
from pathlib import Path

from .ledger import Ledger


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
