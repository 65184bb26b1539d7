"""Keep freed memory in the process: glibc malloc settings for a process that allocates the
same large buffers on every frame or training step.

glibc hands a buffer above its mmap threshold (at most 32 MiB, 128 KiB to start) straight
from the kernel and gives it back on free, and it trims freed memory at the top of its heap.
A frame at 4 x 640x480 or a training batch of 64 x 2 x 512 points makes buffers of 10-35 MB
per layer, so every call faults in and zeroes them afresh: a training step of the demo's
policy took about 41,000 minor page faults (160 MB zeroed) before this, none after, and
200 steps spent 8.8 s of system CPU time instead of 31 (2-core VM; wall time gained 0-19%
in three alternating pairs, `docs/bench-report/learned_backbone.md`). A virtual machine
whose host reclaims freed pages makes the faults dearer still.

:func:`keep_freed_memory` raises the mmap and trim thresholds so that freed buffers stay in
the heap and are reused. The cost is resident memory: the process keeps its peak (a server
or a training already holds it at every step). ``GENDP_KEEP_FREED_MEMORY=0`` turns it off;
``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` set by the user win (glibc reads
them at start, and this module leaves them alone). On a C library other than glibc it does
nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

ENV = "GENDP_KEEP_FREED_MEMORY"
"""``0`` turns :func:`keep_freed_memory` off (to measure the default allocator)."""

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 1 << 30
"""Buffers below 1 GiB come from the heap (reused once freed), not from fresh pages."""
TRIM_THRESHOLD = 1 << 30
"""Up to 1 GiB of freed memory at the heap's top stays in the process."""
TOP_PAD = 64 << 20
"""The heap grows by at least 64 MiB at a time (fewer brk calls while it grows)."""

_applied: bool | None = None


def _user_has_set() -> bool:
    return any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"))


def keep_freed_memory() -> bool:
    """Apply the settings once per process; True if they are in effect (glibc, not
    turned off, not overridden by the user's ``MALLOC_*`` variables)."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if os.environ.get(ENV, "1") == "0" or _user_has_set():
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = all(
        mallopt(param, value) == 1
        for param, value in (
            (_M_MMAP_THRESHOLD, MMAP_THRESHOLD),
            (_M_TRIM_THRESHOLD, TRIM_THRESHOLD),
            (_M_TOP_PAD, TOP_PAD),
        )
    )
    _applied = ok
    return ok
