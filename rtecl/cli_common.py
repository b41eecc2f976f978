"""What the ``rtecl`` commands share: building a scene's structure from the builders' options, the
build cache's check, and reading a ray file."""

from __future__ import annotations

from rtecl.errors import InputError
from rtecl.outputs import check_output_folder


def build_params(bins, leaf_size, vertex_layout="copies", extra=None, split=None):
    """BuildParams from the builders' options (None: the default), over ``extra`` (a preset's)."""
    from rtecl.accel.params import BuildParams

    kw = {**(extra or {}), "vertex_layout": vertex_layout}
    if split is not None:
        kw["split"] = split
    if bins is not None:
        kw["bins"] = bins
    if leaf_size is not None:
        kw["max_leaf_size"] = leaf_size
    return BuildParams(**kw)


def accel_name(accel, two_level):
    """``accel``, or with ``two_level`` its two-level variant."""
    from rtecl.accel import STRUCTURES, two_level_name

    if two_level and accel not in STRUCTURES:
        raise InputError(f"--two-level: {accel!r} is two-level already (with --two-level give one of "
                         f"{', '.join(STRUCTURES)})")
    return two_level_name(accel) if two_level else accel


def build_image(scene, accel, bins, leaf_size, cache_dir, progress=True, two_level=False, vertex_layout="copies",
                extra=None, split=None):
    """The built (or cached) structure ``accel`` of ``scene`` from the builders' options."""
    from rtecl.accel import build

    return build(scene, accel_name(accel, two_level), build_params(bins, leaf_size, vertex_layout, extra, split),
                 cache_dir=cache_dir, progress=progress)


def check_cache_dir(cache_dir):
    """The build cache's folder must be writable before a build is spent on it."""
    from rtecl.accel.cache import cache_folder

    check_output_folder(cache_folder(cache_dir), "--cache-dir" if cache_dir else "the build cache (RTECL_CACHE)")


def load_rays(path):
    """The rays of a .npy file, checked as ``rtecl trace`` checks them (``--rays``)."""
    import numpy as np

    try:
        rays = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:  # EOFError: an empty file (click would abort on it)
        raise InputError(f"--rays {path}: cannot read rays as a .npy array: {str(e) or type(e).__name__}") from None
    if not isinstance(rays, np.ndarray):
        raise InputError(f"{path}: expected a single .npy array, got an archive")
    from rtecl.trace import validate_rays

    return validate_rays(rays, source=str(path))
