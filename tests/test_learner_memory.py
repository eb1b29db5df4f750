"""learner.malloc_keep_mib: an update's freed tensors stay in the heap for the next one."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

from learner.memory import keep_freed_memory

# A child process (malloc's settings are per process) allocates a 40 MB array (at 84 px a
# minibatch's images as floats are 58 MB), then frees it, and reports glibc's own account
# (mallinfo2): the bytes in mapped blocks while it is held, and the free bytes the heap keeps
# after. glibc raises its mmap threshold as memory is freed, but never past 32 MB: above it,
# every such allocation is mapped afresh and unmapped when freed.
CHILD = """
import ctypes, json, sys
import numpy as np
from learner.memory import keep_freed_memory

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                                                      "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
message = keep_freed_memory(int(sys.argv[1]))
array = np.ones(5 << 20)
mapped = libc.mallinfo2().hblkhd
del array
print(json.dumps({"mapped": mapped, "kept_free": libc.mallinfo2().fordblks, "message": message}))
"""
SIZE = 40 << 20


def account_with(keep_mib: int) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(keep_mib)], check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the setting acts on glibc's malloc")
def test_kept_memory_comes_from_the_heap_and_stays_there_for_the_next_minibatch():
    defaults, kept = account_with(0), account_with(64)
    assert defaults["mapped"] >= SIZE and defaults["kept_free"] < SIZE, defaults  # mapped, then given back
    assert kept["mapped"] < SIZE and kept["kept_free"] >= SIZE, kept  # from the heap, and kept when freed
    assert "glibc's defaults" in defaults["message"] and "64 MiB kept" in kept["message"]


def test_zero_leaves_malloc_as_it_is():
    assert keep_freed_memory(0) == "malloc: glibc's defaults (learner.malloc_keep_mib = 0)"
