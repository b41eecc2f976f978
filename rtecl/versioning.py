"""The version of the model: what a simulated figure depends on besides its inputs.

A campaign's results carry it, so that a result computed by older code is never silently
reused (``rtecl reproduce --reuse-stale`` keeps such results on purpose and marks them).

It is the package version and a hash of every kernel source and every Python module of the
package except those that only present results (``PRESENTATION``): a new module counts as part
of the model until it is listed there, so forgetting to list one costs a re-run, never a stale
figure.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import rtecl

#: Modules (relative to the package's folders) that format, plot or orchestrate results without
#: changing a simulated figure; a name ending in / stands for every module below it.
PRESENTATION = frozenset({
    "rtecl/cli.py", "rtecl/study/", "rtecl/versioning.py", "rtecl/errors.py",
    # Which runtime runs the kernels and what a record says of it (the build options, which do
    # change figures, live in rtecl/opencl/probe.py, part of the model).
    "rtecl/provenance.py", "rtecl/opencl/__init__.py", "rtecl/opencl/icd.py", "rtecl/opencl/cpu.py",
})


def presentation(name: str) -> bool:
    """Whether source ``name`` (``rtecl/study/design.py``) only presents results."""
    return name in PRESENTATION or any(name.startswith(p) for p in PRESENTATION if p.endswith("/"))


def _sources() -> list[tuple[str, Path]]:
    """(name, path) of every source that makes up the model, in a fixed order."""
    import rtecl.host
    import rtecl.kernels

    roots = {"rtecl": Path(rtecl.__file__).parent, "host": Path(rtecl.host.__file__).parent,
             "kernels": Path(rtecl.kernels.__file__).parent}
    out = []
    for prefix, root in roots.items():
        for path in sorted(root.rglob("*")):
            if path.suffix not in (".py", ".cl", ".h") or "__pycache__" in path.parts:
                continue
            name = f"{prefix}/{path.relative_to(root).as_posix()}"
            if prefix == "rtecl" and any(path.is_relative_to(roots[k]) for k in ("host", "kernels")):
                continue  # installed (not editable), host/ and kernels/ sit inside rtecl/: named once
            if not presentation(name):
                out.append((name, path))
    return out


@functools.cache
def model_version() -> str:
    """``<package version>+<first 12 hex digits of the sources' hash>``."""
    h = hashlib.sha256()
    for name, path in _sources():
        h.update(name.encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return f"{rtecl.__version__}+{h.hexdigest()[:12]}"
