"""A unit's threads and what each waits for, in the reference model (docs/reference_rules.md,
rules 7-9)."""

from __future__ import annotations

import heapq

from rtecl.engine import counters as C
from rtecl.refmodel.memory import Cache
from rtecl.refmodel.treelets import EMPTY

IDLE, TRAV, GEOM, DONE = "idle", "trav", "geom", "done"


class Thread:
    """A thread of 4 lanes: its rays, stack and what it waits for; with treelets also its
    treelet, each lane's record slot (stop) or own stack (defer)."""

    __slots__ = (
        "best_t",
        "far",
        "fetched",
        "hit",
        "id",
        "idx",
        "indexed",
        "inst",
        "lane_stack",
        "lane_state",
        "memwait",
        "near",
        "nrays",
        "pop",
        "pre",
        "ray",
        "ready",
        "ref",
        "rflags",
        "since",
        "slot",
        "spawn",
        "stack",
        "state",
        "tmax",
        "tmin",
        "token",
        "treelet",
    )

    def __init__(self, idx):
        self.idx, self.state, self.ready, self.since, self.token = idx, IDLE, 0, 0, 0
        self.fetched = self.memwait = self.pop = self.indexed = False
        self.ref, self.stack, self.nrays = 0, [], 0
        self.treelet, self.slot = 0, [None] * 4
        self.lane_state, self.lane_stack = [EMPTY] * 4, [[] for _ in range(4)]
        self.ray = self.pre = self.tmin = self.tmax = None


class Unit:
    def __init__(self, index, cfg):
        self.index = index
        self.threads = [Thread(i) for i in range(cfg.threads)]
        self.heaps = {TRAV: [], GEOM: [], DONE: []}
        self.idle = list(range(cfg.threads))  # a heap of (index) with stale entries skipped
        self.n_idle = cfg.threads
        self.n_mem = {TRAV: 0, GEOM: 0}  # threads waiting for memory to go on in each part
        self.trav_free = self.geom_free = self.io_free = 0
        self.l1 = {"node": Cache(cfg, "l1_node"), "vertex": Cache(cfg, "l1_vertex")}
        self.c = dict.fromkeys(C.NAMES, 0)
        self.hist: dict[int, int] = {}

    def top(self, kind):
        """Rule 7: the least (ready, index) thread waiting for ``kind``, or None."""
        h = self.heaps[kind]
        while h:
            ready, i, tok = h[0]
            t = self.threads[i]
            if t.token == tok:
                return t
            heapq.heappop(h)
        return None

    def lowest_idle(self):
        """Rule 8: the idle thread of lowest index."""
        h = self.idle
        while h:
            t = self.threads[h[0]]
            if t.state == IDLE:
                return t
            heapq.heappop(h)
        return None

    def wait(self, t, was):
        """Thread t (which waited for ``was``) now waits for its state."""
        if was != t.state:
            self.n_idle += (t.state == IDLE) - (was == IDLE)
        t.token += 1
        if t.state == IDLE:
            heapq.heappush(self.idle, t.idx)
        else:
            heapq.heappush(self.heaps[t.state], (t.ready, t.idx, t.token))
