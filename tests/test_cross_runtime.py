"""Two OpenCL runtimes, one answer: the frames of ``cross_runtime.FRAMES`` give every counter,
every pixel and every functional hit bit for bit the same on every device that builds.

Three ways, by what the machine has:
- live, on every other device that builds (PoCL and Intel's CPU runtime where both build; a GPU);
- against PoCL under user-mode emulation of an older CPU, where PoCL cannot build natively (AMD
  family 26) and qemu-user is installed (``apt-get install qemu-user``);
- against PoCL's record (tests/data/cross_runtime_pocl.json), everywhere: a guard that also
  flags a change of the model's counters (re-record it then: cross_runtime.py's docstring).
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import cross_runtime
from rtecl.device import all_devices
from rtecl.opencl import icd
from rtecl.opencl.probe import is_pocl, probe

HERE = Path(__file__).resolve().parent
RECORD = HERE / "data" / "cross_runtime_pocl.json"
#: What qemu-user emulates: LLVM 14 knows it, and it has no AVX2 (cross_runtime.py's docstring).
EMULATED_CPU = "SandyBridge"


@pytest.fixture(scope="module")
def suite_outcomes(rt):
    """The frames on the suite's device, once per module."""
    return cross_runtime.outcomes(rt)


def test_every_runtime_gives_the_same_frames(rt, other_rt, suite_outcomes):
    diff = cross_runtime.differences(suite_outcomes, cross_runtime.outcomes(other_rt))
    assert not diff, f"{rt.label} against {other_rt.label}:\n" + "\n".join(diff[:20])


def test_frames_match_pocls_record(rt, suite_outcomes):
    rec = json.loads(RECORD.read_text())
    assert rec["frames"] == list(cross_runtime.FRAMES), "the frames changed: re-record (cross_runtime.py)"
    diff = cross_runtime.differences(rec["outcomes"], cross_runtime.compact(suite_outcomes))
    where = rec["provenance"]
    assert not diff, (f"{rt.label} against PoCL's record ({where['runtime']} on {where['cpu']}, model "
                      f"{rec['model_version']}; if the model's counters changed on purpose, re-record it):\n"
                      + "\n".join(diff[:20]))


def _native_pocl():
    """PoCL's devices here, and whether one of them builds natively."""
    pocl = [d for d in all_devices() if is_pocl(d)]
    return pocl, any(probe(d).ok for d in pocl)


def test_pocl_under_emulation_gives_the_same_frames(rt, suite_outcomes, tmp_path):
    pocl, builds = _native_pocl()
    if not pocl:
        pytest.skip("PoCL is not installed (pyopencl[pocl])")
    if builds:
        pytest.skip("PoCL builds natively here: test_every_runtime_gives_the_same_frames compares it live")
    qemu = shutil.which("qemu-x86_64")
    if qemu is None:
        pytest.skip(f"PoCL cannot build here ({probe(pocl[0]).reason}) and qemu-user is not installed "
                    f"(apt-get install qemu-user) to run it under emulation: compared with its record only")
    out = tmp_path / "pocl.json"
    # Intel's runtime does not run under qemu: the child gets the loader as the user set it.
    env = dict(icd.unregistered(os.environ), OPENBLAS_CORETYPE=EMULATED_CPU,
               POCL_CACHE_DIR=os.environ.get("POCL_CACHE_DIR", str(tmp_path / "pocl-cache")))
    env[icd.OPT_OUT] = "0"
    done = subprocess.run([qemu, "-cpu", EMULATED_CPU, sys.executable, str(HERE / "cross_runtime.py"),
                           "--device", "portable", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=1200)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    emulated = json.loads(out.read_text())
    assert emulated["provenance"]["platform"] == "Portable Computing Language"
    diff = cross_runtime.differences(emulated["outcomes"], cross_runtime.compact(suite_outcomes))
    assert not diff, f"PoCL under emulation against {rt.label}:\n" + "\n".join(diff[:20])
