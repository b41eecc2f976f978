"""On-disk cache of built images, keyed by scene content, structure, parameters and layout."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from rtecl import catalog
from rtecl.accel.image import AccelImage

#: Bump whenever the bytes a builder emits change for the same input (record layouts, node order,
#: builder algorithm), so that stale cached images are never reused.
LAYOUT_VERSION = 4


def cache_folder(cache_dir=None) -> Path:
    """``cache_dir``, else ``catalog.cache_dir()``; builds go in ``builds/``."""
    return (Path(cache_dir) if cache_dir else catalog.cache_dir()) / "builds"


def _instances_digest(scene) -> str:
    """Content hash of the instances and their object-space meshes (a two-level build's input
    besides the flattened triangles)."""
    h = hashlib.sha256()
    for inst in scene.instances:
        h.update(f"{inst.mesh}\0{inst.first}\0{inst.count}\0".encode())
        h.update(np.ascontiguousarray(inst.transform, np.float64).tobytes())
    for name in sorted(scene.objects):
        h.update(name.encode() + b"\0")
        h.update(np.ascontiguousarray(scene.objects[name]).tobytes())
    return h.hexdigest()


def cache_path(scene, accel: str, params, cache_dir=None, two_level: bool = False) -> Path:
    """Where the image of ``scene`` built as ``accel`` with ``params`` is cached (a two-level
    image's key includes the instances)."""
    h = hashlib.sha256()
    parts = [scene.digest(), accel, json.dumps(params.as_dict(), sort_keys=True), str(LAYOUT_VERSION)]
    if two_level:
        parts.append(_instances_digest(scene))
    for part in parts:
        h.update(part.encode())
        h.update(b"\0")
    return cache_folder(cache_dir) / f"{accel}-{h.hexdigest()}.npz"


def load(path: Path) -> AccelImage | None:
    """The cached image at ``path``; None if absent or unreadable (it is then rebuilt)."""
    try:
        return AccelImage.load(path)
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile):
        return None


def store(image: AccelImage, path: Path) -> None:
    """Write ``image`` to ``path`` atomically, so concurrent readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            image.save(f)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
