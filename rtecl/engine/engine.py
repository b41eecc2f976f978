"""Host side of one simulated engine (``kernels/engine.cl``): its buffers on the device, the
kernel's build-time parameters, and reading its counters back. Launching it is
``rtecl.engine.launches``'s; where its records live in main memory, ``rtecl.engine.memory``'s.

The engine's whole state stays in device buffers between launches; the host only hands rays to
the input queue, reads the results a launch wrote, and reads the counters at the end. The input
queue (SPEC §4) holds ``queue_capacity`` rays.
"""

from __future__ import annotations

import collections

import numpy as np
import pyopencl as cl

from rtecl import layouts as L
from rtecl import queues as Q
from rtecl.accel.image import AccelImage
from rtecl.accel.params import MAX_LEAF_SIZE
from rtecl.accel.treelets import Treelets, partition
from rtecl.device import Runtime
from rtecl.engine import counters
from rtecl.engine import records as R
from rtecl.engine.config import CACHES, PREFETCH_TARGETS, EngineConfig
from rtecl.engine.launches import Launches
from rtecl.engine.limits import check_units_fit
from rtecl.errors import InternalError
from rtecl.engine.memory import (LATENCY_BINS, LATENCY_LINEAR_SHIFT, LATENCY_OCTAVE_SHIFT, MEM_INTERLEAVE,
                                 POOL_START, MemoryMap, TreeletPool, leaf_record_bytes)
from rtecl.host.scheduler import SCHEDULERS
from rtecl.hostmem import keep_host_memory


#: Ray-plane tests of one node test (SPEC §2): a B-KD node bounds two children along one axis
#: (4 planes, also in its 16 B form), a node-BVH node tests its own box (6), a child-BVH node
#: both children's (12), a 4-wide node four boxes (24), an 8-wide one eight (48).
PLANE_TESTS = {L.Layout.BKD: 4, L.Layout.NBVH: 6, L.Layout.CBVH: 12, L.Layout.BKD16: 4,
               L.Layout.BVH4: 24, L.Layout.CWBVH: 48}

#: Results one launch can write before the host must read them.
RESULT_BUFFER = 1 << 16

def node_cycles(layout: L.Layout, cfg: EngineConfig) -> int:
    """Cycles a node test holds the traversal unit's issue slot: one (SPEC §1.2), or by plane
    tests in the area-aware variant."""
    p = cfg.trav_planes_per_cycle
    return -(-PLANE_TESTS[layout] // p) if p else 1


def _log2(n: int) -> int:
    return n.bit_length() - 1


class Engine(Launches):
    """One simulated RTE on one structure, resident on an OpenCL device.

    ``event_capacity`` > 0 records the first that many events as (EventKind, value) pairs, in
    order: cache requests (value: a byte address) and, with treelets, every load (the treelet it
    took from) and scheduler switches (the treelet switched to, its queue size; with at most 64
    treelets preceded by the size of every queue the decision saw). With treelets the image is re-laid (``self.image``) unless
    ``treelets`` gives the partition it already has. ``pool_capacity``: the treelet pool's first
    size (it grows on demand). ``shade_eagerly`` (a test of exactness) stops for shading at
    every load while the shader has rays to store that the engine has not seen: it must change
    no counter. ``costs`` > 0 keeps each of that many ray ids' costs (``ray_costs``,
    kernels/engine_costs.h), which changes no counter either.
    """

    def __init__(self, image: AccelImage, rt: Runtime, config: EngineConfig | None = None,
                 event_capacity: int = 0, treelets: Treelets | None = None, pool_capacity: int = 0,
                 shade_eagerly: bool = False, costs: int = 0):
        keep_host_memory()
        self.rt = rt
        self.cost_ids = costs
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
        self.pool_start = (pool_capacity or POOL_START) if cfg.treelets else 1
        n = self.treelets.count if self.treelets else 0
        self.tournament_levels = max(0, (max(n, 1) - 1).bit_length())  # the scheduler's tree
        self.shade_eagerly = shade_eagerly
        self.memory_map = MemoryMap(image.nbytes, self.ring_slots, self.res_cap, n, self.counted_sizes(),
                                    self.record_stack, max(cfg.mem_channels, 1),
                                    cfg.units * cfg.threads * self.stack_cap if cfg.stack_spill else 0,
                                    leaf_record_bytes(image, cfg.leaf_fetch))
        cfg.check_prefetch(image.layout in (L.Layout.BKD, L.Layout.BKD16))
        check_units_fit(cfg, rt, self.stack_cap)
        # Every large buffer is sized before the kernel compiles, so a refusal costs nothing.
        rt.check_fits(self.ring_slots * Q.QUEUE_RAY.itemsize,
                      f"the engine's input queue (queue_capacity={cfg.queue_capacity})")
        for c in ("l1_node", "l1_vertex") + (("l2",) if cfg.l2 else ()):
            rt.check_fits(self._cache_ways(c) * R.CACHE_WAY.itemsize,
                          f"the {c} cache ({c}_kb={getattr(cfg, c + '_kb')})")
            rt.check_fits(self._cache_ways(c) * R.CACHE_FILL.itemsize,
                          f"the {c} cache's fill cycles ({c}_kb={getattr(cfg, c + '_kb')})")
        # A kernel object of its own: its arguments are this engine's buffers, set once.
        self.kernel = rt.new_kernel("engine.cl", "engine_run", self._defines(event_capacity > 0))
        ctx = rt.context
        mf = cl.mem_flags
        self.d_image = rt.to_device(image.to_bytes(), f"the {image.layout.name} image")
        self.d_ring = cl.Buffer(ctx, mf.READ_WRITE, self.ring_slots * Q.QUEUE_RAY.itemsize)
        self.d_ring_loaded_at = rt.to_device(np.zeros(self.ring_slots, np.uint64), "input queue", True)
        self.d_results = cl.Buffer(ctx, mf.WRITE_ONLY, self.res_cap * Q.RESULT.itemsize)
        n_threads = cfg.threads * self.units
        self.d_threads = rt.to_device(np.zeros(n_threads, R.ENGINE_THREAD), "threads", True)
        self.d_stacks = rt.to_device(np.zeros(n_threads * self.stack_cap, R.STACK_ENTRY), "stacks", True)
        self.d_caches = [rt.to_device(self._empty_cache(c), c, True) for c in CACHES]
        # A way's fill cycle is written at its miss, before any lookup can read it: the fill
        # cycles start (and, unlike the ways, stay after reset_memory) as they are.
        self.d_fills = [rt.to_device(np.zeros(self._cache_ways(c), R.CACHE_FILL), f"{c} fill cycles", True)
                        for c in CACHES]
        self.state = np.zeros(1, R.ENGINE_STATE)
        s = self.state[0]
        s["ring_slots"], s["capacity"], s["res_cap"] = self.ring_slots, cfg.queue_capacity, self.res_cap
        self.d_state = rt.to_device(self.state, "engine state", True)
        regs = np.zeros(self.units, R.UNIT_STATE)
        regs["active"] = R.LIST_END
        self.d_unit_regs = rt.to_device(regs, "unit registers", True)
        self.d_channels = rt.to_device(self._idle_channels(), "memory channels", True)
        self.d_counters = rt.to_device(np.zeros((self.units + 1, len(counters.NAMES)), np.uint64), "counters", True)
        self.d_histogram = rt.to_device(np.zeros((self.units, LATENCY_BINS), np.uint64), "latency histogram", True)
        self.event_capacity = event_capacity
        self.d_events = cl.Buffer(ctx, mf.READ_WRITE, max(event_capacity, 1) * 8)
        self.d_event_count = rt.to_device(np.zeros(1, np.uint32), "event count", True)
        # What the threads wait for: four tournament trees of 2 x 2^THREAD_INDEX_BITS keys per
        # unit (kernels/engine.cl TREE_NODES), rebuilt by every launch.
        tree_bytes = self.units * 4 * 2 * (1 << self._thread_index_bits()) * 8
        rt.check_fits(tree_bytes, "the threads' wait trees")
        self.d_thread_trees = cl.Buffer(ctx, mf.READ_WRITE, tree_bytes)
        self._treelet_buffers()
        self.spawn_first = np.zeros(0, np.uint32)
        self.d_spawn_first = cl.Buffer(ctx, mf.READ_ONLY, 4)
        self.d_prepared = cl.Buffer(ctx, mf.READ_ONLY, Q.QUEUE_RAY.itemsize)
        cost_words = max(costs, 1) * len(R.RayCost)
        rt.check_fits(cost_words * 4, f"the per-ray costs of {costs:,} rays (--heatmap)")
        self.d_costs = rt.to_device(np.zeros(cost_words if costs else 1, np.uint32), "per-ray costs", True)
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
                self.d_threads, self.d_stacks, *self.d_caches, *self.d_fills, self.d_state,
                self.d_unit_regs, self.d_channels, self.d_counters, self.d_histogram,
                self.d_events, self.d_event_count, np.uint32(self.event_capacity),
                self.d_starts, self.d_queues, self.d_tournament, self.pool.d_records,
                self.pool.d_stacks, self.pool.d_chunks, self.d_lane_stacks, self.d_thread_trees,
                self.d_spawn_first, self.d_prepared, self.d_costs, np.uint64(0))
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
        # kernels/engine_queues.h: leaf t holds ~size << 32 | t, every queue empty at first;
        # leaves past the treelets hold nothing (all ones), inner nodes the least below.
        leaves = 1 << self.tournament_levels
        tour = np.full(2 * leaves, np.iinfo(np.uint64).max, np.uint64)
        tour[leaves:leaves + n] = np.uint64(0xFFFFFFFF << 32) | np.arange(n, dtype=np.uint64)
        for i in range(leaves - 1, 0, -1):
            tour[i] = min(tour[2 * i], tour[2 * i + 1])
        self.d_tournament = rt.to_device(tour, "treelet scheduler", True)
        self.pool = TreeletPool(rt, self.pool_start, n, self.record_stack)
        own = cfg.threads * self.units * R.PACKET * self.record_stack if self.defer else 1
        self.d_lane_stacks = cl.Buffer(rt.context, cl.mem_flags.READ_WRITE, own * R.TREELET_ENTRY.itemsize)
        s = self.state[0]
        s["active"] = R.LIST_END
        s["n_treelets"] = n
        s["pool_cap"] = self.pool.cap
        s["pool_free"] = s["pool_rest"] = R.LIST_END
        s["pool_fresh"] = 0
        s["chunk_free"] = 0

    def _thread_index_bits(self) -> int:
        """Bits of a thread's index in its unit (keys of the wait trees)."""
        return max(1, (self.config.threads - 1).bit_length())

    def _defines(self, events: bool) -> tuple:
        cfg = self.config
        d = {
            "PACKET": R.PACKET, "ACCEL": int(self.image.layout), "VERTEX_LAYOUT": int(self.image.vertex_layout),
            "GEOM_INDEX_CYCLES": cfg.geom_index_cycles, "THREADS": cfg.threads,
            "STACK_ENTRIES": cfg.stack_entries, "STACK_CAP": self.stack_cap,
            "STACK_SPILL": int(cfg.stack_spill), "TRAV_LAT": cfg.trav_latency,
            "GEOM_LAT": cfg.geom_latency, "GEOM_CYCLES": cfg.geom_cycles_per_ray * R.PACKET,
            "GEOM_CYCLES_PER_RAY": cfg.geom_cycles_per_ray, "GEOM_SKIP_MASKED": int(cfg.geom_skip_masked),
            "IO_LAT": cfg.io_latency, "MEM_LAT": cfg.mem_latency, "L2": int(cfg.l2),
            "L2_LAT": cfg.l2_latency, "EVENTS": int(events),
            "THREAD_INDEX_BITS": self._thread_index_bits(),
            "NODE_CYCLES": node_cycles(self.image.layout, cfg), "LEAF_FETCH": int(cfg.leaf_fetch),
            "TREELET_PREFETCH": PREFETCH_TARGETS.index(cfg.treelet_prefetch),
            "PREFETCH_BYTES": cfg.treelet_prefetch_bytes, "PREFETCH_VERTICES": int(cfg.treelet_prefetch_vertices),
            "SCHEDULER": SCHEDULERS[cfg.scheduler].kernel_id,
            "TREELETS": int(cfg.treelets), "CROSSING_DEFER": int(self.defer),
            "RAY_STACK": self.record_stack, "RECORD_STACK": self.record_stack,
            "RUN_LIMIT": max(1, cfg.stack_entries // R.PACKET),
            "TOURNAMENT_LEVELS": self.tournament_levels, "SHADE_EAGERLY": int(self.shade_eagerly),
            "UNITS": self.units, "IO_CYCLES": cfg.io_cycles_per_thread, "LATENCY_BINS": LATENCY_BINS,
            "LATENCY_LINEAR_SHIFT": LATENCY_LINEAR_SHIFT, "LATENCY_OCTAVE_SHIFT": LATENCY_OCTAVE_SHIFT,
            "MEM_CHANNELS": max(cfg.mem_channels, 1), "MEM_INTERLEAVE_SHIFT": _log2(MEM_INTERLEAVE),
            "MEM_FP_PER_BYTE": self.mem_fp_per_byte(), "MEM_ROW_BYTES": cfg.mem_row_bytes,
            "MEM_ROW_HIT": cfg.mem_row_hit, "MEM_ROW_MISS": cfg.mem_row_miss,
            "CALENDAR_SLOTS": R.CALENDAR_SLOTS, "L1_PORTS": cfg.l1_ports or 0,
            "L2_BANKS": cfg.l2_banks, "L2_PORTS": (cfg.l2_ports or 0) if cfg.l2 else 0,
            "MAX_LEAF_TRIANGLES": MAX_LEAF_SIZE, "ATTRIBUTE": int(self.cost_ids > 0),
            "RAY_COSTS": len(R.RayCost), "COST_SHARE": R.COST_SHARE,
            "RESULT_SLOTS": self.res_cap, **self.memory_map.defines(),
            **{f"{k.upper()}_BYTES": v for k, v in self.counted_sizes().items()
               if k != "queue_pointer"}, "POINTER_BYTES": self.counted_sizes()["queue_pointer"],
        }
        for cache, prefix in (("l1_node", "L1N"), ("l1_vertex", "L1V"), ("l2", "L2")):
            sets, ways, line = cfg.cache_geometry(cache)
            d.update({f"{prefix}_SETS": sets, f"{prefix}_WAYS": ways, f"{prefix}_SHIFT": _log2(line)})
        return tuple((k, str(v)) for k, v in d.items()) + counters.defines() + R.enum_defines()

    def _cache_ways(self, cache: str) -> int:
        """The ways of ``cache`` in its buffer: every unit's L1, the L2 (a placeholder without)."""
        sets, ways, _ = self.config.cache_geometry(cache)
        if cache == "l2":
            return sets * ways if self.config.l2 else 1
        return sets * ways * self.units

    def _empty_cache(self, cache: str) -> np.ndarray:
        sets, ways, _ = self.config.cache_geometry(cache)
        n = self._cache_ways(cache)
        c = np.zeros(n, R.CACHE_WAY)
        c["tag"] = R.CACHE_EMPTY
        c["age"] = ways - 1 - np.arange(n, dtype=np.uint32) % ways
        return c

    def _idle_channels(self) -> np.ndarray:
        """The memory channels, then (finite L2 ports) the L2's banks, which keep calendars
        alike: nothing booked, no row open."""
        cfg = self.config
        channels = np.zeros(cfg.mem_channels + (cfg.l2_banks if cfg.l2 and cfg.l2_ports else 0), R.MEMORY_CHANNEL)
        channels["open_row"] = 0xFFFFFFFF
        return channels

    def reset_memory(self) -> None:
        """Empty every cache, forget the channels' bookings and open rows, and move the clock on
        to the first cycle at which every unit's parts are free (a frame that starts cold on a
        reused engine then counts exactly as on a new one); the bytes each channel moved stay
        counted."""
        q = self.rt.queue
        for buf, c in zip(self.d_caches, CACHES):
            cl.enqueue_copy(q, buf, self._empty_cache(c))
        moved = self.channel_bytes()
        channels = self._idle_channels()
        channels["bytes"][:len(moved)] = moved
        cl.enqueue_copy(q, self.d_channels, channels)
        regs = np.empty(self.units, R.UNIT_STATE)
        cl.enqueue_copy(q, regs, self.d_unit_regs)
        q.finish()
        free = max(int(regs[f].max()) for f in ("trav_free", "geom_free", "io_free"))
        self.state[0]["now"] = max(self.now, free)

    def reset_maxima(self) -> None:
        """Counters that keep a maximum (``counters.is_maximum``) start again from 0, so that a
        frame reports its own."""
        rows = np.empty((self.units + 1, len(counters.NAMES)), np.uint64)
        q = self.rt.queue
        cl.enqueue_copy(q, rows, self.d_counters)
        rows[:, [counters.is_maximum(n) for n in counters.NAMES]] = 0
        cl.enqueue_copy(q, self.d_counters, rows)
        q.finish()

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

    def counted_sizes(self) -> dict[str, int]:
        """Bytes counted per record moved through main memory (``records.counted_sizes``)."""
        return R.counted_sizes(self.two_level)

    @property
    def defer_onchip_bytes(self) -> int:
        """On-chip bytes the defer crossing adds: every ray's own stack of deferred subtrees."""
        if not self.defer:
            return 0
        return self.config.threads * R.PACKET * self.record_stack * self.counted_sizes()["treelet_entry"]

    def ray_costs(self) -> np.ndarray:
        """Each ray's costs (``costs`` ray ids were asked for): uint32 (ids, ``RayCost``), shared
        costs in 1/``COST_SHARE`` units, latency in cycles modulo 2^32."""
        if not self.cost_ids:
            raise InternalError("ray_costs: the engine was made without costs=")
        out = np.empty((self.cost_ids, len(R.RayCost)), np.uint32)
        cl.enqueue_copy(self.rt.queue, out, self.d_costs)
        self.rt.queue.finish()
        return out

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
        out = np.empty(self.config.mem_channels + (self.config.l2_banks if self.config.l2 and self.config.l2_ports else 0),
                       R.MEMORY_CHANNEL)
        cl.enqueue_copy(self.rt.queue, out, self.d_channels)
        return out["bytes"][:self.config.mem_channels].copy()

    def events(self) -> np.ndarray:
        """The recorded events, (n, 2) uint32: EventKind, value."""
        count = np.empty(1, np.uint32)
        cl.enqueue_copy(self.rt.queue, count, self.d_event_count)
        out = np.empty((int(count[0]), 2), np.uint32)
        if len(out):
            cl.enqueue_copy(self.rt.queue, out, self.d_events)
        self.rt.queue.finish()
        return out
