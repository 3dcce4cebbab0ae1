"""Keep freed memory in the process: glibc's malloc tuned for a learner's short-lived tensors.

Every gradient update allocates and frees the same large buffers: the batch's images as floats
(38 MB at the default batch), each convolution's output and gradient (up to 14 MB), oneDNN's
scratch space. glibc's malloc hands blocks above its mmap threshold back to the kernel when they
are freed, and trims the top of its heap once enough there is free, so the next update touches
fresh pages again and takes a page fault on every one. On this project's 2-core machine a
learner of train's default recipe took 9,000-11,000 minor faults per update, and the tuning
saves 6-8% of the update's CPU time (one thread; 15-19% on a fresh process's random batch;
``docs/experiments/2026-12-20-ray-scale-out.md``, "Memory kept for reuse"). Fixing the mmap
threshold at glibc's ceiling and never trimming keep those blocks in the heap, where the next
update reuses them: no faults, and the same arithmetic, so a run's numbers do not change.

The cost is memory that the process keeps after a peak instead of returning it; a learner holds
its peak again at the next update anyway. Acting allocates little and gains nothing (measured),
so only the learner's process calls :func:`keep_freed_memory`. Elsewhere than glibc (macOS,
musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import logging
import sys

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
"""glibc's ``mallopt`` parameters (``malloc.h``)."""

MMAP_THRESHOLD_MAX = 32 * 1024 * 1024
"""The largest mmap threshold glibc accepts on 64-bit (``HEAP_MAX_SIZE / 2``). Blocks above
it still come from mmap when the heap has no free block that size. A learner's heap soon has
one (measured: a median of 0 faults per update); a process that updates on one fixed batch may
go on mapping that batch's 38 MB of float images at every update (9,370 pages, seen in CI)."""

NEVER_TRIM = 2**31 - 1
"""The largest trim threshold ``mallopt`` takes (an int, 2 GiB): freed memory at the heap's
top stays unless more than that is free there."""

_done = False


def keep_freed_memory() -> bool:
    """Tune this process's malloc (once; later calls are free); True where it took effect.

    Process-wide and never undone: call it from a process that will learn, before its first
    update."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # a libc without mallopt (musl has none)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX) == 1
    ok = ok and mallopt(M_TRIM_THRESHOLD, NEVER_TRIM) == 1
    _done = ok
    log.debug("malloc keeps freed memory: %s", ok)
    return ok


__all__ = ["keep_freed_memory"]
