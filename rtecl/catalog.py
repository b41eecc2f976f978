"""Scene names to scenes: built-ins, files found through ``RTECL_SCENES``, file paths; with a cache.

Resolution order of ``load_scene(spec)``:
1. None: the default built-in (``procedural.DEFAULT_SCENE``).
2. A built-in name, optionally with a size: ``room``, ``room:0.05``.
3. ``NAME.obj``, ``.ply``, ``.glb``, ``.gltf`` and each with ``.gz``, in every folder of
   ``RTECL_SCENES`` (``os.pathsep`` separated), folder by folder in order.
4. A file path.
Parsed files are cached as npz under ``cache_dir()/scenes``, keyed by absolute path, size and
mtime, so a big file is parsed once.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from rtecl.errors import InputError
from rtecl.loaders import SUFFIXES, load_mesh_file, split_suffix
from rtecl.procedural import BUILTIN_SCENES, DEFAULT_SCENE
from rtecl.scene import Instance, Scene

_CACHE_VERSION = 2  # bump when the loader's output for the same file changes


def cache_dir() -> Path:
    """The folder for rtecl's caches: ``$RTECL_CACHE``, else the platform's user cache folder."""
    env = os.environ.get("RTECL_CACHE")
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("rtecl"))


def scene_folders() -> list[Path]:
    """The folders of ``RTECL_SCENES``, in search order."""
    return [Path(p) for p in os.environ.get("RTECL_SCENES", "").split(os.pathsep) if p]


def scene_names_available() -> list[str]:
    """Built-in names, then the scene files found in ``RTECL_SCENES`` (by name, first folder wins)."""
    names = list(BUILTIN_SCENES)
    for folder in scene_folders():
        if folder.is_dir():
            for f in sorted(folder.iterdir()):
                parts = split_suffix(f)
                if parts and f.is_file() and parts[0] not in names:
                    names.append(parts[0])
    return names


def load_scene(spec: str | None) -> Scene:
    """The scene named by ``spec`` (see the module docstring for the resolution order)."""
    if spec is None:
        return BUILTIN_SCENES[DEFAULT_SCENE]()
    base, sep, size_text = spec.partition(":")
    if base in BUILTIN_SCENES:
        if not sep:
            return BUILTIN_SCENES[base]()
        try:
            size = float(size_text)
        except ValueError:
            raise InputError(f"scene {spec!r}: size {size_text!r} is not a number") from None
        if not (np.isfinite(size) and size > 0):
            raise InputError(f"scene {spec!r}: size {size_text!r} must be a positive number")
        return BUILTIN_SCENES[base](size)
    path = find_scene_file(spec)
    if path is None:
        if split_suffix(spec) is not None or os.sep in spec or "/" in spec or Path(spec).exists():
            path = Path(spec)  # meant as a file: load_mesh_file says what is wrong with it
        else:
            folders = ", ".join(str(f) for f in scene_folders()) or "none (RTECL_SCENES is not set)"
            raise InputError(f"{spec}: no such scene or file (built-in scenes: {', '.join(BUILTIN_SCENES)}; "
                             f"RTECL_SCENES folders searched: {folders})")
    return load_cached(path)


def find_scene_file(spec: str) -> Path | None:
    """The file that ``spec`` names: a scene in an ``RTECL_SCENES`` folder, else a path; None if absent."""
    if os.sep not in spec and "/" not in spec:
        for folder in scene_folders():
            for suffix in SUFFIXES:
                candidate = folder / f"{spec}{suffix}"
                if candidate.is_file():
                    return candidate
    path = Path(spec).expanduser()
    return path if path.is_file() else None


def load_cached(path: str | Path) -> Scene:
    """``load_mesh_file(path)`` through the npz cache (a broken cache entry is simply rebuilt)."""
    path = Path(path)
    parts = split_suffix(path)
    if parts is None or not path.is_file():
        return load_mesh_file(path)  # raises the unknown-format or missing-file error
    path = path.resolve()
    st = path.stat()
    key = hashlib.sha256(f"{_CACHE_VERSION}|{path}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()[:32]
    entry = cache_dir() / "scenes" / f"{parts[0]}-{key}.npz"
    if entry.is_file():
        try:
            return _read_entry(entry)
        except (OSError, ValueError, KeyError):
            pass
    scene = load_mesh_file(path)
    _write_entry(entry, scene)
    return scene


def _write_entry(entry: Path, scene: Scene) -> None:
    inst = scene.instances
    arrays = dict(
        triangles=scene.triangles,
        prim_ids=scene.prim_ids,
        meta=np.array([scene.input_triangles, scene.dropped_degenerate], np.int64),
        strings=np.array([scene.name, scene.source] + [i.mesh for i in inst], dtype=str),
        transforms=np.array([i.transform for i in inst], np.float64).reshape(-1, 4, 4),
        ranges=np.array([(i.first, i.count) for i in inst], np.int64).reshape(-1, 2),
        object_names=np.array(list(scene.objects), dtype=str),
        object_counts=np.array([len(t) for t in scene.objects.values()], np.int64),
        object_triangles=(np.concatenate(list(scene.objects.values())) if scene.objects
                          else np.zeros((0, 3, 3), np.float32)),
    )
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        tmp = entry.with_name(f"{entry.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, entry)  # atomic: a concurrent reader never sees half a file
    except OSError:
        pass  # the cache is an optimisation; a read-only cache folder must not fail a run


def _read_entry(entry: Path) -> Scene:
    with np.load(entry, allow_pickle=False) as z:
        strings = [str(s) for s in z["strings"]]
        instances = tuple(
            Instance(mesh=m, transform=t, first=int(r[0]), count=int(r[1]))
            for m, t, r in zip(strings[2:], z["transforms"], z["ranges"])
        )
        input_triangles, dropped = (int(v) for v in z["meta"])
        parts = np.split(z["object_triangles"], np.cumsum(z["object_counts"])[:-1]) if len(z["object_counts"]) else []
        objects = {str(n): t for n, t in zip(z["object_names"], parts)}
        return Scene(name=strings[0], source=strings[1], triangles=z["triangles"], prim_ids=z["prim_ids"],
                     input_triangles=input_triangles, dropped_degenerate=dropped, instances=instances,
                     objects=objects)
