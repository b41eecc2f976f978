"""OpenCL device choice, context, queue and program building.

Device choice, in order: an explicit ``--device`` (index in ``rtecl devices`` or a
case-insensitive substring of the device or platform name); ``PYOPENCL_CTX`` (PyOpenCL's own
``platform:device`` syntax); else the first GPU, else the first CPU device (PoCL).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import threading
import warnings

import numpy as np
import pyopencl as cl

from rtecl.errors import DeviceError
from rtecl.kernels import KERNEL_DIR


def all_devices() -> list[cl.Device]:
    """Every device of every platform, in the order ``rtecl devices`` numbers them."""
    try:
        platforms = cl.get_platforms()
    except cl.Error as e:  # no ICD at all
        raise DeviceError(f"no OpenCL platform found ({e}); install pyopencl[pocl]") from None
    return [d for p in platforms for d in p.get_devices()]


def describe(dev: cl.Device) -> str:
    """One line: name, platform, type, compute units, memory."""
    kind = cl.device_type.to_string(dev.type).replace("ALL | ", "")
    return (
        f"{dev.name.strip()} [{dev.platform.name.strip()}] {kind}, "
        f"{dev.max_compute_units} compute units, {dev.global_mem_size / 2**30:.1f} GiB, "
        f"max alloc {dev.max_mem_alloc_size / 2**30:.1f} GiB"
    )


def choose_device(spec: str | None = None) -> cl.Device:
    """The device named by ``spec`` (index or name substring), else PYOPENCL_CTX, else the default."""
    devs = all_devices()
    if not devs:
        raise DeviceError("no OpenCL device found; install pyopencl[pocl] for the PoCL CPU device")
    listing = "; ".join(f"{i}: {d.name.strip()}" for i, d in enumerate(devs))
    if spec is not None and str(spec).strip() != "":
        s = str(spec).strip()
        if s.isdigit():
            i = int(s)
            if i >= len(devs):
                raise DeviceError(f"--device {s}: no such device index (devices: {listing})")
            return devs[i]
        hits = [d for d in devs if s.lower() in f"{d.name} {d.platform.name}".lower()]
        if not hits:
            raise DeviceError(f"--device {s!r}: no device matches (devices: {listing})")
        return hits[0]
    ctx_env = os.environ.get("PYOPENCL_CTX")
    if ctx_env:
        try:
            return cl.create_some_context(interactive=False).devices[0]
        except Exception as e:
            raise DeviceError(f"PYOPENCL_CTX={ctx_env!r}: {e}") from None
    gpus = [d for d in devs if d.type & cl.device_type.GPU]
    return (gpus or devs)[0]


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
        # Correctly rounded division keeps the kernels bit-exact against the numpy references.
        opts = [f"-I{KERNEL_DIR}", "-cl-std=CL1.2", "-cl-fp32-correctly-rounded-divide-sqrt"]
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
            except cl.RuntimeError as e:
                raise DeviceError(f"kernels/{source}: build failed on {self.name}: {e}") from None

    def kernel(self, source: str, name: str, defines: tuple = ()) -> cl.Kernel:
        """This runtime's kernel object, retrieved once (``prg.name`` in a loop re-creates it
        each time). Whoever sets its arguments sets them for every user of this runtime."""
        key = (source, name, defines)
        if key not in self._kernels:
            self._kernels[key] = cl.Kernel(self.program(source, defines), name)
        return self._kernels[key]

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
    return Runtime(dev, ctx, queue)
