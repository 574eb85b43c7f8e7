"""The command line's allocator setting (tiepoint.memory), measured by the
page faults it is there to avoid."""

import subprocess
import sys

import pytest

_PROBE = """
import ctypes, ctypes.util, resource, sys
from tiepoint.memory import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
size = 64 << 20  # a 20-megapixel RGB frame and its border: above glibc's largest mmap threshold (32 MB)
def cycle():
    p = libc.malloc(size)
    ctypes.memset(p, 1, size)
    libc.free(p)
cycle()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    cycle()
print(kept, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode):
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True)
    kept, faults = out.stdout.split()
    return kept == "True", int(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_kept_memory_spares_the_page_faults_of_large_buffers():
    _, default = _faults("system")
    kept, reused = _faults("keep")
    assert kept
    # by default each 64 MB block is mapped afresh and faulted in 4 KiB at a time (16,384 pages)
    assert default > 3 * 15000
    assert reused < default / 10


def test_the_image_commands_keep_memory_and_others_do_not():
    from tiepoint import cli

    assert cli.cmd_enhance in cli._IMAGE_COMMANDS and cli.cmd_metrics in cli._IMAGE_COMMANDS
    assert cli.cmd_compare not in cli._IMAGE_COMMANDS
