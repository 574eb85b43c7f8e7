"""Process plumbing that keeps outputs safe: one run at a time per output
folder, and worker processes that end with the run that started them.

* :class:`FolderLock` takes an exclusive ``flock`` on a file in the folder.
  The kernel drops it when the holder exits, ``kill -9`` included, so a lock
  is never stale; a second run is refused with one line that names the
  holder (process id, command, start time).  A run's lock also sees the
  runs of the folders around it: one into ``out/sub`` while another writes
  into ``out`` (or the other way round) is refused too, since the outer
  run's files may land in the inner folder.
* :func:`die_with_parent` makes a worker process receive SIGKILL when the
  process that started it dies (Linux ``PR_SET_PDEATHSIG``), so a killed run
  leaves no workers behind writing into a folder a new run owns.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import stat
import sys
import threading
import time
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no advisory locks, the folder is not guarded
    fcntl = None  # type: ignore[assignment]


#: what a command says when Ctrl-C stops it (exit status 130): what it wrote is whole, and a rerun resumes
INTERRUPTED = "interrupted; what was finished is kept: run the same command again to resume"


class FolderInUse(Exception):
    """Another run holds the folder; the message says which one."""


_HELD: dict[str, list] = {}  # a run's lock files this process holds: [times taken, descriptor]
#: the lock files of runs (relative to their folder): an experiment workspace's, a batch's, a georeference output's
RUN_LOCKS = (".lock", ".tiepoint/lock", ".tiepoint.lock")
#: the most folder entries looked through for the locks of runs inside a run's folder
NESTED_SCAN_LIMIT = 200_000
_SECTIONS: dict[str, threading.Lock] = {}  # one thread at a time in a short section, per lock file
_GUARD = threading.Lock()


class FolderLock:
    """``with FolderLock(folder, lock_file):`` an exclusive lock on
    ``folder / lock_file`` for this process, or :class:`FolderInUse`.

    A run's lock is re-entrant within the process (``compare --auto`` runs
    ``tune`` inside its own run), and refused while a run holds a lock of
    :data:`RUN_LOCKS` in a folder above this one or below it
    (:meth:`_family`); ``inside`` names the folder of the run this one is
    part of (a worker's batch inside an experiment), whose lock and those
    above it are its own run's.  With ``wait`` it is a short critical
    section instead (a ledger update): it blocks until the holder lets go,
    and is exclusive between threads too."""

    def __init__(self, folder: str | os.PathLike, name: str = ".tiepoint.lock", wait: bool = False,
                 inside: str | os.PathLike | None = None):
        self.folder = Path(folder)
        self.path = self.folder / name
        self.wait = wait
        self.inside = Path(inside) if inside is not None else None
        self._key: str | None = None
        self._fd: int | None = None

    def holder(self) -> dict:
        """What the holder wrote into the lock file (empty if unreadable)."""
        try:
            doc = json.loads(self.path.read_text())
            return doc if isinstance(doc, dict) else {}
        except (OSError, ValueError):
            return {}

    def _open(self) -> tuple[str, int]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        return str(self.path.resolve()), fd

    def acquire(self) -> "FolderLock":
        if self.wait:
            key, fd = self._open()
            with _GUARD:
                section = _SECTIONS.setdefault(key, threading.Lock())
            section.acquire()
            if fcntl is not None:
                fcntl.flock(fd, fcntl.LOCK_EX)
            self._key, self._fd = key, fd
            return self
        key = str(self.path.resolve())
        with _GUARD:
            if key in _HELD:  # this process holds it already: a run inside a run
                _HELD[key][0] += 1
                self._key = key
                return self
            key, fd = self._open()
            if fcntl is not None and not _take(fd):
                os.close(fd)
                raise FolderInUse(f"{self.folder}: in use by {_holder(self.path)}; wait for it to finish or stop "
                                  "it") from None
            info = {"pid": os.getpid(), "command": " ".join(["tiepoint"] + sys.argv[1:])[:300],
                    "started": time.strftime("%Y-%m-%d %H:%M:%S")}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
            _HELD[key] = [1, fd]
            self._key = key
        try:
            self._family()
        except FolderInUse:
            self.release()
            raise
        return self

    def _family(self) -> None:
        """Refuse where a run holds a lock of :data:`RUN_LOCKS` in a folder
        above this one (below ``inside``, whose run this is) or in this one
        or below it (:data:`NESTED_SCAN_LIMIT` entries at most): their files
        would mix with this run's.  Each lock is taken shared for a moment,
        which only a running holder's exclusive lock refuses (a run that
        starts in that moment retries, :func:`_take`)."""
        if fcntl is None:
            return
        me = self.folder.resolve()
        stop = self.inside.resolve() if self.inside is not None else None
        for up in me.parents:
            if stop is not None and (up == stop or up in stop.parents):
                break
            for name in RUN_LOCKS:
                who = _busy(up / name)
                if who:
                    raise FolderInUse(f"{self.folder}: inside {up}, which is in use by {who}; wait for it to "
                                      "finish or stop it")
        if stop is not None and (me == stop or me in stop.parents):
            return
        seen = 0
        for root, dirs, files in os.walk(me):
            seen += len(dirs) + len(files)
            for name in RUN_LOCKS:
                p = Path(root) / name
                if p.resolve() == self.path.resolve() or not os.path.lexists(p):
                    continue
                who = _busy(p)
                if who:
                    raise FolderInUse(f"{self.folder}: {p.parent} inside it is in use by {who}; wait for it to "
                                      "finish or stop it")
            if seen > NESTED_SCAN_LIMIT:
                break

    def release(self) -> None:
        key, self._key = self._key, None
        if key is None:
            return
        if self.wait:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None
            _SECTIONS[key].release()
            return
        with _GUARD:
            held = _HELD[key]
            held[0] -= 1
            if held[0] == 0:
                del _HELD[key]
                os.close(held[1])

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _take(fd: int, tries: int = 20) -> bool:
    """The exclusive lock on ``fd``, retried for a moment (another run's
    :meth:`FolderLock._family` may hold it shared for a few microseconds)."""
    for i in range(tries):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except OSError:
            if i < tries - 1:
                time.sleep(0.01)
    return False


def _holder(path: Path) -> str:
    """Who holds a lock file, from what the holder wrote in it."""
    try:
        h = json.loads(path.read_text())
        h = h if isinstance(h, dict) else {}
    except (OSError, ValueError):
        h = {}
    who = f"process {h.get('pid', '?')}"
    if h.get("command"):
        who += f" ({h['command']})"
    if h.get("started"):
        who += f", started {h['started']}"
    return who


def _busy(path: Path) -> str | None:
    """The holder of a run's lock file that a run holds now (not this
    process), or None: free, gone, or not a regular file (never waited on)."""
    try:
        if str(path.resolve()) in _HELD:
            return None
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    except OSError:
        return None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return _holder(path)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int | None = None) -> None:
    """Ask the kernel to SIGKILL this process when its parent dies (Linux;
    elsewhere nothing).  With ``parent_pid``, exit at once if the parent has
    already gone (the race between starting and asking)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - no prctl
        return
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)


def die_with_starter() -> None:
    """In a multiprocessing worker: end when the process that started it
    ends, ``kill -9`` included, even when the worker's parent is a fork
    server.  A fork server outlives a killed main process for as long as its
    children live (each holds the pipe whose closing would end it), so
    besides :func:`die_with_parent` a thread waits on the starter's
    sentinel, which reads as closed once the starter is gone."""
    import multiprocessing
    import multiprocessing.connection
    import threading

    die_with_parent()
    starter = multiprocessing.parent_process()
    if starter is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([starter.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="die-with-starter", daemon=True).start()


# ------------------------------------------------------------------ pools


def cores() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def available_memory() -> int | None:
    """Bytes of memory the system can give without swapping (Linux's
    MemAvailable), None where it does not say."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def pool_size(jobs: int, work: int, per_worker: int = 0) -> int:
    """How many processes to start for ``work`` tasks: ``jobs`` (0: one per
    core), but never more than the tasks, nor the cores (``--jobs 1000``
    starts as many as the machine runs at once, not a thousand), nor what
    the available memory holds at ``per_worker`` bytes each; at least 1."""
    n = min(jobs or cores(), cores(), max(work, 1))
    free = available_memory() if per_worker > 0 else None
    if free is not None:
        n = min(n, max(1, free // per_worker))
    return max(1, n)


def _start_worker(level: int | None, initializer, initargs: tuple) -> None:
    """A pool's worker: dies with its starter, logs COLMAP at ``level``, and
    ends quietly when the pool ends it: COLMAP's logging library (glog)
    answers SIGTERM with a page of native stack trace, which a pool sends
    its workers when one of them died; the run says in one line what
    happened instead."""
    import pycolmap

    die_with_starter()
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # after pycolmap's import, which installs glog's handler
    # Ctrl-C reaches the whole process group: a worker ends at once and quietly (an idle one would print a
    # KeyboardInterrupt traceback, a busy one finish its COLMAP call first); the run says it in one line
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if level is not None:
        pycolmap.logging.minloglevel = level
    if initializer is not None:
        initializer(*initargs)


def process_pool(workers: int, initializer=None, initargs: tuple = (), colmap_log: int | None = None,
                 context: str = "spawn", preload: tuple[str, ...] = ()):
    """A pool of ``workers`` processes (:func:`pool_size`) that die with this
    one (``kill -9`` included), with COLMAP's log level ``colmap_log`` where
    given, then ``initializer``; started by ``spawn``, or by a fork server
    that has imported ``preload`` (workers start warm), where the platform
    has one."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    try:
        ctx = multiprocessing.get_context(context)
        if context == "forkserver" and preload:
            ctx.set_forkserver_preload(list(preload))
    except ValueError:
        ctx = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_start_worker,
                               initargs=(colmap_log, initializer, initargs))


class SchedulerError(ValueError):
    """A Dask scheduler address that cannot be used; one line."""


def scheduler_address(text: str) -> str:
    """A Dask scheduler address as ``--scheduler`` takes it
    (``tcp://host:port``, ``host:port``, ``tls://...``), checked before any
    work: SchedulerError names what is wrong."""
    import re

    m = re.fullmatch(r"(?:(tcp|tls|inproc|ucx)://)?([A-Za-z0-9._\-]+|\[[0-9A-Fa-f:]+\]):(\d{1,5})/?", text.strip())
    if not m or not 0 < int(m.group(3)) < 65536:
        raise SchedulerError(f"{text!r} is not a scheduler address (tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786)")
    return text.strip()


#: seconds to wait for a Dask scheduler to answer
SCHEDULER_TIMEOUT = 10


def dask_client(scheduler):
    """``(client, owned)``: a ``distributed.Client`` for ``scheduler`` (an
    address, connected within :data:`SCHEDULER_TIMEOUT` seconds, owned: the
    caller closes it) or the client given (not owned).  SchedulerError where
    Dask is missing or the scheduler does not answer."""
    try:
        from distributed import Client
    except ImportError:
        raise SchedulerError("--scheduler needs Dask: pip install 'tiepoint[dask]'") from None
    if isinstance(scheduler, Client):
        return scheduler, False
    address = scheduler_address(str(scheduler))
    try:
        return Client(address, timeout=SCHEDULER_TIMEOUT), True
    except (OSError, TimeoutError) as e:
        raise SchedulerError(f"--scheduler {address}: no scheduler answered within {SCHEDULER_TIMEOUT} s "
                             f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
