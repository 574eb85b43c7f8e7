"""How the command line's processes keep memory between images.

A 20-megapixel RGB frame needs buffers of 20 to 60 MB at every step, and
OpenCV allocates more inside its calls (the bilateral filter copies its
input with a border).  glibc serves blocks above 32 MB with ``mmap`` and
gives them back to the kernel on ``free``, so the next image faults them in
again 4 KiB at a time: 16,384 page faults and about 30 ms per 64 MB on the
machines we measure on (smaller blocks may or may not be mapped afresh,
depending on glibc's heuristics and the process's history).
:func:`keep_freed_memory` makes glibc serve large blocks from the heap and
keep what is freed there, so the next image reuses the same pages.  The
image commands of the command line and their worker processes call it
(``TIEPOINT_SYSTEM_MALLOC=1`` opts out); a program that imports Tiepoint as
a library decides for itself, since it changes the whole process's
allocator.  The cost is resident memory: a process keeps up to
``keep_bytes`` of freed heap instead of returning it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_done = False


def keep_freed_memory(keep_bytes: int = 1 << 30) -> bool:
    """On Linux with glibc: no ``mmap`` for large blocks (``M_MMAP_MAX`` 0)
    and up to ``keep_bytes`` of freed heap kept rather than trimmed
    (``M_TRIM_THRESHOLD``).  Returns whether the settings took effect; a
    no-op elsewhere."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    _done = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, int(min(keep_bytes, 2 ** 31 - 1))))
    return _done


def is_kept() -> bool:
    """Whether :func:`keep_freed_memory` has taken effect in this process
    (worker processes started from it then do the same)."""
    return _done
