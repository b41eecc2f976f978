"""Ambient occlusion: the rays a primary hit spawns and the pixel values their results give.

Shared by ``rtecl render`` and both shader models of the engine, so that every path computes
the same image for the same seed.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

from rtecl.errors import InputError
from rtecl.host.sampling import PATTERNS, cosine_hemisphere, hemisphere_basis, lift, pattern_uniform, pixel_keys
from rtecl.queues import SpawnWord
from rtecl.scene import Scene


@dataclasses.dataclass(frozen=True)
class AOParams:
    """Ambient-occlusion settings (documented defaults)."""

    spp: int = 16  #: AO rays per primary hit
    #: maximum AO ray length, as a fraction of the scene's bounding-box diagonal (inf: unbounded)
    length: float = 0.1
    offset: float = 1e-5  #: origin offset along the normal, as a fraction of the diagonal
    background: float = 0.0  #: value of pixels whose primary ray misses
    seed: int = 0  #: 0 to 2^64 - 1
    pattern: str = "hashed"  #: how samples lie on the hemisphere (rtecl.host.sampling.PATTERNS)
    #: which rays a tail shader stores side by side, so that a thread of 4 takes them together
    #: (``PACKETS``): ``pixel``, a primary hit's samples in order (4 samples of one pixel);
    #: ``interleaved``, sample k of 4 neighbouring pixels (a row's pixels 4m..4m+3), stored when
    #: the last of the 4 primary results comes back
    packets: str = "pixel"

    #: The packet formations (``packets``).
    PACKETS: ClassVar[tuple[str, ...]] = ("pixel", "interleaved")

    #: Most AO rays per pixel: the engine packs a ray's spawn count in 15 bits (SpawnWord).
    MAX_SPP: ClassVar[int] = SpawnWord.MAX

    #: How files and flags spell an unbounded ``length``.
    UNBOUNDED: ClassVar[str] = "unbounded"

    @classmethod
    def length_from(cls, value):
        """An AO length as a file gives it: a number, or ``unbounded`` (inf)."""
        return math.inf if value == cls.UNBOUNDED else value

    def __post_init__(self):
        if isinstance(self.spp, bool) or not isinstance(self.spp, int) or not 1 <= self.spp <= self.MAX_SPP:
            raise InputError(f"AO spp={self.spp!r}: expected an integer from 1 to {self.MAX_SPP}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 1 << 64:
            raise InputError(f"AO seed={self.seed!r}: expected an integer from 0 to 2^64 - 1")
        for name, low, open_ in (("length", 0.0, True), ("offset", 0.0, False), ("background", 0.0, False)):
            v = getattr(self, name)
            # An unbounded AO ray (length inf) is a sweep point of the fidelity study.
            finite = math.isfinite(v) or (name == "length" and v == math.inf) if isinstance(v, (int, float)) else False
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not finite \
                    or v < low or (open_ and v == low):
                raise InputError(f"AO {name}={v!r}: expected a {'positive' if open_ else 'non-negative'} "
                                 f"{'number (inf: unbounded)' if name == 'length' else 'finite number'}")
        if self.pattern not in PATTERNS:
            raise InputError(f"AO pattern={self.pattern!r}: expected one of {', '.join(PATTERNS)}")
        if self.packets not in self.PACKETS:
            raise InputError(f"AO packets={self.packets!r}: expected one of {', '.join(self.PACKETS)}")
        if self.pattern == "stratified" and round(self.spp ** 0.5) ** 2 != self.spp:
            raise InputError(f"AO pattern=stratified with spp={self.spp}: expected a square number of samples "
                             f"(one per cell of a g x g grid: 4, 9, 16, ...)")


def surface_frames(scene: Scene, primary: np.ndarray, t: np.ndarray, prim: np.ndarray,
                   pixels: np.ndarray, params: AOParams) -> tuple[np.ndarray, np.ndarray]:
    """AO ray origins (offset off the surface) and normals (towards the viewer), float64 (P, 3),
    of the primary hits of ``pixels``, which must all have hit something."""
    o = primary[pixels, 0:3].astype(np.float64)
    d = primary[pixels, 4:7].astype(np.float64)
    p = o + d * t[pixels, None].astype(np.float64)
    n = scene.normals(prim[pixels]).astype(np.float64)
    # Face the viewer: AO is sampled on the side the primary ray came from.
    n *= np.where((n * d).sum(axis=1) > 0, -1.0, 1.0)[:, None]
    return p + n * (params.offset * scene.diagonal), n


def ao_sample_rays(origins: np.ndarray, normals: np.ndarray, owner: np.ndarray, sample: np.ndarray,
                   params: AOParams, diagonal: float) -> np.ndarray:
    """Sample ``sample[k]`` of pixel ``owner[k]`` from the frame (``origins[k]``, ``normals[k]``):
    float32 (M, 8) rays of length ``params.length * diagonal``. The same (pixel, sample) is always
    the same ray, whichever batch or shader model asks for it."""
    u1, u2 = pattern_uniform(pixel_keys(params.seed, owner), sample, params.spp, params.pattern).T
    rays = np.empty((len(owner), 8), np.float32)
    rays[:, 0:3] = origins
    rays[:, 3] = 0.0
    rays[:, 4:7] = cosine_hemisphere(normals, u1, u2)
    rays[:, 7] = params.length * diagonal
    return rays


def pixel_sample_rays(origins: np.ndarray, normals: np.ndarray, pixels: np.ndarray, params: AOParams,
                      diagonal: float, chunk: int = 2048, out: np.ndarray | None = None) -> np.ndarray:
    """Every sample of every pixel in ``pixels`` (frames ``origins``, ``normals``), pixel by
    pixel: float32 (P * spp, 8) rays (written into ``out`` if given, e.g. a view of queue
    records), ray j * spp + k being ``ao_sample_rays`` of pixel j's sample k, bit for bit. What
    depends on the pixel alone (its hash key, its tangent basis) is worked out once per pixel,
    and the rest in chunks of pixels whose arrays stay in cache."""
    spp = params.spp
    rays = np.empty((len(pixels) * spp, 8), np.float32) if out is None else out
    rays[:, 3] = 0.0
    rays[:, 7] = params.length * diagonal
    keys = pixel_keys(params.seed, pixels)
    n = normals.astype(np.float64)
    t, s = hemisphere_basis(n)
    samples = np.arange(spp)
    for c in range(0, len(pixels), chunk):
        sl, rows = slice(c, c + chunk), slice(c * spp, (c + chunk) * spp)
        m = len(keys[sl])
        u = pattern_uniform(np.repeat(keys[sl], spp), np.tile(samples, m), spp, params.pattern)
        rays[rows, 0:3] = np.repeat(origins[sl], spp, axis=0)
        for i, comp in enumerate(lift(t[sl], s[sl], n[sl], u[:, 0].reshape(m, spp), u[:, 1].reshape(m, spp))):
            rays[rows, 4 + i] = comp.ravel()
    return rays


def ao_rays(scene: Scene, primary: np.ndarray, t: np.ndarray, prim: np.ndarray,
            pixels: np.ndarray, params: AOParams) -> tuple[np.ndarray, np.ndarray]:
    """All AO rays of the primary hits in ``pixels`` (indices into ``primary``/``t``/``prim``).

    Returns rays (float32, (M, 8)) and, per ray, the pixel it belongs to; pixels whose primary
    ray missed spawn none.
    """
    pixels = pixels[prim[pixels] >= 0]
    origins, normals = surface_frames(scene, primary, t, prim, pixels, params)
    rays = pixel_sample_rays(origins, normals, pixels, params, scene.diagonal)
    return rays, np.repeat(pixels, params.spp)


def ao_image(occluded_counts: np.ndarray, primary_hit: np.ndarray, params: AOParams) -> np.ndarray:
    """Pixel values: the unoccluded fraction of each pixel's AO rays (background on a miss).

    Computed from integer counts, so the value does not depend on the order results arrive in.
    """
    value = (params.spp - occluded_counts.astype(np.float64)) / params.spp
    return np.where(primary_hit, value, params.background).astype(np.float32)
