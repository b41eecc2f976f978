"""The reference model's per-ray costs (rule 54; ``RayCost``, the heat maps' figures): a mixin of
``ReferenceEngine``, as kernels/engine_costs.h keeps them, from the same rules but none of its
code. A fetch's costs (its bytes, the L1 requests and misses and the L2 misses it made, a node
fetch) go in equal twelfths to the thread's active rays whose interval is open, or to all its
active rays if none is; a ray's triangle tests and latency are its own."""

from __future__ import annotations

import numpy as np

from rtecl.engine.records import COST_SHARE, RayCost
from rtecl.refmodel.treelets import ACTIVE


class CostModel:
    """Per-ray costs (a mixin: ``self.costs`` is None, or int64 (ray ids, RayCost))."""

    def cost_mark(self, unit):
        """The counters a fetch's costs come from, before it."""
        c = unit.c
        return (c["l1_node_access"] + c["l1_vertex_access"], c["l1_node_miss"] + c["l1_vertex_miss"],
                c["l2_node_miss"] + c["l2_vertex_miss"], c["l1_node_merged"] + c["l1_vertex_merged"])

    def share_fetch(self, unit, t, mark, kind, nbytes):
        """Rule 54: a fetch since ``mark`` of ``nbytes`` of ``kind``, shared over ``t``'s rays."""
        if self.costs is None:
            return
        lanes = [q for q in range(4) if t.lane_state[q] == ACTIVE and t.near[q] <= t.far[q]] or \
            [q for q in range(4) if t.lane_state[q] == ACTIVE]
        if not lanes:
            return
        share = COST_SHARE // len(lanes)
        now = self.cost_mark(unit)
        for q in lanes:
            row = self.costs[t.id[q]]
            row[kind] += nbytes * share
            row[RayCost.L1_REQUESTS] += (now[0] - mark[0]) * share
            row[RayCost.L1_NODE_MISSES if kind == RayCost.NODE_BYTES else RayCost.L1_VERTEX_MISSES] += \
                (now[1] - mark[1]) * share
            row[RayCost.L2_MISSES] += (now[2] - mark[2]) * share
            row[RayCost.L1_MERGED] += (now[3] - mark[3]) * share
            if kind == RayCost.NODE_BYTES:
                row[RayCost.NODE_FETCHES] += share

    def ray_cost(self, ray_id, kind, amount):
        """Rule 54: a ray's own cost (a triangle test in twelfths, its latency in cycles)."""
        if self.costs is not None:
            self.costs[ray_id, kind] += amount

    def ray_costs(self) -> np.ndarray:
        """Each ray's costs as the kernel reports them: uint32 (ids, RayCost), latency modulo 2^32."""
        return (self.costs % (1 << 32)).astype(np.uint32)
