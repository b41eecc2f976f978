"""Host-side builders of the B-KD tree and the two BVHs, serialized into byte images.

``build(scene, accel)`` is the one entry point: it returns a cached image when one exists.
"""

from __future__ import annotations

import sys

from tqdm import tqdm

from rtecl.accel import cache
from rtecl.accel.bkd import build_bkd
from rtecl.accel.bvh import build_cbvh, build_nbvh
from rtecl.accel.twolevel import build_bkd2
from rtecl.accel.image import AccelImage, BuildStats
from rtecl.accel.params import BuildParams
from rtecl.errors import InputError

#: Builders by structure name; each takes (scene, params, *, on_level=None).
ACCELS = {"bkd": build_bkd, "nbvh": build_nbvh, "cbvh": build_cbvh, "bkd2": build_bkd2}

#: Most triangles a structure can address: a B-KD leaf ref holds a 30-bit triangle index, a BVH
#: leaf ref a 26-bit first triangle and a 4-bit count (kernels/trav.h).
MAX_TRIANGLES = {"bkd": 1 << 30, "nbvh": 1 << 26, "cbvh": 1 << 26, "bkd2": 1 << 30}

__all__ = ["ACCELS", "AccelImage", "BuildParams", "BuildStats", "build"]


def build(scene, accel: str, params: BuildParams | None = None, cache_dir=None,
          progress: bool = False) -> AccelImage:
    """The ``accel`` structure of ``scene``: loaded from the build cache, else built and cached.

    A cached image keeps the statistics of its original build (``build_s`` included).
    ``progress`` shows a bar on stderr of the triangles that have reached a leaf, per level.
    """
    builder = ACCELS.get(accel)
    if builder is None:
        raise InputError(f"unknown acceleration structure {accel!r} (choose from {', '.join(ACCELS)})")
    if scene.triangle_count == 0:
        raise InputError(f"scene {scene.name}: no triangles to build an acceleration structure over")
    if scene.triangle_count > MAX_TRIANGLES[accel]:
        raise InputError(f"scene {scene.name}: {scene.triangle_count} triangles, more than the "
                         f"{MAX_TRIANGLES[accel]} that {accel} node refs can address")
    params = params or BuildParams()
    path = cache.cache_path(scene, accel, params, cache_dir)
    image = cache.load(path) if path.exists() else None
    if image is not None:
        return image
    with tqdm(total=scene.triangle_count, desc=f"build {accel}", unit="tri", file=sys.stderr,
              disable=not progress, leave=False) as bar:
        image = builder(scene, params, on_level=bar.update)
    cache.store(image, path)
    return image
