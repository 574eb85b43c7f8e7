"""The ledger: a folder's ``stages.json``, and the one shape of every stage.

A stage computes its fingerprint from the options it depends on and the
stage before it; it is skipped where the ledger holds that fingerprint
*and* its outputs still pass the stage's check; otherwise its record is
forgotten, it runs, its outputs are checked and then recorded
(:func:`run_stage`).  A stage killed part way is therefore never recorded
as done, and a rerun redoes exactly what is not really finished.  Each
returns a :class:`StageRun`: its record and the seconds spent now (0 when
skipped), so a resumed run can say what it really did.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ..io.files import HashCache, TooLarge, room_problem, write_json
from ..io.images import DEFAULT_MAX_PIXELS, max_bytes
from ..runtime import FolderLock
from ..text import printable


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
        except (FileNotFoundError, ValueError, RecursionError):  # absent, not JSON, or nested past reason
            return {}
        return doc if isinstance(doc, dict) else {}

    def done(self, stage: str, key: str) -> dict[str, Any] | None:
        """The record of ``stage`` where it holds fingerprint ``key`` and a
        time that is a number (a record edited by hand into another shape
        is not one: the stage is done again)."""
        rec = self.stages().get(stage)
        if not isinstance(rec, dict) or rec.get("fingerprint") != key:
            return None
        return rec if is_time(rec.get("seconds", 0.0)) else None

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


def is_time(v: Any) -> bool:
    """Whether a recorded ``seconds`` is a time: a finite number, not
    negative (a record edited by hand may hold anything)."""
    return type(v) in (int, float) and math.isfinite(v) and v >= 0


def recorded_seconds(rec: Any) -> float:
    """A stage record's ``seconds`` (0 where it holds none that is a time)."""
    v = rec.get("seconds", 0.0) if isinstance(rec, dict) else None
    return float(v) if is_time(v) else 0.0


class StageError(Exception):
    """A stage that cannot run or whose outputs fail their check."""


@dataclass
class StageRun:
    name: str
    record: dict[str, Any]
    ran: float = 0.0  # seconds spent in this run (0.0: skipped, up to date)

    @property
    def seconds(self) -> float:
        """What the stage cost when it was done (this run or an earlier one;
        0 where the record holds no time)."""
        return recorded_seconds(self.record)


def run_stage(ledger: Ledger, name: str, key: str, check: Callable[[dict], str | None],
              work: Callable[[], dict[str, Any]], log: Callable[[str], None], who: str) -> StageRun:
    """The one shape of every stage: skip, or forget, run, check, record."""
    rec = ledger.done(name, key)
    if rec is not None:
        problem = check(rec)
        if problem is None:
            return StageRun(name, rec, 0.0)
        log(f"  {who}: {name} was recorded as done, but {problem}: doing it again")
    ledger.forget(name)
    t = time.perf_counter()
    info = work()
    dt = time.perf_counter() - t
    info.setdefault("seconds", dt)
    problem = check(info)
    if problem is not None:
        full = room_problem(ledger.root)
        raise StageError(f"{who}: {name} failed: {full} (finished stages are kept)" if full
                         else f"{who}: {name} finished, but {problem}")
    return StageRun(name, ledger.record(name, key, **info), dt)


def listing(folder: Path, names: list[str], cache: Path | None = None) -> list[tuple[str, int, str]]:
    """Names, sizes and SHA-256 digests of the images ``names`` of a
    folder: what the stages that read them depend on.  By content, not by
    modification time: a survey copied in again (new times, the same bytes)
    is still up to date, and a file replaced by another of the same size
    and time is not.  A file is read again only where its inode, size or
    times changed since it was read (in this process, or by any process of
    the workspace whose ``cache`` file, the workspace's ``digests.json``,
    is given: :class:`~tiepoint.io.files.HashCache`).  Each file is opened
    without blocking and checked to be a regular file no larger than any
    image of the pixel limit, and exactly its size is read, so no pipe,
    device or huge file can stall a stage."""
    hashes = HashCache(cache)
    out = []
    try:
        for n in names:
            p = folder / n
            try:
                size, digest = hashes.digest(p, max_bytes(DEFAULT_MAX_PIXELS))
            except TooLarge as e:
                raise StageError(f"{printable(p)}: {e.args[0]} bytes, more than an image of at most "
                                 f"{DEFAULT_MAX_PIXELS} pixels can take") from None
            except OSError as e:
                raise StageError(f"{printable(p)}: {e.strerror or e}") from None
            out.append((n, size, digest))
    finally:
        hashes.save()
    return out
