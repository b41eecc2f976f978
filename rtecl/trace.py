"""Host side of the functional traversal kernels (``kernels/trace.cl``): one work-item per packet."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyopencl as cl

from rtecl import layouts as L
from rtecl.accel.image import AccelImage
from rtecl.device import Runtime
from rtecl.errors import InputError, RteclError

#: Rays per launch: bounds device memory for huge ray sets (32 B in, 24 B out per ray).
CHUNK = 1 << 20

#: Work-group size of the functional kernels (or the device's most, if smaller). PoCL's own choice (4096 on the CPU device) lays
#: every work-item's private arrays out side by side over megabytes; 64 keeps them in cache
#: (+6% Conference AO rays on bvh4, measured interleaved with the default).
LOCAL_SIZE = 64

#: Consecutive rays that share one walk of the tree by default. Results do not depend on it;
#: on the PoCL CPU device packets of 4 (as in a thread of the engine) measured 2x slower per
#: ray than single rays on Conference AO rays, so the default is 1.
DEFAULT_PACKET = 1


def vec_type_hint_pays(rt: Runtime) -> bool:
    """Whether the trace kernel is built with its vector type hint on ``rt``'s device: on Intel's
    CPU runtime, which otherwise vectorizes across work-items (README, Devices: 2-5x faster
    there). Elsewhere without: PoCL and GPUs were not measured faster with it."""
    from rtecl.opencl.probe import is_intel_cpu_runtime

    return is_intel_cpu_runtime(rt.device)


class StackOverflowError(RteclError):
    """A ray needed more traversal stack entries than the kernel was built with."""


def validate_rays(rays, source: str = "rays") -> np.ndarray:
    """Check an (N, 8) float32 ray array (ox oy oz tmin dx dy dz tmax); return it contiguous.

    ``tmax`` may be +inf; everything else must be finite, directions non-zero, tmin <= tmax.
    """
    rays = np.asarray(rays)
    if rays.ndim != 2 or rays.shape[1] != 8:
        raise InputError(f"{source}: expected shape (N, 8) (ox oy oz tmin dx dy dz tmax), got {rays.shape}")
    if rays.dtype != np.float32:
        raise InputError(f"{source}: expected dtype float32, got {rays.dtype}")
    bad = ~np.isfinite(rays[:, :7]).all(axis=1) | np.isnan(rays[:, 7]) | (rays[:, 7] == -np.inf)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{source}: ray {i} has a NaN or infinite field {rays[i].tolist()} "
                         f"(only tmax may be +inf); {int(bad.sum())} such rays")
    zero = ~(rays[:, 4:7] != 0).any(axis=1)
    if zero.any():
        i = int(np.flatnonzero(zero)[0])
        raise InputError(f"{source}: ray {i} has a zero direction; {int(zero.sum())} such rays")
    inverted = (rays[:, 3] > rays[:, 7]) | (rays[:, 3] < 0)
    if inverted.any():
        i = int(np.flatnonzero(inverted)[0])
        raise InputError(f"{source}: ray {i} has tmin={rays[i, 3]} tmax={rays[i, 7]}; "
                         f"expected 0 <= tmin <= tmax; {int(inverted.sum())} such rays")
    return np.ascontiguousarray(rays)


@dataclasses.dataclass(frozen=True)
class TraceResult:
    """Per-ray results: ``t`` (inf on a miss), ``prim`` (file index, -1), ``u``, ``v``, counters."""

    t: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    nodes: np.ndarray
    tris: np.ndarray
    kernel_s: float

    @property
    def hit(self) -> np.ndarray:
        return self.prim >= 0


class Tracer:
    """A structure resident on one device, traced by the functional kernel."""

    def __init__(self, image: AccelImage, rt: Runtime, stack_size: int | None = None,
                 packet: int = DEFAULT_PACKET, vec_type_hint: bool | None = None):
        """``vec_type_hint``: build the kernel with ``vec_type_hint(float4)`` (kernels/trace.cl);
        None: where it measured faster (``vec_type_hint_pays``). Results do not depend on it."""
        if packet not in (1, 2, 4, 8, 16):
            raise InputError(f"packet size: expected 1, 2, 4, 8 or 16 rays, got {packet!r}")
        hint = vec_type_hint_pays(rt) if vec_type_hint is None else vec_type_hint
        self.image = image
        self.rt = rt
        self.packet = packet
        depth = int(image.header["max_depth"])
        # Functional kernels are references, not the hardware: by default their stack holds the
        # deepest path (a node pushes all its children but one; the wide structures' any-hit walk
        # keeps a frame a node instead, kernels/wide.h, and needs fewer), so they never overflow;
        # the engine has the spec's 32 entries.
        deepest = (L.MAX_CHILDREN[image.layout] - 1) * depth + 1
        self.stack_size = stack_size or max(32, -(-deepest // 8) * 8)
        self.buffer = rt.to_device(image.to_bytes(), f"the {image.layout.name} image")
        self._capacity, self._device = 0, None
        self.defines = (("ACCEL", str(int(image.layout))), ("VERTEX_LAYOUT", str(int(image.vertex_layout))),
                        ("INSTANCES", str(int(len(image.instances) > 0))),
                        ("STACK_SIZE", str(self.stack_size)), ("PACKET", str(packet)),
                        ("VEC_TYPE_HINT", str(int(hint))))

    def kernel(self, any_hit: bool):
        """The closest-hit or the any-hit build of trace.cl (built on first use; the runtime
        keeps each kernel object, so a second call returns the same one)."""
        return self.rt.kernel("trace.cl", "trace", self.defines + (("ANY_HIT", str(int(any_hit))),))

    def _buffers(self, rays: int):
        """Device buffers for ``rays`` rays: rays, hits, counts, status, kept between calls. A
        fresh buffer's pages are faulted in by the kernel's first writes, which measured 15-20%
        of its time on the PoCL device."""
        if self._capacity < rays:
            ctx, mf, pk = self.rt.context, cl.mem_flags, self.packet
            self._capacity = rays
            self._device = (cl.Buffer(ctx, mf.READ_ONLY, rays * L.RAY.itemsize),
                            cl.Buffer(ctx, mf.WRITE_ONLY, rays * L.HIT.itemsize),
                            cl.Buffer(ctx, mf.WRITE_ONLY, rays * L.TRAVERSAL_COUNTS.itemsize),
                            cl.Buffer(ctx, mf.WRITE_ONLY, -(-rays // pk) * 4))
        return self._device

    def trace(self, rays: np.ndarray, any_hit: bool = False) -> TraceResult:
        """Trace validated rays; raise StackOverflowError naming the first ray that overflowed."""
        rays = validate_rays(rays)
        n = len(rays)
        hits = np.empty(n, L.HIT)
        counts = np.empty(n, L.TRAVERSAL_COUNTS)
        pk = self.packet
        status = np.empty(-(-n // pk), np.uint32)
        q = self.rt.queue
        kernel = self.kernel(any_hit)
        local = min(LOCAL_SIZE, kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                                           self.rt.device))
        seconds = 0.0
        step = min(CHUNK, max(n, 1))
        d_rays, d_hits, d_counts, d_status = self._buffers(step)
        for s in range(0, n, step):
            m = min(step, n - s)
            cl.enqueue_copy(q, d_rays, rays[s : s + m])
            kernel.set_args(self.buffer, d_rays, d_hits, d_counts, d_status, np.uint32(m))
            packets = -(-m // pk)
            # Work-items past the last packet return at once (trace.cl).
            ev = cl.enqueue_nd_range_kernel(q, kernel, (-(-packets // local) * local,), (local,))
            cl.enqueue_copy(q, hits[s : s + m], d_hits)
            cl.enqueue_copy(q, counts[s : s + m], d_counts)
            cl.enqueue_copy(q, status[s // pk : s // pk + packets], d_status, wait_for=[ev])
            q.finish()
            seconds += (ev.profile.end - ev.profile.start) * 1e-9
        if status.any():
            i = int(np.flatnonzero(status)[0]) * pk
            # The wide BVHs' any-hit walk stacks a frame per node (kernels/wide.h WideFrame).
            unit = "frames" if any_hit and L.MAX_CHILDREN[self.image.layout] > 2 else "entries"
            raise StackOverflowError(
                f"ray {i}: traversal stack overflow ({self.stack_size} {unit}; the "
                f"{self.image.layout.name} tree is {int(self.image.header['max_depth'])} levels deep"
                + (f"; in the packet of rays {i}..{i + pk - 1})" if pk > 1 else ")")
            )
        return TraceResult(hits["t"], hits["prim"], hits["u"], hits["v"],
                           counts["nodes"], counts["tris"], seconds)
