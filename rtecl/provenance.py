"""Where a result was computed: the OpenCL platform and device with their versions, the host CPU
and the project's commit. Every ``rtecl simulate`` record and campaign line carries it; the
figures themselves do not depend on it (the counters are bit-identical across runtimes)."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

import pyopencl as cl

import rtecl
from rtecl.opencl.cpu import host_cpu
from rtecl.opencl.probe import runtime_label


@functools.cache
def commit() -> dict:
    """``{"commit": sha or None, "dirty": bool or None}`` of the git work tree rtecl is imported
    from (an editable install); None where rtecl is not a checkout (an installed wheel, or a
    folder of some other repository)."""
    here = Path(rtecl.__file__).resolve().parent

    def git(*args):
        return subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True, timeout=10)

    try:
        top = git("rev-parse", "--show-toplevel")
        if top.returncode != 0 or Path(top.stdout.strip()).resolve() / "rtecl" != here:
            return {"commit": None, "dirty": None}
        sha = git("rev-parse", "HEAD").stdout.strip() or None
        dirty = bool(git("status", "--porcelain", "--untracked-files=no").stdout.strip())
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": sha, "dirty": dirty}


def provenance(dev: cl.Device) -> dict:
    """The record's ``provenance`` field for a run on ``dev``."""
    return {
        "platform": dev.platform.name.strip(), "platform_version": dev.platform.version.strip(),
        "device": dev.name.strip(), "device_version": dev.version.strip(),
        "driver_version": dev.driver_version.strip(), "runtime": runtime_label(dev),
        "cpu": host_cpu().short(), "rtecl_version": rtecl.__version__, **commit(),
    }


def describe(prov: dict) -> str:
    """One line naming a provenance, for tables.md."""
    sha = prov.get("commit")
    where = f"commit {sha[:12]}{' with uncommitted changes' if prov.get('dirty') else ''}" if sha else "no commit"
    return (f"{prov['device']} [{prov['platform']}], {prov['platform_version']}, driver {prov['driver_version']}; "
            f"host CPU {prov['cpu']}; rtecl {prov['rtecl_version']}, {where}")
