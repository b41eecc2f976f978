"""Deterministic, counter-based random numbers and hemisphere sampling.

Every random number is a hash of (seed, pixel, sample, dimension), not a draw from a stream, so
an image does not depend on batching, on the shader model or on the order rays come back in.
"""

from __future__ import annotations

import numpy as np

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    x = x + _GOLDEN
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def pixel_keys(seed: int, pixel: np.ndarray) -> np.ndarray:
    """The part of ``keyed_uniform``'s hash that depends on (seed, pixel) only, per pixel."""
    with np.errstate(over="ignore"):
        key = _splitmix64(np.uint64(seed & 0xFFFFFFFFFFFFFFFF) * _GOLDEN)
        return _splitmix64(key ^ pixel.astype(np.uint64))


def keyed_uniform(keys: np.ndarray, sample: np.ndarray, dims: int) -> np.ndarray:
    """float64 in [0, 1) with 53 random bits, a pure function of (seed, pixel, sample, dim) for
    the pixels whose ``pixel_keys`` are ``keys`` (one per sample): shape (N, dims), column d for
    dimension d."""
    with np.errstate(over="ignore"):
        mixed = (keys ^ (sample.astype(np.uint64) << np.uint64(8)))[:, None] ^ np.arange(dims, dtype=np.uint64)
        key = _splitmix64(mixed)
    return (key >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


#: How a pixel's AO samples are placed on the hemisphere (``AOParams.pattern``): ``hashed``,
#: independent hashed directions; ``stratified``, one sample in each cell of a g x g grid of the
#: (radius, angle) square (spp = g * g), the cells in Morton order, so that the 4 consecutive
#: samples a tail shader's thread takes lie in a 2 x 2 block of neighbouring cells;
#: ``packet-floor``, each run of 4 consecutive samples shares its first one's direction: the
#: coherence floor, 4 identical rays per thread under tail shaders.
PATTERNS = ("hashed", "stratified", "packet-floor")


def morton_cells(g: int) -> np.ndarray:
    """The cells (row, column) of a g x g grid, (g * g, 2), in Morton (Z) order."""
    cells = np.array([(i, j) for i in range(g) for j in range(g)], np.int64)

    def spread(v):
        out = np.zeros_like(v)
        for bit in range(max(1, g).bit_length()):
            out |= ((v >> bit) & 1) << (2 * bit)
        return out

    return cells[np.argsort(spread(cells[:, 0]) << 1 | spread(cells[:, 1]), kind="stable")]


def pattern_uniform(keys: np.ndarray, sample: np.ndarray, spp: int, pattern: str) -> np.ndarray:
    """The two numbers in [0, 1) that place sample ``sample`` of the pixels whose
    ``pixel_keys`` are ``keys`` on the hemisphere under ``pattern`` (``PATTERNS``): (N, 2)."""
    sample = np.asarray(sample, np.int64)
    if pattern == "packet-floor":
        return keyed_uniform(keys, sample - sample % 4, 2)
    u = keyed_uniform(keys, sample, 2)
    if pattern == "stratified":
        g = int(round(spp ** 0.5))
        cell = morton_cells(g)[sample]
        u = (cell + u) / g
    return u


def hemisphere_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (float64, (N, 3)) completing unit ``normal`` to an orthonormal basis
    (Duff et al. 2017: no branch on the normal's direction except its z sign)."""
    n = normal.astype(np.float64)
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    s = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t, s


def lift(t: np.ndarray, s: np.ndarray, n: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> list[np.ndarray]:
    """Malley's method in the basis (t, s, n), (N, 3): a uniform point on the disk lifted onto
    the hemisphere; the x, y, z components (float64) of unit directions with density
    cos(theta)/pi around n. ``u1``, ``u2`` are (N,) or (N, k): k samples in each basis."""
    r = np.sqrt(u1)
    phi = 2 * np.pi * u2
    x, y, z = r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1 - u1))
    # Component by component, the basis broadcast over each basis's samples: the same
    # arithmetic per element as on (N, 3) arrays, without their strided passes.
    shape = (-1,) + (1,) * (u1.ndim - 1)
    d = [t[:, i].reshape(shape) * x + s[:, i].reshape(shape) * y + n[:, i].reshape(shape) * z for i in range(3)]
    length = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    return [c / length for c in d]


def cosine_hemisphere(normal: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Unit directions (float64, (N, 3)) with density cos(theta)/pi around unit ``normal``."""
    n = normal.astype(np.float64)
    return np.stack(lift(*hemisphere_basis(n), n, u1, u2), axis=1)
