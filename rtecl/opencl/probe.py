"""Which OpenCL devices can build rtecl's kernels, and why not where they cannot.

A device is probed once per process: a tiny kernel is built with the options the real kernels get
and run, and its float32 division and square root must round as IEEE-754 does (the kernels'
hits are compared with numpy's bit for bit). The outcome of the build is kept on disk under the
cache folder, keyed by everything that decides it: the probe's source and options, the platform
and device names and versions (PoCL's platform version names its LLVM), the driver version and
the host CPU's vendor, family and model (what a CPU runtime compiles for).

Emulators (Oclgrind reports itself a GPU; Intel's FPGA emulator an accelerator) are never the
default: a tiny kernel builds there, the engine does not.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re

import numpy as np
import pyopencl as cl

from rtecl.opencl.cpu import host_cpu

#: The options every kernel is built with (rtecl.device adds defines and include paths).
#: Correctly rounded division keeps the kernels bit-exact against the numpy references.
BUILD_OPTIONS = ("-cl-std=CL1.2", "-cl-fp32-correctly-rounded-divide-sqrt")

PROBE_SOURCE = """
#pragma OPENCL FP_CONTRACT OFF
__kernel void rtecl_probe(__global const float *x, __global float *out)
{
    const uint i = get_global_id(0);
    out[i] = sqrt(x[i]) / (x[i] + 3.0f);
}
"""
#: Bump when the probe or what its cached outcome means changes.
PROBE_VERSION = 1
PROBE_ITEMS = 64

#: Names that mark an emulator, whatever device type it reports.
EMULATOR_NAMES = ("oclgrind", "emulat")


@dataclasses.dataclass(frozen=True)
class Probe:
    """``ok``: rtecl's kernels can run here; else ``reason``, one line from the driver."""

    ok: bool
    reason: str = ""


def is_emulator(dev: cl.Device) -> bool:
    """Whether ``dev`` emulates a device in software (never the default)."""
    names = f"{dev.name} {dev.platform.name} {dev.vendor}".lower()
    return any(n in names for n in EMULATOR_NAMES) or bool(dev.type & cl.device_type.ACCELERATOR)


def is_pocl(dev: cl.Device) -> bool:
    return "portable computing language" in dev.platform.name.lower()


def is_intel_cpu_runtime(dev: cl.Device) -> bool:
    return "intel" in dev.platform.name.lower() and bool(dev.type & cl.device_type.CPU) and not is_emulator(dev)


def runtime_label(dev: cl.Device) -> str:
    """A short name of the OpenCL implementation: ``PoCL 3.0-rc2``, ``Intel CPU 2026.22.10.0``,
    else the platform's name."""
    if is_pocl(dev):
        m = re.search(r"PoCL\s+(\S+)", dev.platform.version)
        return f"PoCL {m.group(1) if m else dev.driver_version}"
    if is_intel_cpu_runtime(dev):
        return f"Intel CPU {dev.driver_version.split('_')[0]}"
    return dev.platform.name.strip()


def first_error(message: str) -> str:
    """The first line of a build log that reports an error (else its first line), from a
    pyopencl build failure's message (which wraps the log in its own lines and the options)."""
    text = message.split("\n(options:")[0]
    lines = [ln.strip() for ln in text.splitlines()]
    # pyopencl's own lines: the failed call, and "Build on <device>:"
    log = [ln for ln in lines if ln and not ln.startswith(("clBuildProgram failed", "Build on <"))]
    for ln in log:
        if re.search(r"\berror\b|fatal", ln, re.IGNORECASE):
            return ln
    return log[0] if log else (lines[0] if lines else message.strip())


def explain(dev: cl.Device, error: str) -> str:
    """The driver's reason in one line, with what is known of its cause."""
    if is_pocl(dev) and "unknown target CPU" in error:
        m = re.search(r"LLVM\s+([\d.]+)", dev.platform.version)
        llvm = f"LLVM {m.group(1).split('.')[0]}" if m else "its LLVM"
        return f"{runtime_label(dev)}: {host_cpu().short()}: {llvm} cannot target it ({error})"
    return f"{runtime_label(dev)}: {error}"


def _key(dev: cl.Device) -> str:
    cpu = host_cpu()
    parts = [PROBE_VERSION, PROBE_SOURCE, BUILD_OPTIONS, dev.platform.name, dev.platform.version, dev.name,
             dev.version, dev.driver_version, cpu.vendor, cpu.family, cpu.model, cpu.name]
    return hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()[:24]


def _cache_path(dev: cl.Device):
    from rtecl.catalog import cache_dir

    return cache_dir() / "devices" / f"probe-{_key(dev)}.json"


def _read_cache(dev: cl.Device) -> Probe | None:
    try:
        d = json.loads(_cache_path(dev).read_text())
        return Probe(bool(d["ok"]), str(d.get("reason", "")))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _write_cache(dev: cl.Device, probe: Probe) -> None:
    path = _cache_path(dev)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{id(probe)}")
        tmp.write_text(json.dumps(dataclasses.asdict(probe)))
        tmp.replace(path)
    except OSError:
        pass  # a cache that cannot be written costs a probe next time, nothing else


def _run_probe(dev: cl.Device) -> tuple[Probe, bool]:
    """(outcome, whether it may be cached): a build's outcome is a property of the driver and
    CPU; a failure at run time may be passing (memory, a busy GPU), so it is not kept."""
    import warnings

    try:
        ctx = cl.Context([dev])
    except cl.Error as e:
        return Probe(False, f"{runtime_label(dev)}: no context: {e}"), False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", cl.CompilerWarning)
        try:
            prg = cl.Program(ctx, PROBE_SOURCE).build(options=list(BUILD_OPTIONS), cache_dir=False)
            kernel = cl.Kernel(prg, "rtecl_probe")
        except cl.Error as e:
            return Probe(False, explain(dev, first_error(str(e)))), True
    x = np.linspace(0.5, 1000.0, PROBE_ITEMS, dtype=np.float32)
    want = np.sqrt(x) / (x + np.float32(3.0))
    out = np.empty_like(x)
    try:
        q = cl.CommandQueue(ctx)
        mf = cl.mem_flags
        d_x = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)
        d_out = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
        kernel(q, (PROBE_ITEMS,), None, d_x, d_out)
        cl.enqueue_copy(q, out, d_out)
        q.finish()
    except cl.Error as e:
        return Probe(False, f"{runtime_label(dev)}: the probe kernel failed to run: {e}"), False
    if not np.array_equal(out.view(np.uint32), want.view(np.uint32)):
        i = int(np.flatnonzero(out != want)[0])
        return Probe(False, f"{runtime_label(dev)}: float32 sqrt and division are not correctly rounded "
                            f"(sqrt({x[i]})/({x[i]}+3) = {out[i]!r}, IEEE-754: {want[i]!r}): its results "
                            f"would not be exact"), True
    return Probe(True), True


_PROBED: dict[int, Probe] = {}


def probe(dev: cl.Device) -> Probe:
    """Whether ``dev`` can run rtecl's kernels (once per process; the outcome of the build is
    cached on disk)."""
    key = dev.int_ptr
    if key not in _PROBED:
        found = _read_cache(dev)
        if found is None:
            found, keep = _run_probe(dev)
            if keep:
                _write_cache(dev, found)
        _PROBED[key] = found
    return _PROBED[key]
