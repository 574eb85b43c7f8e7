"""Folder runs that photogrammetry software can trust.

* Every image of an input file or folder maps to an output (sub-folders
  mirrored); the input folder and the originals are never written.
* Each output is encoded like its original (format, depth, size, stored
  pixel layout, metadata segments byte for byte), checked, and written
  atomically (temporary name, then rename).
* A manifest in ``OUTPUT/.tiepoint/`` records, per file, the input's hash,
  the options and the output's hash; a second run skips outputs that are up
  to date (decided from file sizes and modification times, falling back to
  the hashes), so an interrupted batch resumes and gives the same bytes.
* A failed file gets one line naming it and the reason; the batch goes on.
  Files in the input tree that are not read (other image formats, videos,
  links to folders) get one line each too.  Names are printed with control
  characters escaped.
* One run at a time writes into an output folder (a lock in
  ``OUTPUT/.tiepoint/``, which names its holder), and the workers die with
  the run, ``kill -9`` included, so no run deletes or races another's files.
* Every output path is resolved before anything is written: one that a
  symbolic link leads into the input tree or onto an input is refused.
* A file already at an output's name is replaced only where the manifest
  proves Tiepoint wrote it (its content is one Tiepoint recorded there);
  any other file in the way (someone's photo, a text file, a link) refuses
  the batch before any work, in one line naming it, unless ``overwrite``.
  Each output is written whole under a temporary name, recorded in the
  journal, then renamed, so a kill at any moment leaves nothing unproven.
* Local processes (``jobs``) or a Dask distributed cluster (``scheduler``)
  run the same function per file, so the outputs are identical either way.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from concurrent.futures import as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from . import __version__
from .io.files import NOT_A_FILE, HashCache, open_regular, remove_stale_parts, write_atomic, write_part
from .io.images import (DEFAULT_MAX_PIXELS, FORMAT_SUFFIXES, ImageError, encode_like, list_images, metadata_blocks,
                        output_name, read_image, scan_images, tiff_ifd0)
from .methods.registry import Range
from .options import option
from .runtime import FolderInUse, FolderLock, pool_size, process_pool, scheduler_address
from .text import printable

if TYPE_CHECKING:
    from .degrade import DegradationCall

STATE_DIR = ".tiepoint"


class BatchError(Exception):
    """A batch that cannot start (bad options or paths, refused or busy
    destination) or cannot record what it did; one line."""

    exit_status = 2  # the command line's: it cannot run as given


def plan(src: Path, dst: Path, not_read: list[str] | None = None,
         only: list[str] | None = None) -> list[tuple[Path, Path]]:
    """Pairs ``(input, output)``.  A file maps to a file (or into a folder);
    a folder maps to a mirrored folder (``only`` these relative names, if
    given), and what in it is not read is appended to ``not_read`` (one line
    each).  Refuses to write over an input or into the input folder, also
    through symbolic links, and an output file named for another format than
    the one written."""
    src, dst = Path(src), Path(dst)
    if not src.exists():
        raise FileNotFoundError(f"{printable(src)}: no such file or folder")
    if not src.is_file() and not src.is_dir():  # a named pipe or a device: never opened
        raise ValueError(f"{printable(src)}: {NOT_A_FILE}")
    if src.is_file():
        out = dst / output_name(Path(src.name)) if dst.is_dir() else dst
        _check_suffix(src, out)
        pairs = [(src, out)]
        root = out.parent
    else:
        s, d = src.resolve(), dst.resolve()
        if d == s or s in d.parents:
            raise ValueError(f"{printable(dst)}: refusing to write inside the input folder {printable(src)}")
        images, skipped = scan_images(src)
        if only is not None:
            keep = set(only)
            images, skipped = [p for p in images if str(p.relative_to(src)) in keep], []
        if not_read is not None:
            not_read.extend(f"{printable(p)}: {why}" for p, why in skipped)
        pairs = [(p, dst / output_name(p.relative_to(src))) for p in images]
        seen: dict[Path, Path] = {}
        for p, out in pairs:
            key = Path(str(out).lower())
            if key in seen:
                raise ValueError(f"{printable(p)} and {printable(seen[key])} would both be written as "
                                 f"{printable(out)} (a RAW's output is its name with .tif)")
            seen[key] = p
        root = dst
    _refuse_links_into_inputs(src, pairs, root / STATE_DIR)
    return pairs


def _check_suffix(src: Path, out: Path) -> None:
    """An output file must be named for the format it is written in, the
    input's (a camera RAW's is TIFF): Tiepoint does not convert formats."""
    kind = {s: f for f, suffixes in FORMAT_SUFFIXES.items() for s in suffixes}.get(output_name(src).suffix.lower())
    if kind is not None and out.suffix.lower() not in FORMAT_SUFFIXES[kind]:
        raise ValueError(f"{printable(out)}: the output is written as {kind}, like {printable(src.name)}: name it "
                         f"{' or '.join(FORMAT_SUFFIXES[kind])} (Tiepoint does not convert formats), or give an "
                         "existing folder")


def _refuse_links_into_inputs(src: Path, pairs: list[tuple[Path, Path]], state: Path) -> None:
    """Resolve every output path (symbolic links of existing parents, and an
    output that is itself a link) and refuse one that lands on an input or
    inside the input folder."""
    folders: dict[Path, Path] = {}

    def real(path: Path) -> Path:
        parent = folders.get(path.parent)
        if parent is None:
            parent = folders[path.parent] = path.parent.resolve()
        return (parent / path.name).resolve() if os.path.islink(path) else parent / path.name

    top = src.resolve()
    inputs = {real(p): p for p, _ in pairs}
    for out in [o for _, o in pairs] + [state]:
        o = real(out)
        via = f" (through a symbolic link it is {printable(o)})" if o != Path(os.path.abspath(out)) else ""
        if o in inputs:
            raise ValueError(f"{printable(out)}: refusing to overwrite the original {printable(inputs[o])}{via}")
        if src.is_dir() and (o == top or top in o.parents):
            raise ValueError(f"{printable(out)}: refusing to write inside the input folder {printable(src)}{via}")


def same_names(a: Path, b: Path) -> list[tuple[Path, Path]]:
    """Pairs of files with the same relative path in folders ``a`` and ``b``
    (or the two files themselves)."""
    if a.is_file():
        return [(a, b)]
    rel = {p.relative_to(a) for p in list_images(a)}
    return [(a / r, b / r) for r in sorted(rel) if (b / r).exists()]


def _reason(src: Path, e: BaseException) -> str:
    """One printable line that names the file and says why."""
    text = str(e) or type(e).__name__
    if isinstance(e, OSError) and e.strerror:
        text = f"{e.filename or src}: {e.strerror}"
    text = printable(text)
    name = printable(src)
    return text if name in text else f"{name}: {text}"


def _encode_checked(image, pixels: np.ndarray, quality: int) -> bytes:
    data = encode_like(image, pixels, quality)
    if (metadata_blocks(data, image.output_format) != metadata_blocks(image.raw, image.format)
            or not data.endswith(image.trailer)):
        raise ValueError("metadata of the output differs from the original's (refusing to write it)")
    return data


# --------------------------------------------------------------- one file


@dataclass
class BatchOptions:
    """How a folder run goes (the keywords of :func:`run_batch` a user sets)."""

    quality: int = option(95, "JPEG quality, 1-100", valid=Range(1, 100))
    jobs: int = option(0, "local processes, 0: one per core", valid=Range(0), short="-j")
    scheduler: str | None = option(None, "run on a Dask distributed cluster (tcp://host:8786); needs a shared file "
                                   "system", parse=scheduler_address, metavar="ADDRESS")
    verify: str = option("first", "which outputs get COLMAP's camera check (what COLMAP infers must equal the "
                         "original's): the first of each camera, all, or none; metadata segments are compared byte "
                         "for byte on every output", choices=("first", "all", "none"))
    max_pixels: int = option(DEFAULT_MAX_PIXELS, "refuse larger images", valid=Range(1))
    progress: bool | None = option(None, "progress bar (default: only on a terminal)", kind=bool)
    overwrite: bool = option(False, "replace files in the output folder that Tiepoint did not write (without it "
                             "such a file is never replaced: the run is refused, naming it)")


@dataclass
class Task:
    rel: str
    src: str
    dst: str
    verify_colmap: bool = False


@dataclass
class Outcome:
    rel: str
    status: str  # done | failed
    message: str = ""
    input_sha256: str = ""
    output_sha256: str = ""
    seconds: float = 0.0
    part: str = ""  # the output, written whole under a temporary name for the run to record and rename


def colmap_camera(path: str | Path) -> dict[str, Any]:
    """What COLMAP infers from a file: its EXIF camera key, focal length in
    pixels (a prior when found) and GPS."""
    import pycolmap

    bm = pycolmap.Bitmap.read(str(path), False)
    if bm is None:
        raise ImageError(f"{path}: COLMAP cannot read it")
    return {"camera": bm.exif_camera_model(), "focal_length": bm.exif_focal_length(),
            "gps": (bm.exif_latitude(), bm.exif_longitude(), bm.exif_altitude()),
            "size": (bm.width, bm.height)}


def _raw_camera(image, seen: dict[str, Any]) -> dict[str, Any]:
    """What COLMAP should infer from the TIFF developed from a camera RAW
    (COLMAP cannot read the RAW itself): the RAW's make and model in the
    camera key, its focal length as a prior when its EXIF has one, and the
    developed size; the GPS is what the output carries, already checked
    byte for byte against the RAW's by the metadata check."""
    exif = tiff_ifd0(image.raw)
    sub = exif.get_ifd(0x8769)
    want = dict(seen)
    h, w = image.pixels.shape[:2]
    want["size"] = (w, h)
    make, model = str(exif.get(271, "")).strip(), str(exif.get(272, "")).strip()
    if make or model:
        want["camera"] = seen["camera"] if seen["camera"].startswith(f"{make}-{model}") else f"{make}-{model}-..."
    if (0x920A in sub or 0xA405 in sub) and seen["focal_length"] is None:
        want["focal_length"] = "a prior from the RAW's EXIF focal length"
    return want


def transform(pipeline: "str | DegradationCall", pixels: np.ndarray, name: str) -> np.ndarray:
    """What a batch does to one image: a canonical pipeline string, run
    (:func:`tiepoint.methods.run`), or a degradation
    (:class:`tiepoint.degrade.DegradationCall`), seeded from the file's ``name``."""
    from .methods import resolve, run

    if isinstance(pipeline, str):
        return run(pixels, resolve(pipeline))
    return pipeline(pixels, name=name)


def describe(pipeline: "str | DegradationCall") -> Any:
    """What a batch does, as its manifest records it (the options its outputs depend on)."""
    if isinstance(pipeline, str):
        return pipeline
    return {"degrade": pipeline.degradation.name, "values": pipeline.values, "seed": pipeline.seed}


def process_file(task: Task, pipeline: "str | DegradationCall", quality: int, max_pixels: int) -> Outcome:
    """Enhance one file: read, run the pipeline, encode like the original,
    check, and write it whole beside its output under a temporary name
    (``part``), which the run records and renames (:func:`_commit`).  Runs
    in a worker (process or Dask)."""
    import cv2

    cv2.setNumThreads(1)
    t = time.perf_counter()
    src = Path(task.src)
    part = None
    try:
        image = read_image(src, max_pixels=max_pixels)
        data = _encode_checked(image, transform(pipeline, image.pixels, src.name), quality)
        part = write_part(task.dst, data)
        if task.verify_colmap:
            b = colmap_camera(part)
            a = _raw_camera(image, b) if image.format == "RAW" else colmap_camera(src)
            if a != b:
                raise ValueError(f"COLMAP infers {b} from the output but {a} from the original")
        return Outcome(task.rel, "done", input_sha256=hashlib.sha256(image.raw).hexdigest(),
                       output_sha256=hashlib.sha256(data).hexdigest(), seconds=time.perf_counter() - t,
                       part=str(part))
    except (ImageError, ValueError, OSError) as e:
        _drop(part)
        return Outcome(task.rel, "failed", _reason(src, e), seconds=time.perf_counter() - t)
    except Exception as e:  # a bug or a library error: still one line, and the batch goes on
        _drop(part)
        return Outcome(task.rel, "failed", _reason(src, RuntimeError(f"{type(e).__name__}: {e}")),
                       seconds=time.perf_counter() - t)


def _drop(part: Path | str | None) -> None:
    if part:
        try:
            os.unlink(part)
        except OSError:
            pass


# --------------------------------------------------------------- manifest


def _state_text(path: Path) -> str:
    """A state file's text; OSError for anything but a regular file (a
    device or a pipe put in its place would never end)."""
    fd = open_regular(path)
    with os.fdopen(fd, "rb") as f:
        return f.read().decode("utf-8", "replace")


class Manifest:
    """``OUTPUT/.tiepoint/manifest.json`` (per file: options, input and
    output hashes, and every content Tiepoint wrote there; deterministic), a
    journal appended as files finish, and the digests of the inputs and
    outputs by their identity (:class:`~tiepoint.io.files.HashCache`, in
    ``stat-cache.json``), which makes the up-to-date check cheap.  Nothing is
    written when nothing changed (a folder of up-to-date outputs may be
    read-only)."""

    def __init__(self, root: Path):
        self.dir = Path(root) / STATE_DIR
        self.entries: dict[str, dict[str, str]] = {}
        #: per output, the content (SHA-256) of every file Tiepoint wrote there and may find there still: the
        #: proof that a file in the way is its own (:meth:`owns`), kept when an entry is forgotten
        self.written: dict[str, set[str]] = {}
        self.hashes = HashCache(self.dir / "stat-cache.json")
        self._changed = False
        self._load()
        self._journal = None

    @property
    def path(self) -> Path:
        return self.dir / "manifest.json"

    def _load(self) -> None:
        try:
            doc = json.loads(_state_text(self.path))
            self.entries = doc["files"]
            written = doc.get("written") or {}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            self.entries, written = {}, {}
        try:
            self.written = {rel: {x for x in shas if isinstance(x, str)} for rel, shas in written.items()
                            if isinstance(shas, list)}
        except (AttributeError, TypeError):
            self.written = {}
        for rel, entry in self.entries.items():  # a manifest of an earlier version: its entries are the proof
            if isinstance(entry, dict) and isinstance(entry.get("output_sha256"), str):
                self.written.setdefault(rel, set()).add(entry["output_sha256"])
        try:
            lines = _state_text(self.dir / "journal.jsonl").splitlines()
        except (OSError, ValueError):
            lines = []
        for line in lines:
            try:
                rec = json.loads(line)
                rel = rec["rel"]
                if "pending" in rec:  # about to be renamed into place: it may be there
                    self.written.setdefault(rel, set()).add(str(rec["pending"]))
                else:
                    self.entries[rel] = rec["entry"]
                    self.written.setdefault(rel, set()).add(str(rec["entry"]["output_sha256"]))
            except (ValueError, KeyError, TypeError):
                continue  # a line cut by a kill, or not ours
            self._changed = True  # folded into the manifest on close

    def _digest(self, path: Path) -> str | None:
        try:
            return self.hashes.digest(path)[1]
        except OSError:
            return None

    def up_to_date(self, rel: str, src: Path, dst: Path, options: str) -> bool:
        entry = self.entries.get(rel)
        if not isinstance(entry, dict) or entry.get("options") != options or os.path.islink(dst):
            return False
        return self._digest(dst) == entry.get("output_sha256") and self._digest(src) == entry.get("input_sha256")

    def owns(self, rel: str, dst: Path) -> bool:
        """Whether the file at ``dst`` (output ``rel``) is one Tiepoint wrote
        there: a regular file, not a link, whose content is one recorded in
        :attr:`written`."""
        known = self.written.get(rel)
        if not known or os.path.islink(dst) or not dst.is_file():
            return False
        return self._digest(dst) in known

    def pending(self, rel: str, output_sha256: str) -> None:
        """Say in the journal, before an output is renamed into place, that
        this content may be found there (the proof of :meth:`owns` for a
        run killed between the rename and :meth:`record`)."""
        self.written.setdefault(rel, set()).add(output_sha256)
        self._changed = True
        self._append({"rel": rel, "pending": output_sha256})

    def record(self, rel: str, src: Path, dst: Path, options: str, outcome: Outcome) -> None:
        """Remember a finished file, and append it to the journal (which a
        killed run resumes from; a journal that cannot be written, a full
        disk say, is given up: the manifest written on close still holds
        the file)."""
        entry = {"options": options, "input_sha256": outcome.input_sha256, "output_sha256": outcome.output_sha256}
        for path, digest in ((src, outcome.input_sha256), (dst, outcome.output_sha256)):
            try:
                self.hashes.learn(path, os.stat(path), digest)
            except OSError:
                pass
        self.entries[rel] = entry
        self.written[rel] = {outcome.output_sha256}
        self._changed = True
        self._append({"rel": rel, "entry": entry})

    def _append(self, rec: dict[str, Any]) -> None:
        if self._journal is False:
            return
        try:
            if self._journal is None:
                self.dir.mkdir(parents=True, exist_ok=True)
                self._journal = open(self.dir / "journal.jsonl", "a", encoding="utf-8")
            self._journal.write(json.dumps(rec) + "\n")
            self._journal.flush()
        except OSError:
            self._close_journal()
            self._journal = False

    def forget(self, rel: str) -> None:
        self._changed |= self.entries.pop(rel, None) is not None

    def _close_journal(self) -> None:
        if self._journal:
            try:
                self._journal.close()
            except OSError:  # the buffered rest of a journal on a full disk
                pass
        self._journal = None

    def close(self) -> None:
        """Write the manifest (atomically) if anything changed, and drop the
        journal; save the digests learnt (where they cannot be saved, the
        next run reads the files again).  OSError if the manifest cannot be
        written."""
        self._close_journal()
        if self._changed:
            self.dir.mkdir(parents=True, exist_ok=True)
            doc = {"tiepoint": __version__, "files": {k: self.entries[k] for k in sorted(self.entries)},
                   "written": {k: sorted(self.written[k]) for k in sorted(self.written) if self.written[k]}}
            write_atomic(self.path, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())
            self._changed = False
            try:
                (self.dir / "journal.jsonl").unlink()
            except FileNotFoundError:
                pass
        self.hashes.save()


# ------------------------------------------------------------------ batch


@dataclass
class BatchSummary:
    total: int = 0
    done: int = 0
    skipped: int = 0  # up to date
    failed: int = 0
    not_read: int = 0  # other formats, videos, links to folders
    errors: list[str] = field(default_factory=list)
    not_read_files: list[str] = field(default_factory=list)
    seconds: float = 0.0
    check_seconds: float = 0.0
    pipeline: str = ""
    executor: str = ""

    @property
    def images_per_second(self) -> float:
        return self.done / self.seconds if self.seconds > 0 else 0.0

    def todict(self) -> dict[str, Any]:
        d = asdict(self)
        d["images_per_second"] = self.images_per_second
        return d


def _camera_key(path: Path) -> tuple:
    """Files that COLMAP would group into one camera: make, model, size."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            return (exif.get(0x010F), exif.get(0x0110), im.size)
    except Exception:
        return (None, None, None)


def preflight(src: str | Path, dst: str | Path, overwrite: bool = False) -> None:
    """What :func:`run_batch` refuses before any work (an output inside the
    input, over an original, through a link into the inputs, or in place
    of a file Tiepoint did not write), checked before the work that comes
    first (``tune --write``: before the tune); :class:`BatchError`."""
    src, dst = Path(src), Path(dst)
    try:
        pairs = plan(src, dst)
    except (ValueError, FileNotFoundError) as e:
        raise BatchError(str(e)) from None
    if overwrite:
        return
    root = dst if src.is_dir() else pairs[0][1].parent
    manifest = Manifest(root)
    refuse_foreign([d for _, d in pairs if os.path.lexists(d) and not manifest.owns(str(d.relative_to(root)), d)],
                   manifest.path)


def run_batch(src: str | Path, dst: str | Path, pipeline: "str | DegradationCall", quality: int = 95, jobs: int = 0,
              scheduler: str | None = None, verify: str = "first", max_pixels: int = DEFAULT_MAX_PIXELS,
              progress: bool | None = None, log=None, only: list[str] | None = None, overwrite: bool = False,
              inside: Path | None = None) -> BatchSummary:
    """Enhance a file or folder into ``dst`` (see the module docstring);
    of a folder, ``only`` these relative names where given.  ``overwrite``
    replaces files in the way that Tiepoint did not write; ``inside`` is the
    folder of the run this batch is part of (an experiment's workspace,
    whose lock that run holds: :class:`~tiepoint.runtime.FolderLock`).

    ``pipeline`` is a canonical pipeline string, or a degradation
    (``tiepoint degrade``: :func:`transform`); ``jobs`` local processes
    (0: one per core, 1: this process); ``scheduler`` a Dask scheduler
    address (``tcp://host:8786``) or a ``distributed.Client``; ``verify``
    says which outputs get COLMAP's camera check ("first" of each camera,
    "all", or "none"); every output's metadata is compared byte for byte.
    """
    log = log or sys.stderr
    t0 = time.perf_counter()
    if not 1 <= quality <= 100:
        raise BatchError(f"JPEG quality must be 1 to 100, not {quality}")
    if jobs < 0:
        raise BatchError(f"jobs must be 0 (one per core) or more, not {jobs}")
    if max_pixels < 1:
        raise BatchError(f"the pixel limit must be 1 or more, not {max_pixels}")
    src, dst = Path(src), Path(dst)
    not_read: list[str] = []
    try:
        pairs = plan(src, dst, not_read, only)
    except (ValueError, FileNotFoundError) as e:
        raise BatchError(str(e)) from None
    root = dst if src.is_dir() else pairs[0][1].parent
    summary = BatchSummary(total=len(pairs), pipeline=json.dumps(describe(pipeline)) if not isinstance(pipeline, str)
                           else pipeline, not_read=len(not_read), not_read_files=not_read)
    lock = _lock(root, inside)
    for line in not_read:
        print(f"skipped: {line}", file=log)
    try:
        if lock is not None:
            remove_stale_parts(root)
        _run(root, pairs, pipeline, quality, jobs, scheduler, verify, max_pixels, progress, log, summary, overwrite)
    finally:
        if lock is not None:
            lock.release()
    summary.seconds = time.perf_counter() - t0
    return summary


def _lock(root: Path, inside: Path | None = None) -> FolderLock | None:
    """The output folder's lock, or None where the lock file cannot be made
    (a folder this process cannot write, where no output can be written
    either)."""
    try:
        return FolderLock(root, f"{STATE_DIR}/lock", inside=inside).acquire()
    except FolderInUse as e:
        raise BatchError(printable(e)) from None
    except OSError:
        return None


def _in_the_way(manifest: "Manifest", root: Path, pairs, options: str) -> list[Path]:
    """The outputs whose name holds a file (or a link, a folder) Tiepoint
    did not write (:meth:`Manifest.owns`), checked before any work."""
    return [d for s, d in pairs if os.path.lexists(d) and not manifest.up_to_date(str(d.relative_to(root)), s, d,
                                                                                  options)
            and not manifest.owns(str(d.relative_to(root)), d)]


def refuse_foreign(found: list[Path], where: Path, option: str = "--overwrite") -> None:
    """One line naming the first file Tiepoint did not write that an output
    would replace, and how many more."""
    if found:
        more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
        raise BatchError(f"{printable(found[0])}: a file Tiepoint did not write (it is not in "
                         f"{printable(where)}){more}; refusing to replace it: move it away, choose another "
                         f"output folder, or pass {option}")


def _run(root: Path, pairs, pipeline, quality, jobs, scheduler, verify, max_pixels, progress, log,
         summary: BatchSummary, overwrite: bool = False) -> None:
    t0 = time.perf_counter()
    options = json.dumps({"pipeline": describe(pipeline), "quality": quality, "tiepoint": __version__},
                         sort_keys=True)
    manifest = Manifest(root)
    if not overwrite:
        refuse_foreign(_in_the_way(manifest, root, pairs, options), manifest.path)
    tasks: list[Task] = []
    seen_cameras: set = set()
    sources: dict[str, Path] = {}
    for s, d in pairs:
        rel = str(d.relative_to(root))
        sources[rel] = s
        if manifest.up_to_date(rel, s, d, options):
            summary.skipped += 1
            continue
        check = verify == "all"
        if verify == "first":
            key = _camera_key(s)
            check = key not in seen_cameras
            seen_cameras.add(key)
        tasks.append(Task(rel, str(s), str(d), check))
    summary.check_seconds = time.perf_counter() - t0
    if tasks:
        _refuse_unwritable(root)
    bar = progress_bar(len(tasks), progress, log)
    try:
        for outcome in _execute(tasks, pipeline, quality, max_pixels, jobs, scheduler, summary):
            if outcome.status == "done":
                outcome = _commit(manifest, outcome, sources[outcome.rel], root / outcome.rel, options)
            if outcome.status == "done":
                summary.done += 1
            else:
                summary.failed += 1
                summary.errors.append(outcome.message)
                manifest.forget(outcome.rel)
                if bar is not None:
                    bar.write(f"error: {outcome.message}", file=log)
                else:
                    print(f"error: {outcome.message}", file=log)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        unsaved = _close(manifest)
    if unsaved:
        raise BatchError(unsaved)


def _refuse_unwritable(root: Path) -> None:
    """One line for an output folder that cannot be written into (read-only,
    no permission), before any work: not one failure per file.  Called
    only where there is something to write (up-to-date outputs in a
    read-only folder are fine); a sub-folder in the way fails its own files."""
    import tempfile

    try:
        root.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".tiepoint-probe-", suffix=".part", dir=root)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise BatchError(f"{printable(root)}: cannot write there ({e.strerror or e}); nothing was written") from None


def _commit(manifest: Manifest, outcome: Outcome, src: Path, dst: Path, options: str) -> Outcome:
    """Put a finished output in place: said in the journal first
    (:meth:`Manifest.pending`), renamed, then recorded; a rename that fails
    (the name became a folder, the disk went away) fails the file."""
    manifest.pending(outcome.rel, outcome.output_sha256)
    try:
        os.replace(outcome.part, dst)
    except OSError as e:
        _drop(outcome.part)
        return Outcome(outcome.rel, "failed", _reason(dst, e), seconds=outcome.seconds)
    manifest.record(outcome.rel, src, dst, options, outcome)
    return outcome


def _close(manifest: Manifest) -> str | None:
    """Write the manifest; the reason in one line if it cannot be written."""
    try:
        manifest.close()
    except OSError as e:
        return (f"{printable(e.filename or manifest.path)}: {e.strerror or e}: the outputs written are whole, but "
                "the record of them could not be saved, so nothing proves they are Tiepoint's: make room and run "
                "again with --overwrite")
    return None


def _warm_worker() -> None:
    """Compile (or load from the cache) the kernels before the first file."""
    from .methods import enhance

    enhance(np.zeros((8, 8, 3), np.uint8), "proposed")


def progress_bar(n: int, progress: bool | None, log):
    if progress is None:
        progress = hasattr(log, "isatty") and log.isatty()
    if not progress or n == 0:
        return None
    from tqdm import tqdm

    return tqdm(total=n, file=log, unit="img", dynamic_ncols=True)


def _execute(tasks: list[Task], pipeline: str, quality: int, max_pixels: int, jobs: int,
             scheduler, summary: BatchSummary) -> Iterable[Outcome]:
    if not tasks:
        summary.executor = "none"
        return
    if scheduler is not None:
        try:
            from distributed import Client, as_completed as dask_completed
        except ImportError:
            raise BatchError("--scheduler needs Dask: pip install 'tiepoint[dask]'") from None
        client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
        summary.executor = f"dask {client.scheduler.address}"
        try:
            futures = [client.submit(process_file, t, pipeline, quality, max_pixels, pure=False, key=f"tp-{i}-{t.rel}")
                       for i, t in enumerate(tasks)]
            for fut in dask_completed(futures):
                yield fut.result()
        finally:
            if client is not scheduler:
                client.close()
        return
    jobs = pool_size(jobs, len(tasks))
    if jobs == 1:
        summary.executor = "1 process"
        for t in tasks:
            yield process_file(t, pipeline, quality, max_pixels)
        return
    summary.executor = f"{jobs} processes"
    # a fork server that has imported Tiepoint: workers start warm and share no OpenCV or Numba threads
    with process_pool(jobs, initializer=_warm_worker, context="forkserver",
                      preload=("tiepoint.batch", "tiepoint.methods", "tiepoint.kernels", "cv2")) as pool:
        futures = [pool.submit(process_file, t, pipeline, quality, max_pixels) for t in tasks]
        for fut in as_completed(futures):
            yield fut.result()


def unpaired(a: Path, b: Path) -> list[tuple[Path, Path]]:
    """Images in either folder with no file of the same relative name in
    the other: ``(image, the other folder)``."""
    return ([(p, b) for p in list_images(a) if not (b / p.relative_to(a)).exists()]
            + [(p, a) for p in list_images(b) if not (a / p.relative_to(b)).exists()])


class MetricsError(ValueError):
    """Inputs ``tiepoint metrics`` cannot pair (a missing file, a file and a folder); one line."""


def measure_files(a: Path, b: Path | None = None, edges: bool = True) -> tuple[list[tuple[str, dict]], list[str], int]:
    """``tiepoint metrics``: the metrics of an image or of every image of a
    folder (:func:`tiepoint.metrics.metrics`), against ``b`` (an enhanced
    image, or a folder paired by relative name) where given.  Returns the
    results by name, one line per problem (a file that cannot be read, an
    image without a partner) and how many images had no partner."""
    from .metrics import metrics

    for path in (a, b):
        if path is not None and not path.exists():
            raise MetricsError(f"{path}: no such file or folder")
    if b is not None and a.is_dir() != b.is_dir():
        raise MetricsError(f"{a}, {b}: give two images or two folders")
    lonely = unpaired(a, b) if b is not None and a.is_dir() else []
    problems = [f"{path}: no image of the same name in {other}" for path, other in lonely]
    pairs = (same_names(a, b) if b else [(p, None) for p in list_images(a)]) if a.is_dir() else [(a, b)]
    results = []
    for pa, pb in pairs:
        try:
            m = metrics(read_image(pa).pixels, read_image(pb).pixels if pb is not None else None, edges=edges)
        except (ImageError, ValueError) as e:
            problems.append(str(e))
            continue
        results.append((str(pa.relative_to(a)) if a.is_dir() else pa.name, m))
    return results, problems, len(lonely)
