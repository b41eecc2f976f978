"""The reference model of the cycle-level engine: plain Python, event driven, written from
``docs/reference_rules.md`` (each rule's number is cited where it is implemented).

It produces every counter of ``rtecl.engine.counters.COUNTERS`` (per unit and for the machine),
the fill latency histogram and the bytes of each memory channel, for one frame of a host shader
(``rtecl.host.shaders``), which it calls synchronously at each result's cycle; with treelets
(flat and two-level images) also the treelet queues, their pool of records, both crossings and
the schedulers (``rtecl.refmodel.treelets``). The caches and main memory are
``rtecl.refmodel.memory``, a unit's threads ``rtecl.refmodel.threads``, its geometry unit
``rtecl.refmodel.geometry``. It shares with the
OpenCL engine only the host side (scenes, built images, shaders, the treelet partition and the
scheduler rules) and the declared layouts (``rtecl.layouts``, ``rtecl.engine.records``,
``rtecl.engine.memory.MemoryMap``); it reads no kernel macro.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from rtecl import layouts as L
from rtecl import queues as Q
from rtecl.engine import counters as C
from rtecl.engine import records as R
from rtecl.engine.config import EngineConfig
from rtecl.engine.records import RayCost
from rtecl.engine.memory import LATENCY_BINS, POOL_START, MemoryMap, leaf_record_bytes
from rtecl.errors import InputError
from rtecl.refmodel.costs import CostModel
from rtecl.refmodel.geometry import GeometryModel
from rtecl.refmodel.memory import Cache, Calendar, Channel, MemoryModel
from rtecl.refmodel.structures import Structure, ref_index
from rtecl.refmodel.threads import DONE, GEOM, IDLE, TRAV, Unit
from rtecl.refmodel.treelets import ACTIVE, EMPTY, RETIRED, TreeletQueues

NEVER = float("inf")
F32 = np.float32
INF32 = F32(np.inf)
PACKET = 4
RESULT_BUFFER = 1 << 16  # results one launch can hold: the result queue's slots (rule 13)
#: Ray-plane tests of one node test, by layout (SPEC §2).
PLANE_TESTS = {L.Layout.BKD: 4, L.Layout.NBVH: 6, L.Layout.CBVH: 12, L.Layout.BKD16: 4,
               L.Layout.BVH4: 24, L.Layout.CWBVH: 48}


class StackOverflow(InputError):
    """A thread's stack overflowed (spilling off)."""


@dataclasses.dataclass
class RefFrame:
    """What the reference produced for a frame (as rtecl.engine.frame.FrameResult)."""

    image: np.ndarray
    counters: dict
    cycles: int
    host_s: float
    unit_counters: list
    latency_histogram: np.ndarray
    channel_bytes: np.ndarray
    results: list  # (cycle, id, prim, t) in the order written
    loads: list = dataclasses.field(default_factory=list)  # treelets: (cycle, unit, treelet) of every load
    switches: list = dataclasses.field(default_factory=list)  # treelets: (cycle, unit, treelet, size)


class ReferenceEngine(MemoryModel, TreeletQueues, GeometryModel, CostModel):
    """One engine (``cfg.units`` units) on one built image. With treelets the image is re-laid
    by its partition, unless ``treelets`` gives the partition the (re-laid) image already has;
    ``pool_capacity``: the treelet pool's first size (as ``rtecl.engine.engine.Engine``'s)."""

    def __init__(self, image, config: EngineConfig | None = None, treelets=None, pool_capacity: int = 0,
                 costs: int = 0):
        self.cfg = cfg = config or EngineConfig()
        #: Rule 54: per-ray costs of ``costs`` ray ids (None: not kept).
        self.costs = np.zeros((costs, len(RayCost)), np.int64) if costs else None
        self.treelets = None
        if cfg.treelets:
            from rtecl.accel.treelets import partition

            if treelets is None:
                image, treelets = partition(image, cfg.treelet_bytes, cfg.treelet_partition, cfg.treelet_charge)
            self.treelets = treelets
        self.image = image
        self.s = Structure(image)
        self.units = [Unit(u, cfg) for u in range(cfg.units)]
        self.l2 = Cache(cfg, "l2") if cfg.l2 else None
        self.shared = dict.fromkeys(C.NAMES, 0)
        layout = L.Layout(int(image.layout))
        p = cfg.trav_planes_per_cycle
        self.node_cycles = -(-PLANE_TESTS[layout] // p) if p else 1
        self.geom_cycles = cfg.geom_cycles_per_ray * PACKET
        depth = int(image.header["max_depth"])
        deepest = depth * (L.MAX_CHILDREN[layout] - 1)
        self.stack_cap = max(cfg.stack_entries, deepest + 1) if cfg.stack_spill else cfg.stack_entries
        self.sizes = R.counted_sizes(self.s.two_level)
        self.ring_slots = cfg.queue_capacity + cfg.staging_records
        self.result_slots = RESULT_BUFFER + PACKET * cfg.threads * cfg.units
        n_tl = self.treelets.count if self.treelets else 0
        # A stopping ray's record holds at most its whole stack and its next node; a deferring
        # ray's own stack (and so its record) has the configured size.
        if cfg.treelets:
            self.record_stack = cfg.ray_stack_entries if cfg.treelet_crossing == "defer" else deepest + 2
        else:
            self.record_stack = 1
        cfg.check_prefetch(L.Layout(int(image.layout)) in (L.Layout.BKD, L.Layout.BKD16))
        self.map = MemoryMap(image.nbytes, self.ring_slots, self.result_slots, n_tl, self.sizes,
                             self.record_stack, max(cfg.mem_channels, 1),
                             cfg.units * cfg.threads * self.stack_cap if cfg.stack_spill else 0,
                             leaf_record_bytes(image, cfg.leaf_fetch))
        self.defer = False
        self.loads, self.switches = [], []
        if cfg.treelets:
            self.setup_treelets(self.treelets, pool_capacity or POOL_START)
        self.n_channels = max(cfg.mem_channels, 1)
        self.fp_per_byte = max(1, round(65536 * cfg.clock_ghz * cfg.mem_channels / cfg.mem_gbs)) if cfg.mem_gbs else 0
        self.channel_model = bool(self.fp_per_byte or cfg.mem_row_bytes)
        self.channels = [Channel(R.CALENDAR_SLOTS) for _ in range(self.n_channels)]
        self.banks = [Calendar(R.CALENDAR_SLOTS) for _ in range(cfg.l2_banks)]
        # The input queue (rules 11, 12): every store in order, [head, stored) in the queue.
        self.ring: list = []
        self.ring_cycle: list = []
        self.head = self.stored = 0
        self.loaded_at: list = []
        self.results_written = 0
        self.results: list = []
        self.now = 0
        self.shader = None

    # ---------------------------------------------------------------- the input queue (rules 10-13)

    def store(self, records, cycles):
        """The shader stores rays (submitted at ``cycles``), in order."""
        for rec, cyc in zip(records, cycles):
            self.ring.append(rec)
            self.ring_cycle.append(int(cyc))
        self.admit()

    def admit(self):
        """Rule 11: waiting stores enter while the queue has room."""
        cap = self.cfg.queue_capacity
        while self.stored < len(self.ring) and self.stored - self.head < cap:
            k = self.stored
            at = self.ring_cycle[k]
            if k >= cap:
                at = max(at, self.loaded_at[k - cap])
            self.shared["store_cycle_sum"] += at
            self.ray_cost(int(self.ring[k]["id"]), RayCost.LATENCY, -at)
            self.transfer(self.map.ring + (k % self.ring_slots) * self.sizes["queue_ray"], self.sizes["queue_ray"], at)
            self.pointer_update(self.map.ring_pointers + self.sizes["queue_pointer"], at)  # the tail
            self.stored = k + 1

    def queue_size(self):
        return self.stored - self.head

    def load(self, unit, t, now):
        """Rule 10: up to 4 rays from the input queue into idle thread t."""
        n = min(4, self.queue_size())
        s = self.s
        recs = self.ring[self.head:self.head + n]
        first = recs[0]
        t.id, t.rflags, t.spawn = [0] * 4, [0] * 4, [0] * 4
        t.lane_state = [ACTIVE if k < n else EMPTY for k in range(4)]
        t.slot, t.lane_stack, t.treelet = [None] * 4, [[] for _ in range(4)], 0
        t.ray, t.pre, t.tmin, t.tmax = [], [], [], []
        near, far = [], []
        for k in range(4):
            q = recs[k] if k < n else first
            ray = q["ray"]
            t.ray.append(ray)
            t.pre.append(s.prepare(ray))
            t.tmin.append(F32(ray["tmin"]))
            t.tmax.append(F32(ray["tmax"]))
            if k < n:
                t.id[k], t.rflags[k], t.spawn[k] = int(q["id"]), int(q["flags"]), int(q["spawn"])
                near.append(F32(ray["tmin"]))
                far.append(F32(ray["tmax"]))
            else:
                near.append(F32(1.0))
                far.append(F32(0.0))
        t.best_t = [INF32] * 4
        t.hit = [(INF32, -1, F32(0), F32(0))] * 4
        t.inst = [0] * 4
        arrived = now
        for i in range(n):
            self.loaded_at.append(now)
            addr = self.map.ring + ((self.head + i) % self.ring_slots) * self.sizes["queue_ray"]
            arrived = max(arrived, self.transfer(addr, self.sizes["queue_ray"], now)[1])
        self.pointer_update(self.map.ring_pointers, now)  # the head
        self.head += n
        unit.c["input_rays_loaded"] += n
        self.admit()
        unit.c["rays_loaded"] += n
        unit.c["threads_loaded"] += 1
        ref, near, far = s.root(t.pre, near, far)
        t.near, t.far = list(near), list(far)
        t.stack, t.nrays = [], n
        t.fetched = t.memwait = t.pop = t.indexed = False
        t.ready = max(now + self.cfg.io_latency, arrived)
        t.ref = ref
        t.state = DONE if not any(a <= b for a, b in zip(near, far)) else (TRAV if self.fetched(ref) else GEOM)

    def write_result(self, unit, t, k, now):
        """Rule 13: lane k's result, then the shader's stores for it."""
        at = self.map.results + (self.results_written % self.result_slots) * self.sizes["result"]
        self.results_written += 1
        size = self.sizes["result"]
        self.transfer(at, size, now)  # the IO unit's store at the result queue's tail
        self.pointer_update(self.map.result_pointers + self.sizes["queue_pointer"], now)
        self.transfer(at, size, now)  # the shader's read from its head
        self.pointer_update(self.map.result_pointers, now)
        unit.c["rays_finished"] += 1
        unit.c["result_cycle_sum"] += now
        self.ray_cost(t.id[k], RayCost.LATENCY, now)
        ht, prim, hu, hv = t.hit[k]
        self.results.append((now, t.id[k], prim, ht))
        res = np.zeros(1, Q.RESULT)
        res["hit"]["t"], res["hit"]["prim"], res["hit"]["u"], res["hit"]["v"] = ht, prim, hu, hv
        res["id"], res["spawn"], res["cycle"] = t.id[k], t.spawn[k], now
        spawned, cycles = self.shader.shade(res)
        if len(spawned):
            self.store(spawned, cycles)

    # ---------------------------------------------------------------- the IO unit (rules 8-9)

    def retire(self, unit, t, now):
        """Rules 8-9, 13 (and with treelets 41, 43): each active lane of finished thread t is
        stored for its next treelet, or its result is written, in lane order."""
        while self.defer and self.pool.used + t.nrays > self.pool.cap:
            self.pool.grow()  # rule 37
        for k in range(t.nrays):
            if t.lane_state[k] != ACTIVE:
                continue
            t.lane_state[k] = RETIRED
            if self.treelets and self.retire_lane(unit, t, k, now):
                continue
            self.write_result(unit, t, k, now)

    def io_cycle(self, unit, now):
        """Rules 8, 44: the IO unit retires the finished threads, then loads an idle thread
        from the input queue or (treelets) from the queue the scheduler picks."""
        while True:
            t = unit.top(DONE)
            if t is None or t.ready > now:
                break
            self.retire(unit, t, now)
            t.state, t.since = IDLE, now
            unit.wait(t, DONE)
        if unit.n_idle and unit.io_free <= now and not self.no_rays():
            t = unit.lowest_idle()
            unit.c["tc_idle"] += now - t.since
            q = self.schedule(unit, now) if self.treelets else 0
            if q == 0 and not (self.treelets and self.queues[0]):
                self.load(unit, t, now)  # the root treelet's queue takes its records first
            else:
                self.load_from_treelet(unit, t, q, now)
            unit.wait(t, IDLE)
            unit.io_free = now + self.cfg.io_cycles_per_thread

    # ---------------------------------------------------------------- traversal (rules 14-17)

    def push(self, unit, t, entry):
        """A push (rule 17): an overflow past the on-chip entries is an error unless spilled."""
        sp = len(t.stack)
        if sp >= self.stack_cap or (not self.cfg.stack_spill and sp >= self.cfg.stack_entries):
            raise StackOverflow(f"ray {t.id[0]}: engine stack overflow ({self.cfg.stack_entries} entries)")
        t.stack.append(entry)

    def fetched(self, ref):
        """Rule 16a: whether the traversal unit fetches ref's record (an inner node; with
        leaf_fetch, a B-KD leaf too)."""
        kind = self.s.kind(ref)
        return kind == "inner" or (kind == "leaf" and self.cfg.leaf_fetch)

    def fetch_node(self, unit, ref, now):
        """Rule 16: every L1 line of the node (rule 16a: or leaf record), in ascending order:
        (the cycle all are there, the requests made)."""
        if self.s.kind(ref) == "inner":
            addr = self.s.node_addr(ref)
        else:  # rule 16a: leaf records in triangle order, in their own region
            addr = self.map.leaves + ref_index(ref) * self.s.node_bytes
        nb = self.s.node_bytes
        cache = unit.l1["node"]
        ready = now
        lines = range(addr >> cache.shift, ((addr + nb - 1) >> cache.shift) + 1)
        for k, line in enumerate(lines):
            ready = max(ready, self.l1_request(unit, "node", line << cache.shift, now, k))
        unit.c["node_fetches"] += 1
        unit.c["l1_node_bytes"] += nb
        return ready, len(lines)

    def trav_pass(self, unit, t, now):
        """One traversal pass (rules 14-17); the cycles it holds the issue slot."""
        c, s, cfg = unit.c, self.s, self.cfg
        stops = self.treelets is not None and not self.defer
        c["tc_trav_wait"] += now - t.ready
        c["trav_passes"] += 1
        se = cfg.stack_entries
        lines = 0
        tested = now
        if not t.fetched:
            t.memwait = False
            if t.pop:
                sp0 = len(t.stack)
                while True:
                    found, ref, near, far, sp = s.pop(t.stack, t.best_t)
                    if not found:  # rule 14: the rays are finished
                        t.stack = []
                        t.state = DONE
                        t.ready = self.spill(unit, t, se, sp0, True, now) if sp0 > se else now
                        return 1
                    if not (stops and self.outside(t.treelet, ref)):
                        break
                    self.stop_lanes(unit, t, ref, list(near), list(far), now)  # rule 40
                t.ref, t.near, t.far = ref, list(near), list(far)
                t.pop = False
                if sp0 > max(sp, se):  # rule 14: spilled entries are read before going on
                    t.memwait = True
                    t.ready = self.spill(unit, t, max(sp, se), sp0, True, now)
                    c["tc_trav_mem"] += t.ready - now
                    return 1
            kind = s.kind(t.ref)
            if not self.fetched(t.ref):
                if kind == "exit":  # rule 15
                    t.pre = [s.prepare(r) for r in t.ray]
                    t.inst = [0] * 4
                    t.pop = True
                    t.state = TRAV
                else:
                    t.state = GEOM
                t.ready = now + cfg.trav_latency
                c["tc_trav_pipe"] += cfg.trav_latency
                return 1
            mark = self.cost_mark(unit)
            r, lines = self.fetch_node(unit, t.ref, now)
            self.share_fetch(unit, t, mark, RayCost.NODE_BYTES, self.s.node_bytes)
            tested = self.accepted(now, lines - 1)
            if r > tested:  # rule 16: a miss
                t.fetched = t.memwait = True
                t.ready = r
                c["tc_trav_mem"] += r - now
                return self.port_cycles(lines)
        t.fetched = t.memwait = False
        if s.kind(t.ref) == "leaf":  # rule 16a: the leaf's record is in; no node test
            t.state = GEOM
            t.ready = tested + cfg.trav_latency
            c["tc_trav_pipe"] += t.ready - now
            return self.port_cycles(lines) if lines else 1
        busy = max(self.node_cycles, self.port_cycles(lines) if lines else 0)
        n, ref, near, far, pushed = s.step(t.pre, t.ref, t.near, t.far)
        go, pushed = n > 0, pushed[:max(n - 1, 0)]
        if self.defer:
            go, pushed = self.defer_children(unit, t, n, ref, near, far, pushed)  # rule 42
        sp_before = len(t.stack)
        for e in pushed:
            self.push(unit, t, e)
            c["max_stack_depth"] = max(c["max_stack_depth"], len(t.stack))
        sp = len(t.stack)
        spilled = self.spill(unit, t, max(sp_before, se), sp, False, now) if sp > max(sp_before, se) else now
        if go and stops and self.outside(t.treelet, ref):  # rule 40: the next node is in another treelet
            self.stop_lanes(unit, t, ref, list(near), list(far), now)
            go = False
        if go:
            t.ref, t.near, t.far = ref, list(near), list(far)
        else:
            t.pop = True
        t.state = GEOM if (go and not self.fetched(ref)) else TRAV
        t.ready = max(tested + cfg.trav_latency, spilled)
        c["tc_trav_pipe"] += t.ready - now
        return busy

    # ---------------------------------------------------------------- time (rules 1-6)

    def classify_idle(self, unit, now, until, queue_empty):
        """Rule 2: cycles [now, until) in which a part issues nothing, by cause."""
        other = "norays" if unit.n_idle and queue_empty else "other"
        for part, free in (("trav", unit.trav_free), ("geom", unit.geom_free)):
            idle = until - max(now, free)
            if idle > 0:
                unit.c[f"{part}_idle_" + ("mem" if unit.n_mem[part] else other)] += idle
        unit.trav_free = max(unit.trav_free, until)
        unit.geom_free = max(unit.geom_free, until)

    def unit_events(self, unit, now, queue_empty):
        e = NEVER
        t = unit.top(TRAV)
        if t is not None:
            e = min(e, max(t.ready, unit.trav_free))
        t = unit.top(GEOM)
        if t is not None:
            e = min(e, max(t.ready, unit.geom_free))
        t = unit.top(DONE)
        if t is not None:
            e = min(e, t.ready)
        if unit.n_idle and not queue_empty:
            e = min(e, max(now, unit.io_free))
        return e

    def issue(self, unit, kind, now):
        """Rules 3, 6: the part ``kind`` issues its first thread; busy for what it holds."""
        t = unit.top(kind)
        was = (t.state, t.memwait)
        busy = self.trav_pass(unit, t, now) if kind == TRAV else self.geom_pass(unit, t, now)
        unit.c[f"{kind}_busy_cycles"] += busy
        if kind == TRAV:
            unit.trav_free = now + busy
        else:
            unit.geom_free = now + busy
        if was[1]:
            unit.n_mem[was[0]] -= 1
        if t.memwait:
            unit.n_mem[t.state] += 1
        unit.wait(t, kind)

    def due(self, unit, now):
        """Rule 3: whether the traversal and the geometry unit are due to issue."""
        t = unit.top(TRAV)
        trav_due = t is not None and max(t.ready, unit.trav_free) <= now
        t = unit.top(GEOM)
        return trav_due, t is not None and max(t.ready, unit.geom_free) <= now

    def unit_cycle(self, unit, now):
        """Rule 3: decide what is due, then the IO unit, traversal, geometry."""
        trav_due, geom_due = self.due(unit, now)
        self.io_cycle(unit, now)
        while trav_due and self.treelets and not self.defer and self.pool.used + PACKET > self.pool.cap:
            # Rule 37: a traversal pass may store 4 rays; the pool grows and the unit's cycle
            # starts again, from what is due now and its IO unit.
            self.pool.grow()
            trav_due, geom_due = self.due(unit, now)
            self.io_cycle(unit, now)
        if trav_due:
            self.issue(unit, TRAV, now)
        while geom_due and self.instance_pool_full(unit):
            # Rule 51: so may an instance's pass (stop crossing); the unit's cycle starts again
            # after the pool grows, its traversal pass already issued.
            self.pool.grow()
            trav_due, geom_due = self.due(unit, now)
            self.io_cycle(unit, now)
            if trav_due:
                self.issue(unit, TRAV, now)
        if geom_due:
            self.issue(unit, GEOM, now)

    def instance_pool_full(self, unit):
        """Rule 51: the geometry unit's next pass is an instance's that may store 4 rays."""
        if not self.treelets or self.defer or self.pool.used + PACKET <= self.pool.cap:
            return False
        t = unit.top(GEOM)
        return t is not None and self.s.kind(t.ref) == "instance"

    def run(self, shader, pixels: np.ndarray | None = None) -> RefFrame:
        """One frame of ``shader`` (rule 12: its primary rays stored at cycle 0); ``pixels``: the
        frame's pixels in the order they are stored (default: all, in order)."""
        began = time.perf_counter()
        self.shader = shader
        primaries = shader.begin(np.arange(shader.n_pixels) if pixels is None else np.asarray(pixels, np.int64))
        self.store(primaries, np.zeros(len(primaries), np.int64))
        now = self.now
        while True:
            queue_empty = self.no_rays()
            nxt = min(self.unit_events(u, now, queue_empty) for u in self.units)
            if nxt == NEVER:
                break
            for u in self.units:
                self.classify_idle(u, now, nxt, queue_empty)
            now = self.now = nxt
            for u in self.units:
                self.unit_cycle(u, now)
        for u in self.units:
            for t in u.threads:
                if t.state == IDLE:
                    u.c["tc_idle"] += now - t.since
        rows = [self.shared] + [u.c for u in self.units]
        totals = {n: (max(r[n] for r in rows) if C.is_maximum(n) else sum(r[n] for r in rows)) for n in C.NAMES}
        totals["rays_submitted"] = len(self.ring)
        hist = np.zeros(LATENCY_BINS, np.uint64)
        for u in self.units:
            for b, v in u.hist.items():
                hist[b] += v
        chan = np.array([ch.bytes for ch in self.channels], np.uint64)
        last = self.results[-1][0] if self.results else 0  # rule 5: from the first store (cycle 0)
        return RefFrame(shader.image(), totals, last, time.perf_counter() - began,
                        [dict(u.c) for u in self.units], hist, chan, self.results, self.loads, self.switches)


def simulate_reference(scene, image, camera, ao, config: EngineConfig, shader: str = "tail",
                       in_flight: int = 1) -> RefFrame:
    """One AO frame on the reference model (as rtecl.engine.simulation.simulate, online)."""
    from rtecl.host.shaders import SHADERS

    kwargs = {"in_flight": in_flight} if shader == "continuation" else {}
    sh = SHADERS[shader](scene, camera.rays(), ao, **kwargs)
    with np.errstate(all="ignore"):
        return ReferenceEngine(image, config).run(sh)
