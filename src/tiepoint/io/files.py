"""File plumbing in one place: reading only regular files, atomic
writes, strict JSON records and fingerprints, and one cache of file
digests.

* A file is read through :func:`open_regular`, which opens without
  blocking and checks the descriptor, so a named pipe or a device put in a
  file's place can neither hang nor fill a run.
* Every write goes to a temporary name in the destination folder
  (``.tiepoint-*.part``) and is renamed into place (:func:`write_atomic`),
  or is handed back to the caller to rename once it has recorded it
  (:func:`write_part`); a folder is swapped whole (:func:`replace_folder`).
  An interrupted run leaves no half file, and the next holder of the
  folder's lock removes the parts (:func:`remove_stale_parts`).
* Records are strict JSON (:func:`write_json`: infinity as "inf", NaN as
  null), and a stage's options are known by the :func:`fingerprint` of
  their JSON.
* :class:`HashCache` knows each file's SHA-256 by its identity (device,
  inode, size and both times, :func:`file_identity`), kept in a JSON file
  that many processes share, so a file is read again only where it
  changed.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Any

from ..runtime import FolderLock

NOT_A_FILE = "not a regular file (a folder, a named pipe, a device or a socket): never read"


class TooLarge(OSError):
    """A file larger than the limit it is read with (its size is the argument)."""


def open_regular(path: str | os.PathLike) -> int:
    """A descriptor of ``path`` for reading, or OSError where it is not a
    regular file.  Opened without blocking, so a named pipe put in a file's
    place cannot hang the open, and checked on the descriptor itself, so a
    swap after any earlier check does not matter."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise OSError(0, NOT_A_FILE)
    return fd


def file_identity(st: os.stat_result) -> list[int]:
    """What says a file is the one seen before: its device and inode, size,
    and both times (the change time cannot be set back, so a file replaced
    by another of the same size and modification time is not the same)."""
    return [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]


def sha256_open(f, size: int) -> str:
    """SHA-256 of the first ``size`` bytes of the open file ``f`` (fewer
    where it ends first), read in blocks of 1 MiB."""
    h, left = hashlib.sha256(), size
    while left > 0 and (block := f.read(min(left, 1 << 20))):
        h.update(block)
        left -= len(block)
    return h.hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    """SHA-256 of a regular file as large as it is when opened (OSError for
    anything but a regular file: see :func:`open_regular`)."""
    fd = open_regular(path)
    with os.fdopen(fd, "rb") as f:
        return sha256_open(f, os.fstat(fd).st_size)


def read_file(path: str | os.PathLike, limit: int) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes: OSError for
    anything else, and for a file that holds more than its size said when
    it was opened (one being written, or a /proc file, which says 0)."""
    fd = open_regular(path)
    with os.fdopen(fd, "rb") as f:
        size = os.fstat(fd).st_size
        if size > limit:
            raise TooLarge(size)
        raw = f.read(size + 1)
    if len(raw) > size:
        raise OSError(0, f"holds more than the {size} bytes its size says (still being written?)")
    return raw


#: a stage that fails with less than this free on its disk failed for room (the disk is full)
FULL = 64 << 20


def free_bytes(path: str | os.PathLike) -> int:
    """Bytes free for this process on the disk that holds ``path`` (or the
    nearest folder above it that exists)."""
    p = Path(path).absolute()
    while not p.exists() and p.parent != p:
        p = p.parent
    return shutil.disk_usage(p).free


def room_problem(path: str | os.PathLike, need: int = FULL) -> str | None:
    """"the disk is full ..." where less than ``need`` bytes are free under
    ``path``, else None."""
    try:
        free = free_bytes(path)
    except OSError:
        return None
    if free >= need:
        return None
    return f"the disk is full ({free / 2**20:.0f} MB free in {Path(path).absolute()}); make room and run again"


def writable_folder(path: str | os.PathLike, label: str) -> None:
    """Refuse, before any work, a folder that cannot be made or written
    into (a file, /proc, a read-only disk, no permission): ValueError
    naming ``label`` (the option that gave it) and the reason."""
    path = base = Path(path)
    while not base.exists() and base.parent != base:
        base = base.parent
    if not base.is_dir():
        raise ValueError(f"{label} {path}: {base} is not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".tiepoint-probe-", dir=base))
    except OSError as e:
        raise ValueError(f"{label} {path}: cannot write in {base} ({e.strerror or e})") from None


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _umask()


def remove_stale_parts(root: str | os.PathLike) -> int:
    """Delete the temporary files (``.tiepoint-*.part``) of :func:`write_atomic`
    that an interrupted run left under ``root``.  Only for the holder of the
    folder's lock: another run's are in flight."""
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


def replace_folder(part: str | os.PathLike, final: str | os.PathLike) -> None:
    """Put the complete folder ``part`` in the place of ``final`` (a folder,
    a file, a link or nothing), the folder's own ``write_atomic``: the old
    one is moved aside first (into ``.tiepoint-old-*`` beside it) and
    removed last, so an interruption leaves the old one or the new one in
    place, or, between the two renames, the old one aside."""
    final = Path(final)
    aside = None
    if final.exists() or final.is_symlink():
        aside = Path(tempfile.mkdtemp(prefix=".tiepoint-old-", dir=final.parent))
        final.rename(aside / final.name)
    Path(part).rename(final)
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)


def write_part(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` whole to a temporary file beside ``path``
    (``.tiepoint-*.part``, flushed to disk) and return its path, for the
    caller to rename onto ``path`` once it has recorded it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tiepoint-", suffix=".part", dir=path.parent)
    try:
        if hasattr(os, "fchmod"):  # mkstemp's 0600 would hide outputs from other users and tools
            os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        _discard(tmp)
        raise
    return Path(tmp)


def _discard(tmp: str | os.PathLike) -> None:
    """A temporary file removed after a failed write (gone already: fine)."""
    try:
        os.unlink(tmp)
    except OSError:
        pass


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder
    and a rename: readers see the old file or the whole new one, never part."""
    tmp = write_part(path, data)
    try:
        os.replace(tmp, path)
    except BaseException:
        _discard(tmp)
        raise


def save_arrays(path: str | os.PathLike, **arrays: Any) -> None:
    """NumPy arrays in one ``.npz`` file, written atomically, with a SHA-256
    of their bytes that :func:`load_arrays` checks."""
    import io

    import numpy as np

    buf = io.BytesIO()
    np.savez(buf, **arrays, sha256=np.array(_arrays_digest(arrays)))
    write_atomic(path, buf.getvalue())


def load_arrays(path: str | os.PathLike, names: tuple[str, ...], limit: int = 1 << 30) -> dict[str, Any] | None:
    """The arrays ``names`` of a file :func:`save_arrays` wrote, or None where
    it is missing, not a regular file (a pipe is never opened for
    reading), larger than ``limit`` bytes, not such a file (truncated,
    damaged, a bare ``.npy``, pickled objects) or where its bytes no longer
    match their digest: a cache file that cannot be used is a cache miss,
    never an error.  The digest is of damage, not of intent: it is in the
    file, and the workspace is trusted."""
    import io

    import numpy as np

    try:
        raw = read_file(path, limit)
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            every = {n: z[n] for n in z.files if n != "sha256"}
            said = str(z["sha256"])
        if said != _arrays_digest(every):
            return None
        return {n: every[n] for n in names}
    except Exception:  # whatever a missing or damaged file raises (OSError, BadZipFile, KeyError, TokenError ...)
        return None


def _arrays_digest(arrays: dict[str, Any]) -> str:
    import numpy as np

    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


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




class HashCache:
    """The SHA-256 of files, known by their identity (:func:`file_identity`)
    and kept in the JSON file ``path`` (None: in this process only), which
    several processes may share: each saves what it learnt, merged under a
    lock, so a file is read again only where its inode, size or times
    changed.  A cache that is missing, damaged or not ours is empty: it
    saves reading, it never decides a result."""

    VERSION = 1
    _MEMO: dict[tuple[int, ...], str] = {}  # digests this process computed or read, by identity

    def __init__(self, path: Path | None = None):
        self.path = Path(path) if path is not None else None
        self._known: dict[str, list] | None = None
        self._new: dict[str, list] = {}

    def _load(self) -> dict[str, list]:
        if self.path is None:
            return {}
        try:
            fd = open_regular(self.path)  # never a pipe or a device in the cache's place
            with os.fdopen(fd, "rb") as f:
                doc = json.loads(f.read())
            files = doc["files"] if doc.get("version") == self.VERSION else {}
            return {k: v for k, v in files.items()
                    if isinstance(v, list) and len(v) == 6 and all(type(x) is int for x in v[:5])
                    and isinstance(v[5], str)}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return {}

    def known(self, path: Path, st: os.stat_result) -> str | None:
        """The digest of the file ``path`` whose status is ``st``, where it
        is known (this process, or the cache file), else None."""
        memo = file_identity(st)
        digest = self._MEMO.get(tuple(memo))
        if digest is None:
            if self._known is None:
                self._known = self._load()
            rec = self._known.get(str(Path(path).absolute()))
            if rec is not None and rec[:-1] == memo:
                digest = rec[-1]
                self._MEMO[tuple(memo)] = digest
        return digest

    def learn(self, path: Path, st: os.stat_result, digest: str) -> None:
        """Remember ``digest`` for the file ``path`` as ``st`` describes it."""
        memo = file_identity(st)
        self._MEMO[tuple(memo)] = digest
        where = str(Path(path).absolute())
        if self._known is None:
            self._known = self._load()
        if self._known.get(where) != memo + [digest]:
            self._new[where] = self._known[where] = memo + [digest]

    def digest(self, path: Path, limit: int | None = None) -> tuple[int, str]:
        """The size and SHA-256 of the regular file ``path`` (opened without
        blocking, exactly its size read); :class:`TooLarge` where it holds
        more than ``limit`` bytes and is not known, OSError where it is not a
        regular file."""
        fd = open_regular(path)
        with os.fdopen(fd, "rb") as f:
            st = os.fstat(fd)
            digest = self.known(path, st)
            if digest is None:
                if limit is not None and st.st_size > limit:
                    raise TooLarge(st.st_size)
                digest = sha256_open(f, st.st_size)
                self.learn(path, st, digest)
        return st.st_size, digest

    def save(self) -> None:
        """Write what this process learnt into the cache file, merged with
        what others wrote there; a file that cannot be written costs time
        on the next run, nothing else."""
        if self.path is None or not self._new:
            return
        try:
            with FolderLock(self.path.parent, f".{self.path.name}.lock", wait=True):
                files = self._load()
                files.update(self._new)
                write_json(self.path, {"version": self.VERSION, "files": files})
            self._new = {}
        except OSError:
            pass
