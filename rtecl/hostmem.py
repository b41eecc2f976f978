"""Host memory settings for short-lived large arrays: a frame's per launch, a build's per level.

A frame's host side makes tens of megabytes of arrays per launch (the AO records of a launch's
primary hits, read-back results) and drops them a launch later; a build's levels each make and
drop some 100 MB of arrays of a few MB (``rtecl.accel.sah``). By default glibc maps every
allocation above its (adaptive) threshold afresh and unmaps it when freed, and numpy asks for
transparent huge pages on large arrays, so each launch's arrays arrive as new pages that the
kernel first zeroes, 2 MB at a time: on Conference 512x512x16 (tail, L2) that was 0.9-1.0 s of
system time and 0.2-0.35 s of the host's gaps between launches (perf: ``clear_page_erms`` under
numpy's fills of fresh records, 8.5% of all samples). Keeping freed memory for reuse and small
pages removed both; the simulated figures do not depend on it. A cold Conference nbvh build in
a fresh process, in one process, took 116-118k page faults, 0.23-0.28 s of system time and
1.41-1.49 s without, 23k, 0.04-0.05 s and 1.28 s with them; the built bytes do not depend on it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

import numpy as np

#: Allocations up to this size come from the heap and are reused once freed (glibc's ceiling
#: for M_MMAP_THRESHOLD on 64-bit systems).
MMAP_THRESHOLD_BYTES = 32 << 20
#: Free memory at the heap's top kept for reuse instead of being returned to the system.
TRIM_THRESHOLD_BYTES = 256 << 20

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)


@functools.cache
def keep_host_memory() -> bool:
    """Apply the settings above once per process; whether glibc took them (elsewhere the
    allocator's defaults stay, and only numpy's huge-page request is turned off)."""
    madvise = getattr(getattr(np, "_core", np).multiarray, "_set_madvise_hugepage", None)
    if madvise is not None:
        madvise(False)
    name = ctypes.util.find_library("c")
    mallopt = getattr(ctypes.CDLL(name), "mallopt", None) if name else None
    if mallopt is None:
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
