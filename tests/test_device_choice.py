"""Which device runs: Intel's CPU runtime registered with the loader without replacing what the
user set, devices that cannot build known (with the driver's reason) rather than fatal, the
default order, and one line (never a traceback) for every way a device can be wrong."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pyopencl as cl
import pytest

import rtecl.device as D
from rtecl.cli import main
from rtecl.errors import DeviceError, InternalError
from rtecl.opencl import icd
from rtecl.opencl import probe as P
from test_cli import run

INTEL = icd.intel_library()
needs_intel = pytest.mark.skipif(INTEL is None, reason="Intel's CPU runtime is not installed (x86-64 Linux only)")


def one_line(code, err, status=2):
    """The one line of ``err`` that is not a (cleared) progress bar."""
    lines = [t for ln in err.split("\n") if (t := ln.split("\r")[-1]).strip()]
    assert code == status and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def rtecl_cmd(*args, env=None):
    """``rtecl ARGS`` in a fresh process (the loader reads its environment once per process)."""
    return subprocess.run([sys.executable, "-m", "rtecl.cli", *args], capture_output=True, text=True,
                          env=env, timeout=300)


def clean_env(**set_):
    """This process's environment without rtecl's registration, plus ``set_``."""
    return dict(icd.unregistered(os.environ), **set_)


# --- registering Intel's CPU runtime -------------------------------------------------------------

@needs_intel
def test_registration_adds_the_runtime_after_the_users_own_entries(tmp_path):
    env = {"OCL_ICD_FILENAMES": "/opt/vendor/libmine.so", "OCL_ICD_VENDORS": str(tmp_path)}
    reg = icd.register(env)
    assert reg.added and env["OCL_ICD_FILENAMES"] == f"/opt/vendor/libmine.so:{INTEL}"
    assert env["OCL_ICD_VENDORS"] == str(tmp_path)  # never replaced
    assert icd.register(env).added and env["OCL_ICD_FILENAMES"].count(str(INTEL)) == 1  # idempotent
    assert icd.user_filenames(env) == ["/opt/vendor/libmine.so"]
    assert icd.unregistered(env) == {"OCL_ICD_FILENAMES": "/opt/vendor/libmine.so", "OCL_ICD_VENDORS": str(tmp_path)}


@needs_intel
def test_registration_leaves_a_loader_that_finds_the_runtime_already(tmp_path):
    (tmp_path / "intel.icd").write_text(f"{INTEL}\n")
    env = {"OCL_ICD_VENDORS": str(tmp_path)}
    reg = icd.register(env)
    assert not reg.added and env == {"OCL_ICD_VENDORS": str(tmp_path)}
    # The wheel's own .icd names a placeholder that does not exist: that is no registration.
    (tmp_path / "intel.icd").write_text("/opt/anaconda1anaconda2anaconda3/lib/libintelocl.so\n")
    assert icd.register(env).added


def test_opting_out_leaves_the_environment_exactly_as_set():
    env = {"RTECL_EXTRA_ICD": "0", "OCL_ICD_FILENAMES": "/x/liby.so"}
    assert not icd.register(env).added and env == {"RTECL_EXTRA_ICD": "0", "OCL_ICD_FILENAMES": "/x/liby.so"}


@needs_intel
def test_import_registers_before_the_first_opencl_call_and_the_opt_out_holds():
    probe = ("import os, rtecl, pyopencl as cl; print(os.environ.get('OCL_ICD_FILENAMES', '')); "
             "print(sorted({p.name for p in cl.get_platforms()}))")
    on = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=clean_env(), timeout=120)
    assert str(INTEL) in on.stdout and "Intel(R) OpenCL" in on.stdout, on.stderr
    off = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         env=clean_env(RTECL_EXTRA_ICD="0"), timeout=120)
    assert str(INTEL) not in off.stdout and "Intel(R) OpenCL" not in off.stdout, off.stderr


# --- probing ---------------------------------------------------------------------------------------

def test_first_error_reads_a_real_pocl_log():
    # PoCL 3.0-rc2 on an AMD family 26 CPU, as pyopencl words it.
    message = ("clBuildProgram failed: BUILD_PROGRAM_FAILURE - clBuildProgram failed: BUILD_PROGRAM_FAILURE\n\n"
               "Build on <pyopencl.Device 'pthread-AMD EPYC' on 'Portable Computing Language' at 0x1>:\n\n"
               "error: unknown target CPU 'generic'\nDevice pthread-AMD EPYC failed to build the program\n\n"
               "(options: -I/k -cl-std=CL1.2 -DX=1)")
    assert P.first_error(message) == "error: unknown target CPU 'generic'"


def test_a_failing_probe_build_is_known_with_its_first_error(rt, monkeypatch):
    monkeypatch.setattr(P, "PROBE_SOURCE", P.PROBE_SOURCE + "\n#error unknown target CPU 'generic'\n")
    found, keep = P._run_probe(rt.device)
    assert not found.ok and keep and "unknown target CPU 'generic'" in found.reason
    assert "\n" not in found.reason and found.reason.startswith(P.runtime_label(rt.device))
    if P.is_pocl(rt.device):
        assert "LLVM 14 cannot target it" in found.reason or "LLVM" in found.reason


def test_pocl_that_cannot_target_the_cpu_says_why():
    pocl = [d for d in D.all_devices() if P.is_pocl(d) and not P.probe(d).ok]
    if not pocl:
        pytest.skip("PoCL builds here (or is absent): its failure on an unknown CPU cannot be seen")
    reason = P.probe(pocl[0]).reason
    assert "family" in reason and "cannot target it" in reason and "unknown target CPU" in reason


def test_probe_outcomes_are_cached_on_disk_per_driver_and_cpu(rt, tmp_path):
    env = clean_env(RTECL_CACHE=str(tmp_path))
    first = rtecl_cmd("devices", env=env)
    assert first.returncode == 0, first.stderr
    cached = sorted((tmp_path / "devices").glob("probe-*.json"))
    assert cached and all(json.loads(p.read_text())["ok"] in (True, False) for p in cached)
    # The cache is what a second process reads: forge the default device's entry.
    key = P._cache_path(rt.device).name
    forged = tmp_path / "devices" / key
    assert forged.exists()
    forged.write_text(json.dumps({"ok": False, "reason": "forged: read from the cache"}))
    again = rtecl_cmd("devices", env=env)
    assert "cannot build: forged: read from the cache" in again.stdout


# --- the default order -----------------------------------------------------------------------------

class FakePlatform:
    def __init__(self, name):
        self.name, self.version = name, "OpenCL 3.0"


class FakeDevice:
    """What default_rank and the messages read of a device."""

    def __init__(self, name, platform, kind, ptr):
        self.name, self.platform, self.type, self.vendor, self.int_ptr = name, FakePlatform(platform), kind, "", ptr
        self.driver_version = "1.0"


def test_default_is_the_first_that_builds_gpu_then_pocl_then_intel(monkeypatch):
    C, G = cl.device_type.CPU, cl.device_type.GPU
    intel = FakeDevice("CPU", "Intel(R) OpenCL", C, 1)
    pocl = FakeDevice("pthread-CPU", "Portable Computing Language", C, 2)
    oclgrind = FakeDevice("Oclgrind Simulator", "Oclgrind", G, 3)
    gpu = FakeDevice("GPU", "NVIDIA CUDA", G, 4)
    builds = {1: True, 2: True, 3: True, 4: True}
    monkeypatch.setattr(D, "probe", lambda d: P.Probe(builds[d.int_ptr], "" if builds[d.int_ptr] else "no"))
    devs = [intel, pocl, oclgrind, gpu]
    assert D.default_device(devs) is gpu
    builds[4] = False
    assert D.default_device(devs) is pocl
    builds[2] = False
    assert D.default_device(devs) is intel  # never the emulator, though it builds and says GPU
    builds[1] = False
    with pytest.raises(DeviceError, match="no OpenCL device here can build.*Oclgrind.*emulator, never the default"):
        D.default_device(devs)


# --- bad input: one line each, naming what was asked, what is there and what to do -----------------

def test_device_naming_one_that_cannot_build(rt, tmp_path):
    # The probe's verdict on the suite's device, forged in the cache a fresh process reads.
    devs = D.all_devices()
    i = next(i for i, d in enumerate(devs) if d.int_ptr == rt.device.int_ptr)
    entry = tmp_path / "devices" / P._cache_path(rt.device).name
    entry.parent.mkdir(parents=True)
    entry.write_text(json.dumps({"ok": False, "reason": "PoCL 3.0-rc2: LLVM 14 cannot target it"}))
    done = rtecl_cmd("simulate", "--scene", "tiny", "--device", str(i), env=clean_env(RTECL_CACHE=str(tmp_path)))
    line = one_line(done.returncode, done.stderr)
    assert (f"--device {i}: {D.label(rt.device)} cannot build rtecl's kernels (PoCL 3.0-rc2: LLVM 14 cannot "
            f"target it); devices that work: ") in line


def test_device_naming_pocl_where_it_cannot_build(capsys):
    if not any(P.is_pocl(d) and not P.probe(d).ok for d in D.all_devices()):
        pytest.skip("PoCL builds here (or is absent)")
    code, _, err = run(capsys, "simulate", "--scene", "tiny", "--device", "portable")
    line = one_line(code, err)
    assert "cannot build rtecl's kernels (PoCL" in line and "devices that work: " in line


def test_device_naming_no_device(capsys):
    code, _, err = run(capsys, "simulate", "--device", "no-such-gpu")
    line = one_line(code, err)
    assert "--device 'no-such-gpu': no device matches (devices: 0:" in line and "rtecl devices" in line


def test_icd_filenames_naming_a_missing_file(tmp_path):
    done = rtecl_cmd("devices", env=clean_env(OCL_ICD_FILENAMES=str(tmp_path / "libnothere.so")))
    line = one_line(done.returncode, done.stderr)
    assert f"OCL_ICD_FILENAMES names {tmp_path / 'libnothere.so'}, which does not exist" in line
    assert "devices found without it: 0:" in line and "correct the path" in line


def test_no_device_at_all(tmp_path):
    # No vendor folder, rtecl's registration off, and PoCL told to open no device.
    done = rtecl_cmd("simulate", env=clean_env(OCL_ICD_VENDORS=str(tmp_path), RTECL_EXTRA_ICD="0",
                                               POCL_DEVICES="none"))
    line = one_line(done.returncode, done.stderr)
    # (An emulator bundled with pyopencl, Oclgrind, may remain: it is never used by default.)
    assert "the OpenCL platforms here have no device" in line or "no OpenCL device here can build" in line
    assert "RTECL_EXTRA_ICD=0 keeps rtecl from registering it" in line or "install" in line


def test_no_platform_at_all(capsys, monkeypatch):
    def none():
        raise cl.LogicError(cl._cl._ErrorRecord(msg="clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR", code=-1001,
                                                routine="clGetPlatformIDs"))

    monkeypatch.setattr(cl, "get_platforms", none)
    code, _, err = run(capsys, "devices")
    line = one_line(code, err)
    assert "no OpenCL platform found" in line and "PLATFORM_NOT_FOUND_KHR" in line and "install" in line


def test_a_kernel_that_fails_to_build_is_one_line_and_the_log_is_kept(rt, tmp_path, monkeypatch):
    (tmp_path / "broken.cl").write_text("__kernel void k(__global float *x) { x[0] = undeclared; }\n")
    monkeypatch.setattr(D, "KERNEL_DIR", tmp_path)
    with pytest.raises(DeviceError) as e:
        rt.program("broken.cl")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"kernels/broken.cl: build failed on {rt.label}: ")
    assert "undeclared" in msg and "-cl-std" not in msg  # the first error, not the option list
    log = Path(msg.split("(full log: ")[1].rstrip(")"))
    assert "undeclared" in log.read_text() and "(options:" in log.read_text()


def test_a_kernel_that_cannot_be_created_is_one_line(rt):
    with pytest.raises(DeviceError, match=r"kernel 'no_such_kernel' cannot be created on .*INVALID_KERNEL_NAME"):
        rt.kernel("trace.cl", "no_such_kernel", (("ACCEL", "1"), ("VERTEX_LAYOUT", "0"), ("INSTANCES", "0"),
                                                  ("STACK_SIZE", "32"), ("PACKET", "1"), ("ANY_HIT", "0")))


# --- errors at run time ----------------------------------------------------------------------------

def test_an_opencl_error_during_a_run_is_one_line_naming_device_and_step(capsys, monkeypatch):
    from rtecl.engine.engine import Engine

    def killed(self, *a, **k):
        raise cl.RuntimeError(cl._cl._ErrorRecord(msg="clFinish failed: OUT_OF_RESOURCES", code=-5, routine="clFinish"))

    monkeypatch.setattr(Engine, "finish", killed)
    code, _, err = run(capsys, "simulate", "--scene", "tiny", "--width", "4", "--spp", "1")
    line = one_line(code, err)
    assert line.startswith("rtecl: error: OpenCL error on ") and "in killed (test_device_choice.py:" not in line
    assert "OUT_OF_RESOURCES" in line and "frame.py" in line
    assert any(rt.label in line for rt in D.ACTIVE)


def test_an_internal_error_is_a_bug_with_status_3_and_a_traceback_on_request(capsys, monkeypatch):
    import rtecl.engine.simulation as E

    def broken(*a, **k):
        raise InternalError("treelet pool: 3 free records found, but 4 less 0 in use should be free")

    monkeypatch.setattr(E, "run_frame", broken)
    code, _, err = run(capsys, "simulate", "--scene", "tiny", "--width", "4", "--spp", "1")
    line = one_line(code, err, status=3)
    assert line.startswith("rtecl: internal error (a bug in rtecl, please report it): internal consistency "
                           "check failed: treelet pool") and "RTECL_DEBUG=1" in line
    monkeypatch.setenv("RTECL_DEBUG", "1")
    with pytest.raises(InternalError):
        main(["simulate", "--scene", "tiny", "--width", "4", "--spp", "1"])


def test_devices_lists_every_device_with_its_status(capsys):
    code, out, _ = run(capsys, "devices")
    lines = out.splitlines()
    assert code == 0 and sum("(default)" in ln for ln in lines) == 1
    devs = D.all_devices()
    for i, d in enumerate(devs):
        ln = next(ln for ln in lines if ln.startswith(f"{i}: "))
        assert D.label(d) in ln and ("cannot build: " in ln) == (not P.probe(d).ok)
    assert lines[-1].startswith("Intel's CPU runtime: ")


def test_an_emulator_is_never_the_default_and_its_failed_kernel_is_one_line():
    grind = [i for i, d in enumerate(D.all_devices()) if "oclgrind" in d.platform.name.lower()]
    if not grind:
        pytest.skip("Oclgrind is not installed (pyopencl[oclgrind])")
    listing = rtecl_cmd("devices")
    line = next(ln for ln in listing.stdout.splitlines() if ln.startswith(f"{grind[0]}: "))
    assert "emulator: never the default" in line and "(default)" not in line
    done = rtecl_cmd("simulate", "--scene", "tiny", "--width", "4", "--spp", "1", "--device", str(grind[0]))
    line = one_line(done.returncode, done.stderr)
    assert "kernels/engine.cl: kernel 'engine_run' cannot be created on Oclgrind Simulator" in line
    assert "INVALID_KERNEL_NAME" in line


def test_where_intels_runtime_cannot_be_had_the_error_says_what_to_install(monkeypatch):
    import platform

    monkeypatch.setattr(platform, "machine", lambda: "aarch64")
    hint = D._install_hint()
    assert "Intel's CPU runtime is not on PyPI for linux aarch64" in hint and "pyopencl[pocl]" in hint
    monkeypatch.setattr(platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(icd, "opted_out", lambda environ=None: False)
    assert "intel-opencl-rt intel-cmplr-lib-rt" in D._install_hint()
