"""The process's memory policy: glibc's malloc keeps freed memory for the next frame.

Each frame allocates the same large arrays again (images, flows, OpenCV work images, the
outputs at the input size). By default glibc hands a freed large block back to the kernel: it
unmaps blocks above its mmap threshold and trims the heap's top above its trim threshold. The
next frame's allocation then gets fresh pages, and the first touch of each page is a page
fault. On the example frames the pipeline took about 3.6k minor page faults and 22–29 ms of
system CPU a frame that way, and about 20 faults and 11–13 ms with the memory kept
(models/README.md, "Freed memory kept"); the resident size grew by 7–9 MB.

:func:`keep_freed_memory` raises both thresholds with ``mallopt``. The ``effiscene`` command calls
it at start. A program that embeds the runtime may call it too, or set glibc's own
``MALLOC_MMAP_THRESHOLD_`` and ``MALLOC_TRIM_THRESHOLD_`` before it starts. It changes no
result. ``EFFISCENE_KEEP_MEMORY=0`` leaves glibc's defaults. Off glibc (macOS, Windows, musl) it
does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "KEEP_MEMORY_ENV", "keep_freed_memory", "freed_memory_kept"]

#: bytes: blocks up to this size come from the heap, not from their own mapping (glibc's largest
#: allowed value on 64-bit; its default starts at 128 KiB and follows the largest block freed).
MMAP_THRESHOLD = 32 << 20
#: bytes: the heap's free top is handed back only above this (glibc's default: 128 KiB, or twice
#: the mmap threshold once that has moved).
TRIM_THRESHOLD = 1 << 30
#: the environment variable that turns the policy off when it is ``0``.
KEEP_MEMORY_ENV = "EFFISCENE_KEEP_MEMORY"

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_kept = False


def keep_freed_memory() -> bool:
    """Tell glibc's malloc to keep freed memory for reuse (module docstring); True if it took."""
    if os.environ.get(KEEP_MEMORY_ENV, "1").strip() == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    global _kept
    _kept = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _kept


def freed_memory_kept() -> bool:
    """Whether :func:`keep_freed_memory` took in this process (``effiscene bench`` reports it)."""
    return _kept
