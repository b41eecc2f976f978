"""Host-side builders of the acceleration structures, serialized into byte images.

``build(scene, accel)`` is the one entry point: it returns a cached image when one exists.
A structure's name (``STRUCTURES``) builds it over the flattened scene; the name with a ``2``
suffix builds it two-level (``bkd2``, ``bkd162``, ``nbvh2``, ``cbvh2``, ``bvh42``, ``cwbvh2``).
"""

from __future__ import annotations

import sys

from tqdm import tqdm

from rtecl.accel import cache
from rtecl.accel.image import AccelImage, BuildStats
from rtecl.accel.params import BuildParams
from rtecl.accel.structures import STRUCTURES, build_flat
from rtecl.accel.twolevel import build_two_level, require_shared
from rtecl.errors import InputError

TWO_LEVEL_SUFFIX = "2"


def two_level_name(name: str) -> str:
    """The two-level variant's name of structure ``name``."""
    return name + TWO_LEVEL_SUFFIX


def accel_name(image: AccelImage) -> str:
    """The ``ACCELS`` name of a built image: its layout, with the two-level suffix if it is one."""
    name = image.layout.name.lower()
    return two_level_name(name) if image.params.get("two_level") else name


def _builder(build_with, structure):
    """``build_with`` (the flat or the two-level builder) for one structure."""
    def builder(scene, params=None, *, on_level=None):
        return build_with(scene, structure, params, on_level=on_level)
    return builder


#: Builders by name, each taking (scene, params, *, on_level=None): every structure, flat and
#: two-level.
ACCELS = {
    **{n: _builder(build_flat, s) for n, s in STRUCTURES.items()},
    **{two_level_name(n): _builder(build_two_level, s) for n, s in STRUCTURES.items()},
}

__all__ = ["ACCELS", "STRUCTURES", "AccelImage", "BuildParams", "BuildStats", "accel_name", "build",
           "structure_of"]


def structure_of(accel: str):
    """(Structure, two_level) of a name of ``ACCELS``; refuses an unknown name."""
    if accel in STRUCTURES:
        return STRUCTURES[accel], False
    if accel.endswith(TWO_LEVEL_SUFFIX) and accel[:-1] in STRUCTURES:
        return STRUCTURES[accel[:-1]], True
    raise InputError(f"unknown acceleration structure {accel!r} (choose from {', '.join(STRUCTURES)}, "
                     f"or one of them with the suffix {TWO_LEVEL_SUFFIX} for two levels: "
                     f"{', '.join(map(two_level_name, STRUCTURES))})")


def build(scene, accel: str, params: BuildParams | None = None, cache_dir=None,
          progress: bool = False) -> AccelImage:
    """The ``accel`` structure of ``scene``: loaded from the build cache, else built and cached.

    A cached image keeps the statistics of its original build (``build_s`` included).
    ``progress`` shows a bar on stderr of the triangles that have reached a leaf, per level.
    """
    structure, two_level = structure_of(accel)
    if scene.triangle_count == 0:
        raise InputError(f"scene {scene.name}: no triangles to build an acceleration structure over")
    if scene.triangle_count > structure.max_triangles:
        raise InputError(f"scene {scene.name}: {scene.triangle_count} triangles, more than the "
                         f"{structure.max_triangles} that {accel} node refs can address")
    params = params or BuildParams()
    # What cannot be built fails before any work: a leaf size the records cannot hold, two levels
    # of a scene that shares no mesh.
    structure.leaf_size(params)
    if two_level:
        require_shared(scene, structure)
    path = cache.cache_path(scene, accel, params, cache_dir, two_level=two_level)
    image = cache.load(path) if path.exists() else None
    if image is not None:
        return image
    with tqdm(total=scene.triangle_count, desc=f"build {accel}", unit="tri", file=sys.stderr,
              disable=not progress, leave=False) as bar:
        image = ACCELS[accel](scene, params, on_level=bar.update)
    cache.store(image, path)
    return image
