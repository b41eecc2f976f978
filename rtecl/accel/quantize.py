"""Conservative 8-bit grids for the compressed nodes (BKD16_NODE, CWBVH_NODE).

A grid is an origin and a power-of-two step; grid point q (0..255) is the float32 value
``origin + q * step`` computed exactly as the kernels compute it (``rtecl.layouts.grid_point``).
Lower bounds are rounded down to a grid point and upper bounds up, by testing the grid points
themselves rather than by formula, so that a decoded box always contains its exact float32 box
whatever the rounding of the addition: traversal stays conservative and hits exact.
Every search is a vectorised bisection (8 rounds for 256 grid points or 254 exponents).
"""

from __future__ import annotations

import numpy as np

from rtecl import layouts as L

#: The largest grid point.
TOP = 255
_LOW_BITS = np.uint32(~np.uint32(L.Bkd16Frame.BASE_MASK))


def _point(origin, q, step):
    with np.errstate(over="ignore"):  # the largest steps overflow to inf, which still bounds
        return L.grid_point(origin, q, step)


def exponents(origin: np.ndarray, top: np.ndarray) -> np.ndarray:
    """Per element, the smallest biased exponent e (1..254) whose grid from ``origin`` reaches
    ``top`` at its last point (origin <= top)."""
    lo = np.ones(np.shape(origin), np.int64)
    hi = np.full(np.shape(origin), 254, np.int64)
    while np.any(lo < hi):
        mid = (lo + hi) // 2
        ok = _point(origin, TOP, L.grid_step(mid)) >= top
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid + 1)
    return lo


def round_down(origin, exponent, value) -> np.ndarray:
    """The largest grid point q with point(q) <= value (origin <= value)."""
    origin, step, value = _full(origin, L.grid_step(exponent), value)
    q = np.zeros(value.shape, np.float32)
    for bit in _BITS:
        q += bit * (_point(origin, q + bit, step) <= value)
    return q.astype(np.uint8)


def round_up(origin, exponent, value) -> np.ndarray:
    """The smallest grid point q with point(q) >= value (point(TOP) >= value)."""
    origin, step, value = _full(origin, L.grid_step(exponent), value)
    q = np.full(value.shape, TOP, np.float32)
    for bit in _BITS:
        q -= bit * (_point(origin, q - bit, step) >= value)
    return q.astype(np.uint8)


#: Bisecting the 256 grid points decides one bit of q per round, from the top: the same tests
#: as halving 0..255 and updating the ends, without a conditional select (costly on a random
#: mask) or integer division. Whole numbers to 255 are exact in float32, the type of q anyway.
_BITS = [np.float32(1 << k) for k in range(7, -1, -1)]


def _full(*arrays):
    """``arrays`` broadcast to one shape and made contiguous: a pass over broadcast operands
    runs short inner loops (a box's three axes), over contiguous ones one long loop."""
    return [np.ascontiguousarray(a) for a in np.broadcast_arrays(*arrays)]


def truncated_base(x: np.ndarray) -> np.ndarray:
    """The largest float32 <= x whose low 10 bits are zero (a Bkd16Frame base)."""
    bits = np.asarray(x, np.float32).view(np.uint32)
    cut = bits & np.uint32(L.Bkd16Frame.BASE_MASK)
    # Clearing bits moves a negative value up (towards zero): step one grid unit down instead.
    up = (bits >> np.uint32(31)).astype(bool) & (cut != bits)
    cut = np.where(up, cut + (_LOW_BITS + np.uint32(1)), cut).astype(np.uint32)
    return cut.view(np.float32)
