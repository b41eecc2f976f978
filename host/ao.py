"""Ambient occlusion: the rays a primary hit spawns and the pixel values their results give.

Shared by ``rtecl render`` and both shader models of the engine, so that every path computes
the same image for the same seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rtecl.host.sampling import cosine_hemisphere, uniform
from rtecl.scene import Scene


@dataclasses.dataclass(frozen=True)
class AOParams:
    """Ambient-occlusion settings (documented defaults)."""

    spp: int = 16  #: AO rays per primary hit
    length: float = 0.1  #: maximum AO ray length, as a fraction of the scene's bounding-box diagonal
    offset: float = 1e-5  #: origin offset along the normal, as a fraction of the diagonal
    background: float = 0.0  #: value of pixels whose primary ray misses
    seed: int = 0


def ao_rays(scene: Scene, primary: np.ndarray, t: np.ndarray, prim: np.ndarray,
            pixels: np.ndarray, params: AOParams) -> tuple[np.ndarray, np.ndarray]:
    """AO rays of the primary hits in ``pixels`` (indices into ``primary``/``t``/``prim``).

    Returns rays (float32, (M, 8)) and, per ray, the pixel it belongs to; pixels whose primary
    ray missed spawn none. Sample k of pixel p is always the same ray.
    """
    pixels = pixels[prim[pixels] >= 0]
    spp = params.spp
    o = primary[pixels, 0:3].astype(np.float64)
    d = primary[pixels, 4:7].astype(np.float64)
    p = o + d * t[pixels, None].astype(np.float64)
    n = scene.normals(prim[pixels]).astype(np.float64)
    # Face the viewer: AO is sampled on the side the primary ray came from.
    n *= np.where((n * d).sum(axis=1) > 0, -1.0, 1.0)[:, None]
    diag = scene.diagonal
    owner = np.repeat(pixels, spp)
    sample = np.tile(np.arange(spp), len(pixels))
    u1 = uniform(params.seed, owner, sample, 0)
    u2 = uniform(params.seed, owner, sample, 1)
    nn = np.repeat(n, spp, axis=0)
    rays = np.empty((len(owner), 8), np.float32)
    rays[:, 0:3] = np.repeat(p + n * (params.offset * diag), spp, axis=0)
    rays[:, 3] = 0.0
    rays[:, 4:7] = cosine_hemisphere(nn, u1, u2)
    rays[:, 7] = params.length * diag
    return rays, owner


def ao_image(occluded_counts: np.ndarray, primary_hit: np.ndarray, params: AOParams) -> np.ndarray:
    """Pixel values: the unoccluded fraction of each pixel's AO rays (background on a miss).

    Computed from integer counts, so the value does not depend on the order results arrive in.
    """
    value = (params.spp - occluded_counts.astype(np.float64)) / params.spp
    return np.where(primary_hit, value, params.background).astype(np.float32)
