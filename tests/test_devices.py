"""Two OpenCL devices give bit-identical counters: PoCL's pthread and basic drivers (two
devices with different compilers' work-group handling) stand in for a CPU and a GPU here,
through benchmarks/gpu_check.py, the script that compares a GPU with the CPU runtimes."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rtecl.device import all_devices
from rtecl.opencl import icd
from rtecl.opencl.probe import is_pocl, probe

REPO = Path(__file__).resolve().parents[1]


def test_gpu_check_counters_identical_on_two_devices():
    pocl = [d for d in all_devices() if is_pocl(d)]
    if not pocl or not probe(pocl[0]).ok:
        pytest.skip("PoCL's pthread and basic drivers cannot be compared here: "
                    + (probe(pocl[0]).reason if pocl else "PoCL is not installed"))
    # PoCL alone (without rtecl's registration of Intel's runtime), as two devices: 0 and 1.
    env = dict(icd.unregistered(os.environ), POCL_DEVICES="pthread basic", RTECL_EXTRA_ICD="0")
    out = subprocess.run([sys.executable, str(REPO / "benchmarks" / "gpu_check.py"), "--scene", "room",
                          "--width", "32", "--spp", "2", "--devices", "0,1"],
                         capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "basic-" in out.stdout and "pthread-" in out.stdout
    assert "bit-identical" in out.stdout and "DIFFER" not in out.stdout
