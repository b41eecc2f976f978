"""Intel's OpenCL CPU runtime, registered with the ICD loader by rtecl itself.

PyPI's PoCL (LLVM 14) builds no kernel on CPUs that LLVM 14 does not know (AMD family 26, Zen 5:
``error: unknown target CPU 'generic'``). On x86-64 Linux rtecl therefore also depends on Intel's
CPU runtime (``intel-opencl-rt``), which runs on any x86-64 CPU. Its wheel installs an ``.icd``
file naming a placeholder path (``/opt/anaconda1anaconda2anaconda3/lib/libintelocl.so``), so the
loader never finds it by itself: ``register`` adds the installed library to ``OCL_ICD_FILENAMES``
before the first OpenCL call (``import rtecl`` does it). Both loaders (ocl-icd, which PyPI's
pyopencl bundles, and Khronos') load the files listed there in addition to the vendor folder, so
registering adds a platform and hides none.

Nothing the user set is replaced: an ``OCL_ICD_FILENAMES`` of the user's own keeps its entries in
front; a runtime the loader already finds (an ``.icd`` file naming an existing ``libintelocl.so``
in the vendor folder) is not added twice; ``RTECL_EXTRA_ICD=0`` leaves the environment exactly as
the user set it. Only the standard library is used here: this runs at ``import rtecl``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

#: The environment variable that turns registration off (0, false, no or off).
OPT_OUT = "RTECL_EXTRA_ICD"
#: Where rtecl notes the library it added, so that child processes (campaign workers, tests'
#: subprocesses) neither add it twice nor take it for the user's own entry.
ADDED = "RTECL_ADDED_ICD"
#: The distribution that ships the runtime, and its library's file name.
INTEL_DIST, INTEL_LIBRARY = "intel-opencl-rt", "libintelocl.so"
#: The loader's vendor folder when OCL_ICD_VENDORS is not set.
DEFAULT_VENDORS = Path("/etc/OpenCL/vendors")


@dataclasses.dataclass(frozen=True)
class Registration:
    """What ``register`` found and did: ``library`` the runtime it found (None: not installed),
    ``added`` whether this process's environment gained it, ``why`` a phrase saying why not."""

    library: Path | None
    added: bool
    why: str

    def line(self) -> str:
        """One line for ``rtecl devices``."""
        if self.added:
            return f"Intel's CPU runtime: {self.library}, registered by rtecl ({OPT_OUT}=0 leaves the loader as you set it)"
        return f"Intel's CPU runtime: {self.why}"


def opted_out(environ=os.environ) -> bool:
    """Whether the user turned registration off."""
    return environ.get(OPT_OUT, "1").strip().lower() in ("0", "false", "no", "off")


def intel_library() -> Path | None:
    """The installed ``libintelocl.so`` of ``intel-opencl-rt`` (a wheel's data file: in the
    environment's ``lib/``, or the user scheme's for ``pip install --user``), or None. Those two
    places are looked at first: importing importlib.metadata alone takes 40 ms."""
    import site
    import sysconfig

    for base in (sysconfig.get_paths()["data"], site.getuserbase()):
        path = Path(base) / "lib" / INTEL_LIBRARY
        if path.is_file():
            return path.resolve()
    import importlib.metadata as md

    try:
        files = md.distribution(INTEL_DIST).files or []
    except md.PackageNotFoundError:
        return None
    for f in files:
        if f.name == INTEL_LIBRARY:
            path = Path(f.locate()).resolve()
            if path.is_file():
                return path
    return None


def split_filenames(value: str | None) -> list[str]:
    """The entries of an ``OCL_ICD_FILENAMES`` value (colon-separated, as both loaders read it)."""
    return [p for p in (value or "").split(os.pathsep) if p.strip()]


def vendor_icds(environ=os.environ) -> list[Path]:
    """The ``.icd`` files the loader reads: those of ``OCL_ICD_VENDORS`` (a folder, or one file)
    if set, else of /etc/OpenCL/vendors."""
    where = Path(environ["OCL_ICD_VENDORS"]) if environ.get("OCL_ICD_VENDORS") else DEFAULT_VENDORS
    if where.is_file():
        return [where]
    try:
        return sorted(p for p in where.iterdir() if p.suffix == ".icd")
    except OSError:
        return []


def _loader_finds(library: Path, environ) -> bool:
    """Whether the loader already loads ``library``'s runtime: listed in OCL_ICD_FILENAMES, or
    an ``.icd`` file of the vendor folder names an existing library of that name."""
    for entry in split_filenames(environ.get("OCL_ICD_FILENAMES")):
        if os.path.basename(entry) == library.name and Path(entry).exists():
            return True
    for icd in vendor_icds(environ):
        try:
            named = icd.read_text(errors="replace").strip()
        except OSError:
            continue
        if os.path.basename(named) == library.name and Path(named).is_absolute() and Path(named).exists():
            return True
    return False


def register(environ=os.environ) -> Registration:
    """Add Intel's CPU runtime to ``OCL_ICD_FILENAMES`` in ``environ`` unless the user opted out,
    it is not installed, or the loader finds it already. Call it before the first OpenCL call
    of the process: the loader reads its environment once."""
    if opted_out(environ):
        return Registration(None, False, f"not registered ({OPT_OUT}={environ[OPT_OUT]})")
    library = intel_library()
    if library is None:
        return Registration(None, False, f"not installed (pip install {INTEL_DIST} intel-cmplr-lib-rt, "
                                         "x86-64 Linux only)")
    if environ.get(ADDED) == str(library) and str(library) in split_filenames(environ.get("OCL_ICD_FILENAMES")):
        return Registration(library, True, "registered by rtecl")
    if _loader_finds(library, environ):
        return Registration(library, False, f"{library}, found by the loader as you set it")
    entries = split_filenames(environ.get("OCL_ICD_FILENAMES")) + [str(library)]
    environ["OCL_ICD_FILENAMES"] = os.pathsep.join(entries)
    environ[ADDED] = str(library)
    return Registration(library, True, "registered by rtecl")


def user_filenames(environ=os.environ) -> list[str]:
    """The entries of OCL_ICD_FILENAMES that the user set (without the one rtecl added)."""
    ours = environ.get(ADDED)
    return [e for e in split_filenames(environ.get("OCL_ICD_FILENAMES")) if e != ours]


def missing_filenames(environ=os.environ) -> list[str]:
    """The user's OCL_ICD_FILENAMES entries that name a path which does not exist (the loaders
    skip them without a word). A bare library name is looked up by the dynamic linker and not
    checked here."""
    return [e for e in user_filenames(environ) if os.sep in e and not Path(e).exists()]


def unregistered(environ=os.environ) -> dict:
    """A copy of ``environ`` without what ``register`` added: the loader's environment as the
    user set it, for a child process that must not load Intel's runtime."""
    env = dict(environ)
    user = user_filenames(environ)
    if user:
        env["OCL_ICD_FILENAMES"] = os.pathsep.join(user)
    else:
        env.pop("OCL_ICD_FILENAMES", None)
    env.pop(ADDED, None)
    return env
