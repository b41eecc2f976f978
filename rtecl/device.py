"""OpenCL device choice, context, queue and program building.

Device choice, in order: an explicit ``--device`` (index in ``rtecl devices`` or a
case-insensitive substring of the device or platform name); ``PYOPENCL_CTX`` (PyOpenCL's own
``platform:device`` syntax); else the first device that can build rtecl's kernels
(``rtecl.opencl.probe``) in the order of ``default_rank``: a GPU, then PoCL's CPU device, then
Intel's CPU runtime, then any other CPU device. Emulators are never the default. A device that
cannot build is listed with its driver's reason, and naming it is refused with that reason.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import os
import platform
import sys
import tempfile
import threading
import warnings

import numpy as np
import pyopencl as cl

from rtecl.errors import DeviceError
from rtecl.kernels import KERNEL_DIR
from rtecl.opencl import icd
from rtecl.opencl.probe import BUILD_OPTIONS, first_error, is_emulator, is_intel_cpu_runtime, is_pocl, probe

# PyOpenCL reads this unguarded when its binary cache fails (a lock left by a killed process):
# unset, the build dies with a KeyError; set empty, it warns and builds without the cache.
os.environ.setdefault("PYOPENCL_CACHE_FAILURE_FATAL", "")


def _install_hint() -> str:
    """What to install or set for a CPU device on this operating system and architecture."""
    if icd.opted_out() and icd.intel_library() is not None:
        return f"Intel's CPU runtime is installed, but {icd.OPT_OUT}=0 keeps rtecl from registering it: unset it"
    if sys.platform.startswith("linux") and platform.machine() == "x86_64":
        return ("install PoCL and Intel's CPU runtime, rtecl's own dependencies here (python -m pip install "
                "'pyopencl[pocl]' intel-opencl-rt intel-cmplr-lib-rt), or a GPU's OpenCL driver")
    return (f"Intel's CPU runtime is not on PyPI for {sys.platform} {platform.machine()}: install "
            f"'pyopencl[pocl]' where PoCL has a wheel for it, or your GPU vendor's OpenCL driver")


def all_devices() -> list[cl.Device]:
    """Every device of every platform, in the order ``rtecl devices`` numbers them."""
    try:
        platforms = cl.get_platforms()
    except cl.Error as e:  # no ICD at all
        raise DeviceError(f"no OpenCL platform found ({e}); {_install_hint()}") from None
    devs = [d for p in platforms for d in p.get_devices()]
    missing = icd.missing_filenames()
    if missing:
        there = "; ".join(f"{i}: {label(d)}" for i, d in enumerate(devs)) or "none"
        raise DeviceError(f"OCL_ICD_FILENAMES names {', '.join(missing)}, which does not exist (the loader "
                          f"skips it without a word); devices found without it: {there}; correct the path "
                          f"or remove it from OCL_ICD_FILENAMES")
    return devs


def label(dev: cl.Device) -> str:
    """``name [platform]``."""
    return f"{dev.name.strip()} [{dev.platform.name.strip()}]"


def describe(dev: cl.Device) -> str:
    """One line: name, platform, type, compute units, memory."""
    kind = " | ".join(t for t in ("GPU", "CPU", "ACCELERATOR", "CUSTOM") if dev.type & getattr(cl.device_type, t))
    return (
        f"{label(dev)} {kind}, "
        f"{dev.max_compute_units} compute units, {dev.global_mem_size / 2**30:.1f} GiB, "
        f"max alloc {dev.max_mem_alloc_size / 2**30:.1f} GiB"
    )


def default_rank(dev: cl.Device) -> int | None:
    """``dev``'s place in the default order (lower first), None for an emulator. GPUs first:
    the engine's launches are one work-item per engine, but the functional kernels and several
    engines at once gain from a GPU's width. Then PoCL, the project's reference runtime (the
    recorded counter fixtures were taken on it, and it is open source), then Intel's CPU
    runtime, which runs where PoCL's LLVM 14 cannot target the CPU (README, Devices)."""
    if is_emulator(dev):
        return None
    if dev.type & cl.device_type.GPU:
        return 0
    if is_pocl(dev):
        return 1
    if is_intel_cpu_runtime(dev):
        return 2
    return 3


def default_device(devs: list[cl.Device]) -> cl.Device:
    """The first device of ``devs`` in the default order that can build rtecl's kernels."""
    ranked = sorted((r, i) for i, d in enumerate(devs) if (r := default_rank(d)) is not None)
    for _, i in ranked:
        if probe(devs[i]).ok:
            return devs[i]
    listing = "; ".join(f"{i}: {label(d)}: " + ("emulator, never the default" if default_rank(d) is None
                                                 else probe(d).reason) for i, d in enumerate(devs))
    raise DeviceError(f"no OpenCL device here can build rtecl's kernels ({listing or 'no devices'}); "
                      f"{_install_hint()}")


def usable(report=None, devs: list[cl.Device] | None = None) -> list[int]:
    """Indices (as ``rtecl devices`` numbers them) of the devices that build rtecl's kernels,
    emulators left out; ``report`` (e.g. print) gets one line for each device that cannot.
    ``devs``: the devices, if the caller has them (else ``all_devices()``)."""
    out = []
    for i, d in enumerate(all_devices() if devs is None else devs):
        found = probe(d)
        if found.ok and not is_emulator(d):
            out.append(i)
        elif report is not None:
            report(f"device {i}, {label(d)}: left out, " + (f"it cannot build ({found.reason})" if not found.ok
                                                             else "an emulator"))
    return out


def _working(devs: list[cl.Device]) -> str:
    """The devices that build, for an error message."""
    ok = [f"{i}: {label(devs[i])}" for i in usable(devs=devs)]
    return "; ".join(ok) if ok else f"none ({_install_hint()})"


def _buildable(dev: cl.Device, devs: list[cl.Device], asked: str) -> cl.Device:
    """``dev`` if it can build rtecl's kernels, else a one-line error naming why and what can."""
    found = probe(dev)
    if not found.ok:
        raise DeviceError(f"{asked}: {label(dev)} cannot build rtecl's kernels ({found.reason}); devices that "
                          f"work: {_working(devs)}")
    return dev


def find_device(spec: str, devs: list[cl.Device]) -> list[int]:
    """Indices of the devices ``spec`` names (an index, or a case-insensitive part of the device or
    platform name), whether they build or not; a one-line error if it names none."""
    s = str(spec).strip()
    listing = "; ".join(f"{i}: {label(d)}" for i, d in enumerate(devs))
    if s.isdigit():
        if int(s) >= len(devs):
            raise DeviceError(f"--device {s}: no such device index (devices: {listing}); give an index or "
                              f"a name part that `rtecl devices` lists")
        return [int(s)]
    hits = [i for i, d in enumerate(devs) if s.lower() in f"{d.name} {d.platform.name}".lower()]
    if not hits:
        raise DeviceError(f"--device {s!r}: no device matches (devices: {listing}); give an index or a "
                          f"name part that `rtecl devices` lists")
    return hits


def choose_device(spec: str | None = None) -> cl.Device:
    """The device named by ``spec`` (index or name substring), else PYOPENCL_CTX, else the default."""
    devs = all_devices()
    if not devs:
        raise DeviceError(f"the OpenCL platforms here have no device; {_install_hint()}")
    if spec is not None and str(spec).strip() != "":
        s = str(spec).strip()
        hits = [devs[i] for i in find_device(s, devs)]
        # Of several matches, the first that builds (--device cpu on a machine whose PoCL cannot).
        asked = f"--device {s}" if s.isdigit() else f"--device {s!r}"
        return next((d for d in hits if probe(d).ok), None) or _buildable(hits[0], devs, asked)
    ctx_env = os.environ.get("PYOPENCL_CTX")
    if ctx_env:
        try:
            dev = cl.create_some_context(interactive=False).devices[0]
        except Exception as e:
            raise DeviceError(f"PYOPENCL_CTX={ctx_env!r}: {e}") from None
        return _buildable(dev, devs, f"PYOPENCL_CTX={ctx_env!r}")
    return default_device(devs)


@dataclasses.dataclass(eq=False)  # hashed by identity: other modules memoise on it
class Runtime:
    """A context and an in-order profiling queue on one device, with a program cache.

    ``with_own_queue`` gives another queue on the same context and programs, for work on
    another host thread: an in-order queue runs one command at a time, and a kernel object's
    arguments are not safe to set from two threads, so each runtime keeps kernel objects of its
    own.
    """

    device: cl.Device
    context: cl.Context
    queue: cl.CommandQueue
    _programs: dict = dataclasses.field(default_factory=dict, repr=False)  # shared with its queues' runtimes
    _build_lock: threading.Lock = dataclasses.field(default_factory=threading.Lock, repr=False)
    _kernels: dict = dataclasses.field(default_factory=dict, repr=False)  # this runtime's own

    @property
    def name(self) -> str:
        return self.device.name.strip()

    @property
    def label(self) -> str:
        """``device [platform]``: two runtimes may share a device's name (PoCL's and Intel's)."""
        return label(self.device)

    @property
    def is_cpu(self) -> bool:
        """Whether the device is the host's CPU: its buffers are host memory."""
        return bool(self.device.type & cl.device_type.CPU)

    def with_own_queue(self) -> Runtime:
        """A runtime on this one's device, context and programs with a queue of its own."""
        queue = cl.CommandQueue(self.context, properties=cl.command_queue_properties.PROFILING_ENABLE)
        return Runtime(self.device, self.context, queue, self._programs, self._build_lock)

    def program(self, source: str, defines: tuple[tuple[str, str], ...] = ()) -> cl.Program:
        """Build ``kernels/<source>`` with the kernel folder on the include path, once per
        context.

        PyOpenCL caches binaries on disk keyed by source and options; PoCL adds its own cache
        (``POCL_CACHE_DIR``), so repeated runs do not pay the compile again.
        """
        with self._build_lock:
            key = (source, defines)
            if key not in self._programs:
                self._programs[key] = self._build(source, defines)
            return self._programs[key]

    def _build(self, source: str, defines: tuple[tuple[str, str], ...]) -> cl.Program:
        text = (KERNEL_DIR / source).read_text()
        opts = [f"-I{KERNEL_DIR}", *BUILD_OPTIONS]
        opts += [f"-D{k}={v}" for k, v in defines] + os.environ.get("RTECL_KERNEL_OPTIONS", "").split()
        if self.is_cpu:  # hints for the simulator's own caches (engine_queues.h)
            opts.append("-DCPU_DEVICE=1")
        # Headers are not part of PyOpenCL's cache key: fold their text into the source so that
        # an edited header never reuses a stale binary.
        stamp = hashlib.sha256()
        for p in sorted(KERNEL_DIR.iterdir(), key=lambda p: p.name):
            if p.name.endswith(".h"):
                stamp.update(p.read_bytes())
        text = f"/* headers {stamp.hexdigest()[:16]} */\n" + text
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", cl.CompilerWarning)
            try:
                return cl.Program(self.context, text).build(options=opts)
            except cl.Error as e:
                log = _keep_log(source, self, str(e))
                raise DeviceError(f"kernels/{source}: build failed on {self.label}: {first_error(str(e))} "
                                  f"(full log: {log})") from None

    def kernel(self, source: str, name: str, defines: tuple = ()) -> cl.Kernel:
        """This runtime's kernel object, retrieved once (``prg.name`` in a loop re-creates it
        each time). Whoever sets its arguments sets them for every user of this runtime."""
        key = (source, name, defines)
        if key not in self._kernels:
            self._kernels[key] = self.new_kernel(source, name, defines)
        return self._kernels[key]

    def new_kernel(self, source: str, name: str, defines: tuple = ()) -> cl.Kernel:
        """A kernel object of its own (for a user that sets its arguments once), or a one-line
        error where the device builds the program but yields no kernel (Oclgrind, on LLVM
        intrinsics it lacks, which it reports on the process's stderr: folded in here)."""
        program = self.program(source, defines)
        kernel = error = None
        with native_stderr() as said:
            try:
                kernel = cl.Kernel(program, name)
            except cl.Error as e:
                error = e
        if kernel is not None:
            sys.stderr.write(said[0])  # nothing the driver said is lost
            return kernel
        log = program.get_build_info(self.device, cl.program_build_info.LOG) or ""
        why = " ".join(" ".join(said).split()) or (first_error(log) if log.strip() else "the build log is empty")
        raise DeviceError(f"kernels/{source}: kernel {name!r} cannot be created on {self.label} ({error}): {why}")

    def provenance(self) -> dict:
        """Where a result was computed: platform, device, their versions, the host CPU and the
        project's commit (rtecl.provenance)."""
        from rtecl.provenance import provenance

        return provenance(self.device)

    def check_fits(self, nbytes: int, what: str) -> None:
        """Refuse a buffer the device cannot allocate, naming it and both sizes."""
        limit = self.device.max_mem_alloc_size
        if nbytes > limit:
            raise DeviceError(
                f"{what} needs {nbytes / 2**20:.1f} MiB in one buffer but {self.name} allows "
                f"{limit / 2**20:.1f} MiB (max_mem_alloc_size)"
            )

    def to_device(self, array: np.ndarray, what: str, writable: bool = False) -> cl.Buffer:
        """Copy a host array into a new device buffer (size-checked)."""
        self.check_fits(array.nbytes, what)
        mf = cl.mem_flags
        flags = (mf.READ_WRITE if writable else mf.READ_ONLY) | mf.COPY_HOST_PTR
        return cl.Buffer(self.context, flags, hostbuf=np.ascontiguousarray(array))


@functools.cache
def runtime(spec: str | None = None) -> Runtime:
    """The shared runtime of the device chosen by ``spec`` (see ``choose_device``)."""
    dev = choose_device(spec)
    ctx = cl.Context([dev])
    queue = cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
    rt = Runtime(dev, ctx, queue)
    ACTIVE.append(rt)
    return rt


#: File descriptor 2 is the process's: engines made on several threads (rtecl.engine.bands) take
#: turns to redirect it, so that none restores another's redirection.
_STDERR_LOCK = threading.Lock()


@contextlib.contextmanager
def native_stderr():
    """Collect what native code writes to file descriptor 2 while the block runs: the list it
    yields holds the text afterwards. Python's own sys.stderr is flushed first, so nothing is
    reordered; the caller passes the text on or folds it into its error."""
    with _STDERR_LOCK, _redirected_stderr() as said:
        yield said


@contextlib.contextmanager
def _redirected_stderr():
    sys.stderr.flush()
    saved = os.dup(2)
    said: list[str] = []
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            said.append(tmp.read().decode(errors="replace"))


#: The runtimes this process made, in order: an OpenCL error the CLI reports names their devices.
ACTIVE: list[Runtime] = []


def _keep_log(source: str, rt: Runtime, message: str) -> str:
    """Write a failed build's whole message (log, options) where the user can read it; its path,
    or a note that it could not be written."""
    from rtecl.catalog import cache_dir

    stem = "".join(c if c.isalnum() else "-" for c in f"{source}-{rt.label}").strip("-")
    path = cache_dir() / "build-logs" / f"{stem}.log"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(message)
    except OSError as e:
        return f"not written: {e.strerror or e}"
    return str(path)
