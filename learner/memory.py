"""Keep the memory an update frees for the next update (glibc's malloc).

A PPO update allocates the same large tensors every minibatch: the minibatch's images as
floats, each layer's activations and gradients (at 48 px and 512 samples, 8-19 MB apiece).
glibc serves an allocation above its mmap threshold (128 KB to start, raised as memory is
freed) with fresh pages from the kernel and gives them back when freed, so each minibatch
page-faults its working set in again: kept, an update at 48 px ran 1.23x faster here
(``benchmarks/parts/learner_malloc.py``, ``results/benchmarks/learner_malloc.json``).
Raising the mmap threshold and the trim threshold keeps freed memory in the heap, where the
next minibatch finds it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3


def keep_freed_memory(mib: int) -> str:
    """Allocations up to ``mib`` MiB come from the heap, and up to ``mib`` MiB of free heap is
    kept rather than given back. Returns what was done, for the log: glibc only; 0 does nothing."""
    if mib <= 0:
        return "malloc: glibc's defaults (learner.malloc_keep_mib = 0)"
    libc_name = platform.libc_ver()[0]
    if libc_name != "glibc":
        return f"malloc: left as it is (learner.malloc_keep_mib applies to glibc; this is {libc_name or 'another C library'})"
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    size = mib << 20
    if not (libc.mallopt(M_MMAP_THRESHOLD, size) and libc.mallopt(M_TRIM_THRESHOLD, size)):
        return f"malloc: glibc refused thresholds of {mib} MiB; left as it was (lower learner.malloc_keep_mib)"
    return f"malloc: freed memory up to {mib} MiB kept for reuse (learner.malloc_keep_mib)"
