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
* Local processes (``jobs``) or a Dask distributed cluster (``scheduler``)
  run the same function per file, so the outputs are identical either way.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from . import __version__
from .io.images import (DEFAULT_MAX_PIXELS, ImageError, encode_like, list_images, metadata_blocks, output_name,
                        read_image, tiff_ifd0, write_atomic)

STATE_DIR = ".tiepoint"


class BatchError(Exception):
    """A batch that cannot start (bad paths, refused destination)."""


@dataclass
class BatchResult:
    done: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed


def plan(src: Path, dst: Path) -> list[tuple[Path, Path]]:
    """Pairs ``(input, output)``.  A file maps to a file (or into a folder);
    a folder maps to a mirrored folder.  Refuses to write over an input or
    into the input folder."""
    src, dst = Path(src), Path(dst)
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such file or folder")
    if src.is_file():
        out = dst / output_name(Path(src.name)) if dst.is_dir() else dst
        if out.resolve() == src.resolve():
            raise ValueError(f"{out}: refusing to overwrite the original")
        return [(src, out)]
    s, d = src.resolve(), dst.resolve()
    if d == s or s in d.parents:
        raise ValueError(f"{dst}: refusing to write inside the input folder {src}")
    pairs = [(p, dst / output_name(p.relative_to(src))) for p in list_images(src)]
    seen: dict[Path, Path] = {}
    for p, out in pairs:
        key = Path(str(out).lower())
        if key in seen:
            raise ValueError(f"{p} and {seen[key]} would both be written as {out} (a RAW's output is its "
                             "name with .tif)")
        seen[key] = p
    return pairs


def map_images(pairs: list[tuple[Path, Path]], func: Callable[[np.ndarray], np.ndarray],
               jpeg_quality: int = 95, log=None) -> BatchResult:
    """Apply ``func`` to every image and write it like its original, in this
    process (no manifest).  A file that fails is reported on one line and the
    rest go on."""
    result = BatchResult()
    for src, dst in pairs:
        try:
            image = read_image(src)
            write_atomic(dst, _encode_checked(image, func(image.pixels), jpeg_quality))
            result.done.append(dst)
        except (ImageError, ValueError, OSError) as e:
            msg = _reason(src, e)
            result.failed.append((src, msg))
            print(f"error: {msg}", file=log or sys.stderr)
    return result


def same_names(a: Path, b: Path) -> list[tuple[Path, Path]]:
    """Pairs of files with the same relative path in folders ``a`` and ``b``
    (or the two files themselves)."""
    if a.is_file():
        return [(a, b)]
    rel = {p.relative_to(a) for p in list_images(a)}
    return [(a / r, b / r) for r in sorted(rel) if (b / r).exists()]


def _reason(src: Path, e: BaseException) -> str:
    text = str(e) or type(e).__name__
    if isinstance(e, OSError) and e.strerror:
        text = f"{e.filename or src}: {e.strerror}"
    return text if str(src) in text else f"{src}: {text}"


def _encode_checked(image, pixels: np.ndarray, quality: int) -> bytes:
    data = encode_like(image, pixels, quality)
    if metadata_blocks(data, image.output_format) != metadata_blocks(image.raw, image.format):
        raise ValueError("metadata of the output differs from the original's (refusing to write it)")
    return data


# --------------------------------------------------------------- one file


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


def process_file(task: Task, pipeline: str, quality: int, max_pixels: int) -> Outcome:
    """Enhance one file: read, run the pipeline, encode like the original,
    check, write atomically.  Runs in a worker (process or Dask)."""
    import cv2

    from .methods import resolve, run

    cv2.setNumThreads(1)
    t = time.perf_counter()
    src = Path(task.src)
    try:
        image = read_image(src, max_pixels=max_pixels)
        data = _encode_checked(image, run(image.pixels, resolve(pipeline)), quality)
        write_atomic(task.dst, data)
        if task.verify_colmap:
            b = colmap_camera(task.dst)
            a = _raw_camera(image, b) if image.format == "RAW" else colmap_camera(src)
            if a != b:
                os.unlink(task.dst)
                raise ValueError(f"COLMAP infers {b} from the output but {a} from the original")
        return Outcome(task.rel, "done", input_sha256=hashlib.sha256(image.raw).hexdigest(),
                       output_sha256=hashlib.sha256(data).hexdigest(), seconds=time.perf_counter() - t)
    except (ImageError, ValueError, OSError) as e:
        return Outcome(task.rel, "failed", _reason(src, e), seconds=time.perf_counter() - t)
    except Exception as e:  # a bug or a library error: still one line, and the batch goes on
        return Outcome(task.rel, "failed", _reason(src, RuntimeError(f"{type(e).__name__}: {e}")),
                       seconds=time.perf_counter() - t)


# --------------------------------------------------------------- manifest


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _stat(path: Path) -> list[int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


class Manifest:
    """``OUTPUT/.tiepoint/manifest.json`` (per file: options, input and
    output hashes; deterministic), a journal appended as files finish, and a
    cache of file sizes and times that makes the up-to-date check cheap."""

    def __init__(self, root: Path):
        self.dir = Path(root) / STATE_DIR
        self.entries: dict[str, dict[str, str]] = {}
        self.stats: dict[str, list] = {}
        self._load()
        self._journal = None

    @property
    def path(self) -> Path:
        return self.dir / "manifest.json"

    def _load(self) -> None:
        try:
            self.entries = json.loads(self.path.read_text())["files"]
        except (OSError, ValueError, KeyError):
            self.entries = {}
        try:
            self.stats = json.loads((self.dir / "stat-cache.json").read_text())
        except (OSError, ValueError):
            self.stats = {}
        try:
            lines = (self.dir / "journal.jsonl").read_text().splitlines()
        except OSError:
            lines = []
        for line in lines:
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # a line cut by a kill
            self.entries[rec["rel"]] = rec["entry"]
            self.stats[rec["rel"]] = rec["stat"]

    def up_to_date(self, rel: str, src: Path, dst: Path, options: str) -> bool:
        entry = self.entries.get(rel)
        if not entry or entry.get("options") != options:
            return False
        now = [_stat(src), _stat(dst)]
        if now[1] is None or now[0] is None:
            return False
        if self.stats.get(rel) == now:
            return True
        if _sha256_file(src) == entry["input_sha256"] and _sha256_file(dst) == entry["output_sha256"]:
            self.stats[rel] = now
            return True
        return False

    def record(self, rel: str, src: Path, dst: Path, options: str, outcome: Outcome) -> None:
        entry = {"options": options, "input_sha256": outcome.input_sha256, "output_sha256": outcome.output_sha256}
        stat = [_stat(src), _stat(dst)]
        self.entries[rel] = entry
        self.stats[rel] = stat
        if self._journal is None:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._journal = open(self.dir / "journal.jsonl", "a", encoding="utf-8")
        self._journal.write(json.dumps({"rel": rel, "entry": entry, "stat": stat}) + "\n")
        self._journal.flush()

    def forget(self, rel: str) -> None:
        self.entries.pop(rel, None)
        self.stats.pop(rel, None)

    def close(self) -> None:
        if self._journal is not None:
            self._journal.close()
            self._journal = None
        if not self.entries and not self.dir.exists():
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        doc = {"tiepoint": __version__, "files": {k: self.entries[k] for k in sorted(self.entries)}}
        write_atomic(self.path, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())
        write_atomic(self.dir / "stat-cache.json", json.dumps(self.stats, sort_keys=True).encode())
        try:
            (self.dir / "journal.jsonl").unlink()
        except FileNotFoundError:
            pass


def remove_stale_parts(root: Path) -> int:
    """Delete temporary files an interrupted run left (``.tiepoint-*.part``)."""
    n = 0
    if not Path(root).is_dir():
        return 0
    for dirpath, _, files in os.walk(root):
        for name in files:
            if name.startswith(".tiepoint-") and name.endswith(".part"):
                try:
                    os.unlink(os.path.join(dirpath, name))
                    n += 1
                except OSError:
                    pass
    return n


# ------------------------------------------------------------------ batch


@dataclass
class BatchSummary:
    total: int = 0
    done: int = 0
    skipped: int = 0
    failed: int = 0
    errors: list[str] = field(default_factory=list)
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


def run_batch(src: str | Path, dst: str | Path, pipeline: str, quality: int = 95, jobs: int = 0,
              scheduler: str | None = None, verify: str = "first", max_pixels: int = DEFAULT_MAX_PIXELS,
              progress: bool | None = None, log=None) -> BatchSummary:
    """Enhance a file or folder into ``dst`` (see the module docstring).

    ``pipeline`` is a canonical pipeline string; ``jobs`` local processes
    (0: one per core, 1: this process); ``scheduler`` a Dask scheduler
    address (``tcp://host:8786``) or a ``distributed.Client``; ``verify``
    says which outputs get COLMAP's camera check ("first" of each camera,
    "all", or "none"); every output's metadata is compared byte for byte.
    """
    log = log or sys.stderr
    t0 = time.perf_counter()
    src, dst = Path(src), Path(dst)
    try:
        pairs = plan(src, dst)
    except (ValueError, FileNotFoundError) as e:
        raise BatchError(str(e)) from None
    root = dst if src.is_dir() else dst.parent
    remove_stale_parts(root)
    options = json.dumps({"pipeline": pipeline, "quality": quality, "tiepoint": __version__}, sort_keys=True)
    manifest = Manifest(root)
    summary = BatchSummary(total=len(pairs), pipeline=pipeline)
    tasks: list[Task] = []
    seen_cameras: set = set()
    for s, d in pairs:
        rel = str(d.relative_to(root))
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
    bar = _progress(len(tasks), progress, log)
    try:
        for outcome in _execute(tasks, pipeline, quality, max_pixels, jobs, scheduler, summary):
            if outcome.status == "done":
                summary.done += 1
                manifest.record(outcome.rel, src if src.is_file() else src / outcome.rel, root / outcome.rel,
                                options, outcome)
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
        manifest.close()
    summary.seconds = time.perf_counter() - t0
    return summary


def _worker_context():
    """A fork server that has imported Tiepoint (workers start warm and
    share no OpenCV or Numba threads with the parent); spawn where the
    platform has no fork server."""
    import multiprocessing

    try:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["tiepoint.batch", "tiepoint.methods", "tiepoint.kernels", "cv2"])
        return ctx
    except ValueError:
        return multiprocessing.get_context("spawn")


def _warm_worker() -> None:
    """Compile (or load from the cache) the kernels before the first file."""
    from .methods import enhance

    enhance(np.zeros((8, 8, 3), np.uint8), "proposed")


def _progress(n: int, progress: bool | None, log):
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
    jobs = jobs or os.cpu_count() or 1
    jobs = min(jobs, len(tasks))
    if jobs == 1:
        summary.executor = "1 process"
        for t in tasks:
            yield process_file(t, pipeline, quality, max_pixels)
        return
    summary.executor = f"{jobs} processes"
    with ProcessPoolExecutor(max_workers=jobs, mp_context=_worker_context(),
                             initializer=_warm_worker) as pool:
        futures = [pool.submit(process_file, t, pipeline, quality, max_pixels) for t in tasks]
        for fut in as_completed(futures):
            yield fut.result()
