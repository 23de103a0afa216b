"""Process-wide settings for the long-running processes (nodes, `clidd-bench`, `clidd-bag`).

glibc's malloc serves every allocation above its mmap threshold (128 KiB, raised dynamically
up to 32 MiB) with a fresh mmap and gives it back with munmap, and it trims the heap top
as soon as 128 KiB are free. A CLIDD forward allocates and frees the same few-MiB feature
maps every frame, so by default each frame pays for new page mappings and their page
faults again. With the settings below the maps are reused from the heap: on the 2-core
development VM the extractor node's A48 time at 640x480 fell by about a fifth (README,
Benchmarks). Memory then stays mapped at the peak working set of one frame instead of
being returned between frames.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os

MMAP_THRESHOLD_BYTES = 64 << 20  # far above the 1-10 MiB maps of a 640x480 frame
TRIM_THRESHOLD_BYTES = 256 << 20
DISABLE_ENV = "CLIDD_MALLOC_TUNING"  # "0" keeps glibc's defaults

_M_TRIM_THRESHOLD = -1  # from glibc's <malloc.h>
_M_MMAP_THRESHOLD = -3

_applied: str | None = None


def tune_allocator() -> str:
    """Apply the malloc settings above once per process; returns what was done, in words.

    A no-op (said so) off glibc or when ``CLIDD_MALLOC_TUNING=0``.
    """
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def allocator_setting() -> str:
    """What :func:`tune_allocator` did in this process (for benchmark reports)."""
    return _applied or "allocator defaults (tune_allocator was not called)"


def _apply() -> str:
    if os.environ.get(DISABLE_ENV, "1") == "0":
        return f"glibc malloc defaults ({DISABLE_ENV}=0)"
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return "allocator defaults (no glibc mallopt)"
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    if not (mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
            and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)):
        return "glibc malloc defaults (mallopt refused the settings)"
    return (f"glibc malloc: mmap threshold {MMAP_THRESHOLD_BYTES >> 20} MiB, trim threshold "
            f"{TRIM_THRESHOLD_BYTES >> 20} MiB ({DISABLE_ENV}=0 turns this off)")
