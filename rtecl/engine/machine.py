"""Host side of the cycle-level engine (``kernels/engine.cl``): its buffers, queues and launches.

The engine's whole state stays in device buffers between launches; the host only hands rays to
the input queue, reads the results a launch wrote, and reads the counters at the end. The input
queue (SPEC §4) holds ``queue_capacity`` rays; rays the shader stores while it is full wait in
the ring's further ``staging_records`` slots and, past those, in order on the host (the kernel
stops, without advancing time, when it needs rays the host still holds).
"""

from __future__ import annotations

import collections
import math

import numpy as np
import pyopencl as cl

from rtecl import layouts as L
from rtecl.accel.image import AccelImage
from rtecl.accel.treelets import Treelets, partition
from rtecl.device import Runtime
from rtecl.engine import counters
from rtecl.engine import records as R
from rtecl.engine.config import EngineConfig
from rtecl.errors import InputError, InternalError, RteclError
from rtecl.host.scheduler import SCHEDULERS
from rtecl.hostmem import keep_host_memory


class EngineStackOverflow(RteclError):
    """A thread needed more stack entries than the engine has (and spilling is off)."""


#: Ray-plane tests of one node test (SPEC §2): a B-KD node bounds two children along one axis
#: (4 planes, also in its 16 B form), a node-BVH node tests its own box (6), a child-BVH node
#: both children's (12), a 4-wide node four boxes (24), an 8-wide one eight (48).
PLANE_TESTS = {L.Layout.BKD: 4, L.Layout.NBVH: 6, L.Layout.CBVH: 12, L.Layout.BKD16: 4,
               L.Layout.BVH4: 24, L.Layout.CWBVH: 48}

#: Queue records the treelet pool starts with; it doubles whenever the kernel runs short.
POOL_START = 16384

#: Queue records a CPU device's pool is reserved for at first (Engine._pool_reserve).
POOL_RESERVE = 1 << 22

#: Results one launch can write before the host must read them.
RESULT_BUFFER = 1 << 16

#: Cycles a launch simulates by default (EngineConfig.launch_cycles = 0). Fewer launches cost
#: less host time (each is 0.3-1 ms of the host's between kernels on PoCL); no count depends on
#: it. On a GPU one work-item runs the whole machine, so a launch lasts longer than on a CPU,
#: and a display driver's watchdog may end a kernel after a few seconds.
CPU_LAUNCH = 2_000_000
GPU_LAUNCH = 200_000


def default_launch_cycles(rt: Runtime) -> int:
    """Cycles a launch simulates on ``rt``'s device where the configuration leaves it (0)."""
    return CPU_LAUNCH if rt.is_cpu else GPU_LAUNCH

#: Bins of each unit's memory latency histogram (kernels/engine_memory.h latency_bin): 1-cycle
#: bins below 8192 cycles, then 64 per octave up to 2**64.
LATENCY_BINS = 8192 + 51 * 64

#: Bytes of the blocks main memory interleaves across its channels.
MEM_INTERLEAVE = 64


def latency_bin_edges() -> np.ndarray:
    """The lower edge of every latency histogram bin, in cycles (the last edge closes it)."""
    octaves = [2.0 ** (13 + o) * (1 + np.arange(64) / 64) for o in range(51)]
    return np.concatenate([np.arange(8192, dtype=np.float64), *octaves, [2.0 ** 64]])


def check_units_fit(cfg: EngineConfig, rt: Runtime, stack_cap: int | None = None) -> None:
    """Refuse more units than the device's memory holds, naming the option (before any work)."""
    stack_cap = stack_cap or cfg.stack_entries
    per_unit = (cfg.threads * (R.ENGINE_THREAD.itemsize + stack_cap * R.STACK_ENTRY.itemsize)
                + sum(cfg.sets(c) * cfg.cache_geometry(c)[1] for c in ("l1_node", "l1_vertex")) * R.CACHE_WAY.itemsize
                + LATENCY_BINS * 8)
    need = per_unit * cfg.units
    have = min(rt.device.global_mem_size // 2, rt.device.max_mem_alloc_size)
    if per_unit > have:
        raise InputError(f"one unit needs {per_unit / 2**20:.0f} MiB (threads={cfg.threads}, stack_entries="
                         f"{stack_cap}, l1_node_kb={cfg.l1_node_kb}, l1_vertex_kb={cfg.l1_vertex_kb}), more "
                         f"than the {have / 2**20:.0f} MiB of {rt.label}'s memory a simulation may use")
    if need > have:
        raise InputError(f"--units {cfg.units}: the units need {need / 2**20:.0f} MiB, more than "
                         f"{have / 2**20:.0f} MiB of {rt.label}'s memory; at most {have // per_unit} "
                         f"units fit")
    local_per_unit = len(counters.NAMES) * 8  # each unit's counters, in local memory while a launch runs
    local_have = rt.device.local_mem_size - R.ENGINE_STATE.itemsize
    if local_per_unit * cfg.units > local_have:
        raise InputError(f"--units {cfg.units}: the units' counters need {local_per_unit * cfg.units} B of "
                         f"local memory, more than the {local_have} B {rt.label} has for them; at most "
                         f"{local_have // local_per_unit} units fit")


class MemoryMap:
    """Byte addresses of what crosses main memory, for the channels' interleaving: the image,
    then the input ring, its pointers, the results, the treelet queue pointers, the pool's
    records and their stacks (records at their counted sizes; 32-bit, wrapping).

    A record's stack entries start on a whole interleave block, at a stride of blocks coprime
    with the channel count: most rays keep a few entries, so a stride that is a multiple of the
    channels (32 entries of 12 B are 6 blocks of 64 B) would send every record's first entries
    to one channel (partition camping), which a memory controller's address mapping avoids."""

    REGION_ALIGN = 1 << 20

    def __init__(self, image_bytes: int, ring_slots: int, results: int, treelets: int, sizes: dict,
                 record_stack: int = 1, channels: int = 1):
        def region(start, nbytes):
            return start, L.align_up(start + nbytes, self.REGION_ALIGN)

        self.ring, end = region(L.align_up(image_bytes, self.REGION_ALIGN), ring_slots * sizes["queue_ray"])
        self.ring_pointers, end = region(end, 2 * sizes["queue_pointer"])
        self.results, end = region(end, results * sizes["result"])
        self.queue_pointers, end = region(end, max(treelets, 1) * 2 * sizes["queue_pointer"])
        self.pool = end
        self.pool_stack = (end + (1 << 30)) % (1 << 32)
        blocks = -(-record_stack * sizes["treelet_entry"] // MEM_INTERLEAVE)
        while math.gcd(blocks, channels) != 1:
            blocks += 1
        self.record_stack_stride = blocks * MEM_INTERLEAVE

    def defines(self) -> dict[str, int]:
        return {"RING_BASE": self.ring, "RING_POINTERS": self.ring_pointers, "RESULTS_BASE": self.results,
                "QUEUE_POINTERS": self.queue_pointers, "POOL_BASE": self.pool % (1 << 32),
                "POOL_STACK_BASE": self.pool_stack, "RECORD_STACK_STRIDE": self.record_stack_stride}


def node_cycles(layout: L.Layout, cfg: EngineConfig) -> int:
    """Cycles a node test holds the traversal unit's issue slot: one (SPEC §1.2), or by plane
    tests in the area-aware variant."""
    p = cfg.trav_planes_per_cycle
    return -(-PLANE_TESTS[layout] // p) if p else 1


def _log2(n: int) -> int:
    return n.bit_length() - 1


class Engine:
    """One simulated RTE on one structure, resident on an OpenCL device.

    ``trace_capacity`` > 0 records the first that many events as (TraceKind, value) pairs, in
    order: cache requests (value: a byte address) and, with treelets, scheduler switches (the
    treelet switched to, its queue size; with at most 64 treelets preceded by the size of every
    queue the decision saw). With treelets the image is re-laid (``self.image``) unless
    ``treelets`` gives the partition it already has. ``pool_capacity``: the treelet pool's first
    size (it grows on demand). ``shade_eagerly`` (a test of exactness) stops for shading at
    every load while the shader has rays to store that the engine has not seen: it must change
    no counter.
    """

    def __init__(self, image: AccelImage, rt: Runtime, config: EngineConfig | None = None,
                 trace_capacity: int = 0, treelets: Treelets | None = None, pool_capacity: int = 0,
                 shade_eagerly: bool = False):
        keep_host_memory()
        self.rt = rt
        self.config = cfg = config or EngineConfig()
        if cfg.treelets and treelets is None:
            image, treelets = partition(image, cfg.treelet_bytes, cfg.treelet_partition, cfg.treelet_charge)
        self.image, self.treelets = image, treelets if cfg.treelets else None
        self.two_level = len(image.instances) > 0
        depth = int(image.header["max_depth"])
        # The most entries a traversal stack can hold: every inner node on the deepest path
        # pushes all its children but the one it goes on with (one for binary trees, up to 7
        # for an 8-wide one).
        deepest = depth * (L.MAX_CHILDREN[image.layout] - 1)
        self.defer = cfg.treelets and cfg.treelet_crossing == "defer"
        # A stopping ray's record holds at most its whole traversal stack and its next node; a
        # deferring ray's own stack is the configured size.
        self.record_stack = (cfg.ray_stack_entries if self.defer else deepest + 2) if cfg.treelets else 1
        # With spilling the stack buffer holds the deepest stack; the first stack_entries are on
        # chip, the rest is memory traffic.
        self.stack_cap = max(cfg.stack_entries, deepest + 1) if cfg.stack_spill else cfg.stack_entries
        self.ring_slots = cfg.queue_capacity + cfg.staging_records
        #: Whether the shader's stores cross bandwidth-limited channels: then a launch stops for
        #: each one due before it books anything later (ShadeCause.STORE).
        self.books_stores = self.mem_fp_per_byte() > 0
        self.units = cfg.units
        self.res_cap = RESULT_BUFFER + R.PACKET * cfg.threads * cfg.units
        self.pool_cap = (pool_capacity or POOL_START) if cfg.treelets else 1
        n = self.treelets.count if self.treelets else 0
        self.tournament_leaves = 1 << max(0, (max(n, 1) - 1).bit_length())
        self.shade_eagerly = shade_eagerly
        self.memory_map = MemoryMap(image.nbytes, self.ring_slots, self.res_cap, n, self.counted_sizes(),
                                    self.record_stack, max(cfg.mem_channels, 1))
        check_units_fit(cfg, rt, self.stack_cap)
        # Every large buffer is sized before the kernel compiles, so a refusal costs nothing.
        rt.check_fits(self.ring_slots * R.QUEUE_RAY.itemsize,
                      f"the engine's input queue (queue_capacity={cfg.queue_capacity})")
        for c in ("l1_node", "l1_vertex") + (("l2",) if cfg.l2 else ()):
            sets, ways, _ = cfg.cache_geometry(c)
            rt.check_fits(sets * ways * R.CACHE_WAY.itemsize * (1 if c == "l2" else self.units),
                          f"the {c} cache ({c}_kb={getattr(cfg, c + '_kb')})")
        # A kernel object of its own: its arguments are this engine's buffers, set once.
        self.kernel = rt.new_kernel("engine.cl", "engine_run", self._defines(trace_capacity > 0))
        ctx = rt.context
        mf = cl.mem_flags
        self.d_image = rt.to_device(image.to_bytes(), f"the {image.layout.name} image")
        self.d_ring = cl.Buffer(ctx, mf.READ_WRITE, self.ring_slots * R.QUEUE_RAY.itemsize)
        self.d_ring_loaded_at = rt.to_device(np.zeros(self.ring_slots, np.uint64), "input queue", True)
        self.d_results = cl.Buffer(ctx, mf.WRITE_ONLY, self.res_cap * R.RESULT.itemsize)
        n_threads = cfg.threads * self.units
        self.d_threads = rt.to_device(np.zeros(n_threads, R.ENGINE_THREAD), "threads", True)
        self.d_stacks = rt.to_device(np.zeros(n_threads * self.stack_cap, R.STACK_ENTRY), "stacks", True)
        self.d_caches = [rt.to_device(self._empty_cache(c), c, True) for c in ("l1_node", "l1_vertex", "l2")]
        self.state = np.zeros(1, R.ENGINE_STATE)
        s = self.state[0]
        s["ring_slots"], s["capacity"], s["res_cap"] = self.ring_slots, cfg.queue_capacity, self.res_cap
        self.d_state = rt.to_device(self.state, "engine state", True)
        regs = np.zeros(self.units, R.UNIT_STATE)
        regs["active"] = R.LIST_END
        self.d_unit_regs = rt.to_device(regs, "unit registers", True)
        channels = np.zeros(max(cfg.mem_channels, 1), R.MEMORY_CHANNEL)
        channels["open_row"] = 0xFFFFFFFF
        self.d_channels = rt.to_device(channels, "memory channels", True)
        self.d_counters = rt.to_device(np.zeros((self.units + 1, len(counters.NAMES)), np.uint64), "counters", True)
        self.d_histogram = rt.to_device(np.zeros((self.units, LATENCY_BINS), np.uint64), "latency histogram", True)
        self.trace_capacity = trace_capacity
        self.d_trace = cl.Buffer(ctx, mf.READ_WRITE, max(trace_capacity, 1) * 8)
        self.d_trace_count = rt.to_device(np.zeros(1, np.uint32), "trace count", True)
        # What the threads wait for: four tournament trees of 2 x 2^THREAD_INDEX_BITS keys per
        # unit (kernels/engine.cl TREE_NODES), rebuilt by every launch.
        tree_bytes = self.units * 4 * 2 * (1 << self._thread_index_bits()) * 8
        rt.check_fits(tree_bytes, "the threads' wait trees")
        self.d_thread_trees = cl.Buffer(ctx, mf.READ_WRITE, tree_bytes)
        self._treelet_buffers()
        self.spawn_first = np.zeros(0, np.uint32)
        self.d_spawn_first = cl.Buffer(ctx, mf.READ_ONLY, 4)
        self.d_prepared = cl.Buffer(ctx, mf.READ_ONLY, R.QUEUE_RAY.itemsize)
        self._prepared_cap = 1
        self._set_buffers()
        self.pending: collections.deque[np.ndarray] = collections.deque()
        self._in_flight = None  # the launch start queued: (end, its event, its state, host arrays)
        self.launches = 0
        #: Launches that stopped for shading, by ShadeCause.
        self.shade_stops = collections.Counter()

    def _set_buffers(self) -> None:
        """The kernel's buffer arguments (set again only when the pool grows); the last
        argument, the cycle a launch ends at, is set per launch."""
        args = (self.d_image, self.d_ring, self.d_ring_loaded_at, self.d_results,
                self.d_threads, self.d_stacks, *self.d_caches, self.d_state,
                self.d_unit_regs, self.d_channels, self.d_counters, self.d_histogram,
                self.d_trace, self.d_trace_count, np.uint32(self.trace_capacity),
                self.d_starts, self.d_queues, self.d_tournament, self.d_pool,
                self.d_pool_stack, self.d_chunks, self.d_lane_stacks, self.d_thread_trees,
                self.d_spawn_first, self.d_prepared, np.uint64(0))
        self.kernel.set_args(*args)
        self._end_arg = len(args) - 1

    def _treelet_buffers(self) -> None:
        """Treelet queues, the scheduler's tournament tree, the pool of queue records and the
        defer crossing's per-ray stacks (1-element placeholders where unused)."""
        rt, cfg = self.rt, self.config
        n = self.treelets.count if self.treelets else 0
        starts = self.treelets.starts if self.treelets else np.zeros(2, np.int64)
        self.d_starts = rt.to_device(starts.astype(np.uint32), "treelet starts")
        self.d_queues = rt.to_device(np.zeros(max(n, 1), R.TREELET_QUEUE), "treelet queues", True)
        leaves = self.tournament_leaves
        tour = np.zeros(2 * leaves, np.uint64)
        tour[leaves:leaves + n] = 0xFFFFFFFF - np.arange(n, dtype=np.uint64)
        for i in range(leaves - 1, 0, -1):
            tour[i] = max(tour[2 * i], tour[2 * i + 1])
        self.d_tournament = rt.to_device(tour, "treelet scheduler", True)
        self.pool_room, self._pool_host = 0, ()  # what the pool's buffers hold, their host memory
        self._pool_storage(self._pool_reserve(), keep=0)
        self.chunk_cap = self._chunks_for(self.pool_cap)
        self.d_chunks = rt.to_device(self._free_chunks(0, self.chunk_cap, R.LIST_END), "treelet queue chunks", True)
        own = cfg.threads * self.units * R.PACKET * self.record_stack if self.defer else 1
        self.d_lane_stacks = cl.Buffer(rt.context, cl.mem_flags.READ_WRITE, own * R.TREELET_ENTRY.itemsize)
        s = self.state[0]
        s["active"] = R.LIST_END
        s["n_treelets"] = n
        s["pool_cap"] = self.pool_cap
        s["pool_free"] = s["pool_rest"] = R.LIST_END
        s["pool_fresh"] = 0
        s["chunk_free"] = 0

    def _chunks_for(self, records: int) -> int:
        """Queue chunks enough for ``records`` in the queues, however they spread: a queue of n
        records spans fewer than n / CHUNK_SLOTS + 2 chunks."""
        return records // R.CHUNK_SLOTS + 2 * (self.treelets.count if self.treelets else 1) + 1

    @staticmethod
    def _free_chunks(first: int, end: int, then: int) -> np.ndarray:
        """Chunks ``first .. end - 1``, each linked to the next, the last to ``then``."""
        chunks = np.zeros(end - first, R.QUEUE_CHUNK)
        chunks["next"] = np.arange(first + 1, end + 1, dtype=np.uint64).astype(np.uint32)
        chunks["next"][-1] = then
        return chunks

    def _pool_reserve(self) -> int:
        """Records the pool's buffers are made for at first: its first size, or on a CPU device
        up to POOL_RESERVE (host memory whose pages the OS commits only as records are first
        used, so that growing the pool within it copies nothing)."""
        if not (self.treelets and self.rt.is_cpu):
            return self.pool_cap
        per_record = max(R.TREELET_RAY.itemsize, self.record_stack * R.TREELET_ENTRY.itemsize)
        return max(self.pool_cap, min(POOL_RESERVE, self.rt.device.max_mem_alloc_size // per_record))

    def _pool_storage(self, room: int, keep: int) -> None:
        """Make the pool's buffers (its records, their stacks) hold ``room`` records, the first
        ``keep`` copied from the current ones. On a CPU device they are host memory (numpy's
        zeros: the OS's zero pages, committed when first written) that the kernel uses in
        place; elsewhere device buffers, the records zero-filled."""
        rt, q, mf = self.rt, self.rt.queue, cl.mem_flags
        stack_entries = self.record_stack if self.treelets else 1
        current = (self.d_pool, self.d_pool_stack) if keep else (None, None)
        parts = (("treelet queue records", R.TREELET_RAY.itemsize, True),
                 ("the treelet queue records' stacks", stack_entries * R.TREELET_ENTRY.itemsize, False))
        buffers, host = [], []
        for (what, per_record, zeroed), old in zip(parts, current):
            nbytes = room * per_record
            rt.check_fits(nbytes, what)
            if rt.is_cpu:
                raw = np.zeros(nbytes + 4096, np.uint8)  # 4 kB aligned, as PoCL uses it in place
                host.append(raw[(-raw.ctypes.data) % 4096:][:nbytes])
                buf = cl.Buffer(rt.context, mf.READ_WRITE | mf.USE_HOST_PTR, hostbuf=host[-1])
            else:
                buf = cl.Buffer(rt.context, mf.READ_WRITE, nbytes)
                if zeroed:  # past the records copied in
                    cl.enqueue_fill_buffer(q, buf, np.uint8(0), keep * per_record, nbytes - keep * per_record)
            if keep:
                cl.enqueue_copy(q, buf, old, byte_count=keep * per_record)
            buffers.append(buf)
        q.finish()
        self.d_pool, self.d_pool_stack = buffers
        self._pool_host, self.pool_room = tuple(host), room

    def _free_records(self) -> list[int]:
        """The pool's free records in the order the kernel hands them out (pool_alloc)."""
        s, q = self.state[0], self.rt.queue
        word, at = np.empty(1, np.uint32), R.TREELET_RAY.fields["next"][1]

        def chain(slot):
            out = []
            while slot != R.LIST_END and len(out) <= self.pool_cap:
                out.append(int(slot))
                cl.enqueue_copy(q, word, self.d_pool, src_offset=int(slot) * R.TREELET_RAY.itemsize + at)
                slot = word[0]
            return out

        free = chain(s["pool_free"]) + list(range(int(s["pool_fresh"]), self.pool_cap)) + chain(s["pool_rest"])
        if len(free) != self.pool_cap - int(s["pool_used"]):
            raise InternalError(f"treelet pool: {len(free)} free records found, but {self.pool_cap} "
                               f"less {int(s['pool_used'])} in use should be free")
        return free

    def prepare(self, id_count: int, parents: np.ndarray, first: np.ndarray, records: np.ndarray) -> None:
        """Hand the engine rays the shader has prepared ahead (QUEUE_RAY ``records``): the result
        of ray ``parents[i]`` makes the shader store ``records[first[i]:]``, as many as its spawn
        word says, and the engine stores them itself at that result's cycle (kernels/engine_io.h
        store_prepared), so the host need not shade before the engine goes on. Rays of ids below
        ``id_count`` that are not parents have none prepared. They replace what an earlier call
        prepared; not while a launch runs."""
        if self._in_flight is not None:
            raise InternalError("a launch is running: finish it first")
        rt, ctx, q = self.rt, self.rt.context, self.rt.queue
        rt.check_fits(len(records) * R.QUEUE_RAY.itemsize + id_count * 4, "the rays prepared ahead")
        fresh = len(self.spawn_first) != id_count
        if fresh:
            self.spawn_first = np.full(id_count, R.LIST_END, np.uint32)
            self.d_spawn_first = cl.Buffer(ctx, cl.mem_flags.READ_ONLY, max(id_count, 1) * 4)
        self.spawn_first[parents] = first
        if len(records) > self._prepared_cap:
            self._prepared_cap = len(records)
            self.d_prepared = cl.Buffer(ctx, cl.mem_flags.READ_ONLY, len(records) * R.QUEUE_RAY.itemsize)
        if len(records):
            cl.enqueue_copy(q, self.d_prepared, np.ascontiguousarray(records, R.QUEUE_RAY))
        if fresh:
            cl.enqueue_copy(q, self.d_spawn_first, self.spawn_first)
        elif len(parents):
            # The ids a batch prepares lie in two runs (its pixels' primaries, then their AO
            # rays): upload the span on either side of the largest gap.
            ids = np.sort(parents)
            cut = int(np.argmax(np.diff(ids))) + 1 if len(ids) > 1 else len(ids)
            for run in (ids[:cut], ids[cut:]):
                if len(run):
                    lo, hi = int(run[0]), int(run[-1]) + 1
                    cl.enqueue_copy(q, self.d_spawn_first, self.spawn_first[lo:hi], dst_offset=lo * 4)
        q.finish()
        self.state[0]["prepared_ids"] = id_count
        self._set_buffers()

    def _grow_pool(self) -> None:
        """Double the pool of queue records (the kernel found too few free for a pass). The new
        records are handed out first, then those it had left, in their order, linked as one
        list (pool_rest). Within the buffers' room nothing is copied."""
        rt, q = self.rt, self.rt.queue
        old, new = self.pool_cap, 2 * self.pool_cap
        s = self.state[0]
        left = self._free_records()
        at = R.TREELET_RAY.fields["next"][1]
        for slot, then in zip(left, left[1:] + [R.LIST_END]):
            cl.enqueue_copy(q, self.d_pool, np.array([then], np.uint32), dst_offset=slot * R.TREELET_RAY.itemsize + at)
        if new > self.pool_room:
            self._pool_storage(max(new, self.pool_room * 2), keep=old)
        had, chunk_cap = self.chunk_cap, self._chunks_for(new)
        chunks = cl.Buffer(rt.context, cl.mem_flags.READ_WRITE, chunk_cap * R.QUEUE_CHUNK.itemsize)
        cl.enqueue_copy(q, chunks, self.d_chunks, byte_count=had * R.QUEUE_CHUNK.itemsize)
        cl.enqueue_copy(q, chunks, self._free_chunks(had, chunk_cap, s["chunk_free"]),
                        dst_offset=had * R.QUEUE_CHUNK.itemsize)
        q.finish()
        self.pool_cap = new
        self.d_chunks, self.chunk_cap = chunks, chunk_cap
        s["pool_free"], s["pool_fresh"], s["pool_rest"] = R.LIST_END, old, left[0] if left else R.LIST_END
        s["pool_cap"], s["chunk_free"] = new, had
        self._set_buffers()

    def _thread_index_bits(self) -> int:
        """Bits of a thread's index in its unit (keys of the wait trees)."""
        return max(1, (self.config.threads - 1).bit_length())

    def _defines(self, trace: bool) -> tuple:
        cfg = self.config
        d = {
            "ACCEL": int(self.image.layout), "VERTEX_LAYOUT": int(self.image.vertex_layout),
            "GEOM_INDEX_CYCLES": cfg.geom_index_cycles, "THREADS": cfg.threads,
            "STACK_ENTRIES": cfg.stack_entries, "STACK_CAP": self.stack_cap,
            "STACK_SPILL": int(cfg.stack_spill), "TRAV_LAT": cfg.trav_latency,
            "GEOM_LAT": cfg.geom_latency, "GEOM_CYCLES": cfg.geom_cycles_per_ray * R.PACKET,
            "GEOM_CYCLES_PER_RAY": cfg.geom_cycles_per_ray, "GEOM_SKIP_MASKED": int(cfg.geom_skip_masked),
            "IO_LAT": cfg.io_latency, "MEM_LAT": cfg.mem_latency, "L2": int(cfg.l2),
            "L2_LAT": cfg.l2_latency, "TRACE": int(trace),
            "THREAD_INDEX_BITS": self._thread_index_bits(),
            "NODE_CYCLES": node_cycles(self.image.layout, cfg),
            "SCHEDULER": SCHEDULERS[cfg.scheduler].kernel_id,
            "TREELETS": int(cfg.treelets), "CROSSING_DEFER": int(self.defer),
            "RAY_STACK": self.record_stack, "RECORD_STACK": self.record_stack,
            "RUN_LIMIT": max(1, cfg.stack_entries // R.PACKET),
            "TOURNAMENT_LEAVES": self.tournament_leaves, "SHADE_EAGERLY": int(self.shade_eagerly),
            "UNITS": self.units, "IO_CYCLES": cfg.io_cycles_per_thread, "LATENCY_BINS": LATENCY_BINS,
            "MEM_CHANNELS": max(cfg.mem_channels, 1), "MEM_INTERLEAVE_SHIFT": _log2(MEM_INTERLEAVE),
            "MEM_FP_PER_BYTE": self.mem_fp_per_byte(), "MEM_ROW_BYTES": cfg.mem_row_bytes,
            "MEM_ROW_HIT": cfg.mem_row_hit, "MEM_ROW_MISS": cfg.mem_row_miss,
            "RESULT_SLOTS": self.res_cap, **self.memory_map.defines(),
            **{f"{k.upper()}_BYTES": v for k, v in self.counted_sizes().items()
               if k != "queue_pointer"}, "POINTER_BYTES": self.counted_sizes()["queue_pointer"],
        }
        for cache, prefix in (("l1_node", "L1N"), ("l1_vertex", "L1V"), ("l2", "L2")):
            sets, ways, line = cfg.cache_geometry(cache)
            d.update({f"{prefix}_SETS": sets, f"{prefix}_WAYS": ways, f"{prefix}_SHIFT": _log2(line)})
        return tuple((k, str(v)) for k, v in d.items()) + counters.defines() + R.enum_defines()

    def _empty_cache(self, cache: str) -> np.ndarray:
        sets, ways, _ = self.config.cache_geometry(cache)
        if cache == "l2":
            n = sets * ways if self.config.l2 else 1
        else:
            n = sets * ways * self.units
        c = np.zeros(n, R.CACHE_WAY)
        c["tag"] = R.CACHE_EMPTY
        c["age"] = ways - 1 - np.arange(n, dtype=np.uint32) % ways
        return c

    def mem_fp_per_byte(self) -> int:
        """Cycles a channel takes per byte, in 1/65536 cycles (0: unlimited bandwidth)."""
        cfg = self.config
        if not cfg.mem_gbs:
            return 0
        return max(1, round(65536 * cfg.clock_ghz * cfg.mem_channels / cfg.mem_gbs))

    @property
    def now(self) -> int:
        """The engine's current cycle."""
        return int(self.state["now"][0])

    @property
    def host_waiting(self) -> int:
        """Rays whose store waits on the host for room in the input queue's ring."""
        return sum(len(p) for p in self.pending)

    @property
    def queued(self) -> int:
        """Rays waiting in queues: the input queue, the stores waiting for it, the treelet queues."""
        s = self.state[0]
        return int(s["ring_tail"] - s["ring_head"]) + self.host_waiting + int(s["queued"])

    def room_for(self, rays: int) -> bool:
        """Whether ``rays`` more stores (rays > 0) would all find a slot in the input queue's
        ring after the stores waiting on the host: then the engine may store the next ones."""
        s = self.state[0]
        return rays > 0 and self.host_waiting + rays <= self.ring_slots - int(s["ring_tail"] - s["ring_head"])

    @property
    def launch_cycles(self) -> int:
        """Cycles a launch simulates at most: the configured ones, or by device (0)."""
        return self.config.launch_cycles or default_launch_cycles(self.rt)

    @property
    def shade_cause(self) -> R.ShadeCause | None:
        """What the last launch stopped for shading for (None: it did not)."""
        s = self.state[0]
        return R.ShadeCause(int(s["shade_cause"])) if int(s["stop"]) == R.EngineStop.SHADE else None

    def stops_for_stores(self, rays: int) -> bool:
        """Whether a launch started now would stop at once for ``rays`` stores the host owes and
        those it holds: under finite bandwidth, where the input queue has room for them
        (kernels/engine_queues.h host_store_due)."""
        s = self.state[0]
        return (self.books_stores and rays + self.host_waiting > 0
                and int(s["ring_tail"] - s["ring_head"]) < self.config.queue_capacity)

    def counted_sizes(self) -> dict[str, int]:
        """Bytes counted per record moved through main memory (``records.counted_sizes``)."""
        return R.counted_sizes(self.two_level)

    @property
    def defer_onchip_bytes(self) -> int:
        """On-chip bytes the defer crossing adds: every ray's own stack of deferred subtrees."""
        if not self.defer:
            return 0
        return self.config.threads * R.PACKET * self.record_stack * self.counted_sizes()["treelet_entry"]

    def submit(self, records: np.ndarray) -> None:
        """Hand QUEUE_RAY records (their ``cycle``: when the shader stored them) to the input
        queue, in order."""
        if len(records):
            self.pending.append(np.ascontiguousarray(records, R.QUEUE_RAY))

    def _push_pending(self) -> list[np.ndarray]:
        """Hand waiting rays to the ring's free slots (copies queued, not waited for); returns
        the arrays being copied, which must live until the queue has finished."""
        s = self.state[0]
        q = self.rt.queue
        sent = []
        while self.pending:
            free = self.ring_slots - int(s["ring_tail"] - s["ring_head"])
            if free == 0:
                break
            rec = self.pending.popleft()
            if len(rec) > free:
                self.pending.appendleft(rec[free:])
                rec = rec[:free]
            tail = int(s["ring_tail"]) % self.ring_slots
            first = min(len(rec), self.ring_slots - tail)  # the ring may wrap: up to two copies
            cl.enqueue_copy(q, self.d_ring, rec[:first], dst_offset=tail * R.QUEUE_RAY.itemsize,
                            is_blocking=False)
            if first < len(rec):
                cl.enqueue_copy(q, self.d_ring, rec[first:], dst_offset=0, is_blocking=False)
            sent.append(rec)
            s["ring_tail"] = int(s["ring_tail"]) + len(rec)
        return sent

    def start(self, cycles: int) -> None:
        """Queue a launch of at most ``cycles`` cycles and return at once: the host may shade
        earlier results while it runs (``finish`` waits for it). Rays handed over with ``submit``
        after this reach the engine at the next launch.

        The launch stops early when nothing can happen until the host acts (``IDLE``), when a
        decision needs the rays the shader is yet to store or the host still holds (``SHADE``),
        when the result buffer is full, or on an overflow (raised by ``finish``). A pool too
        small for a pass grows. The rays the results spawn count as coming until ``shaded`` is
        called for them."""
        if self._in_flight is not None:
            raise InternalError("a launch is already running: finish it first")
        self.state[0]["res_count"] = 0
        self._in_flight = self._enqueue(self.now + cycles)

    def _enqueue(self, end: int):
        s = self.state[0]
        q = self.rt.queue
        sent = self._push_pending()
        s["host_waiting"] = self.host_waiting
        state_in = self.state.copy()
        cl.enqueue_copy(q, self.d_state, state_in, is_blocking=False)
        self.kernel.set_arg(self._end_arg, np.uint64(end))
        cl.enqueue_nd_range_kernel(q, self.kernel, (1,), (1,))
        state_out = np.empty_like(self.state)
        done = cl.enqueue_copy(q, state_out, self.d_state, is_blocking=False)
        q.flush()
        self.launches += 1
        return end, done, state_out, (sent, state_in)  # the host arrays must live until done

    def finish(self) -> tuple[np.ndarray, int]:
        """Wait for the launch ``start`` queued: its RESULT records and its EngineStop."""
        if self._in_flight is None:
            raise InternalError("no launch is running")
        while True:
            end, done, state_out, _keep = self._in_flight
            done.wait()
            self.state[:] = state_out
            self._in_flight = None
            if int(self.state[0]["stop"]) != R.EngineStop.POOL:
                break
            self._grow_pool()
            self._in_flight = self._enqueue(end)
        s = self.state[0]
        q = self.rt.queue
        n = int(s["res_count"])
        results = np.empty(n, R.RESULT)
        if n:
            cl.enqueue_copy(q, results, self.d_results)
        stop = int(s["stop"])
        if stop == R.EngineStop.SHADE:
            self.shade_stops[self.shade_cause.name.lower()] += 1
        depth = int(self.image.header["max_depth"])
        if stop == R.EngineStop.RAY_STACK:
            raise EngineStackOverflow(
                f"ray {int(s['error_ray'])}: its own stack overflowed ({self.record_stack} entries; "
                f"the {self.image.layout.name} tree is {depth} levels deep)")
        if stop == R.EngineStop.OVERFLOW:
            raise EngineStackOverflow(
                f"ray {int(s['error_ray'])}: engine stack overflow ({self.config.stack_entries} "
                f"entries; the {self.image.layout.name} tree is {depth} levels deep); use "
                f"stack_spill to spill to memory")
        return results, stop

    def shaded(self, results: np.ndarray, owed: tuple[int, int] | None = None) -> None:
        """The shader has handled ``results`` and handed over (``submit``) every ray they
        spawn: those no longer count as coming (``owed``: their ``SpawnWord.owed``, if the
        caller has it). Not while a launch runs."""
        if self._in_flight is not None:
            raise InternalError("a launch is running: finish it first")
        exact, bound = R.SpawnWord.owed(results) if owed is None else owed
        s = self.state[0]
        s["spawn_exact"] = int(s["spawn_exact"]) - exact
        s["spawn_bound"] = int(s["spawn_bound"]) - bound

    def counter_rows(self) -> np.ndarray:
        """Raw counters, (units + 1, counters): the shared row, then one per unit; the idle
        time of idle threads up to now included."""
        q = self.rt.queue
        rows = np.empty((self.units + 1, len(counters.NAMES)), np.uint64)
        threads = np.empty(self.config.threads * self.units, R.ENGINE_THREAD)
        cl.enqueue_copy(q, rows, self.d_counters)
        cl.enqueue_copy(q, threads, self.d_threads)
        q.finish()
        since = np.where(threads["state"] == R.ThreadState.IDLE, self.now - threads["since"].astype(np.int64), 0)
        rows[1:, counters.NAMES.index("tc_idle")] += since.reshape(self.units, -1).sum(axis=1).astype(np.uint64)
        return rows

    def counters(self) -> dict[str, int]:
        """The machine's raw counters by name (its units' together)."""
        return counters.totals(self.counter_rows())

    def latency_histogram(self) -> np.ndarray:
        """Fills per memory latency bin (``latency_bin_edges``), (units, bins)."""
        out = np.empty((self.units, LATENCY_BINS), np.uint64)
        cl.enqueue_copy(self.rt.queue, out, self.d_histogram)
        return out

    def channel_bytes(self) -> np.ndarray:
        """Bytes each memory channel has moved (uint64; kept only where channels are modelled:
        finite bandwidth or the open-row model)."""
        out = np.empty(max(self.config.mem_channels, 1), R.MEMORY_CHANNEL)
        cl.enqueue_copy(self.rt.queue, out, self.d_channels)
        return out["bytes"].copy()

    def trace(self) -> np.ndarray:
        """The recorded events, (n, 2) uint32: TraceKind, value."""
        count = np.empty(1, np.uint32)
        cl.enqueue_copy(self.rt.queue, count, self.d_trace_count)
        out = np.empty((int(count[0]), 2), np.uint32)
        if len(out):
            cl.enqueue_copy(self.rt.queue, out, self.d_trace)
        self.rt.queue.finish()
        return out
