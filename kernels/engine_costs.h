/* Per-ray costs (ATTRIBUTE=1: rtecl/engine/records.py RayCost, the heat maps of `rtecl simulate
 * --heatmap`): what a thread's fetches cost, split equally over its rays whose interval is
 * open (those it tests; all its rays if none is), in 1/COST_SHARE units so that a share of 1 to
 * 4 rays is whole, into machine->ray_costs[id * RAY_COSTS + kind]. A ray is in one thread at a
 * time, so no two work-items add to one ray's costs at once. With ATTRIBUTE=0 nothing is kept
 * and no counter changes either way. */
#ifndef RTECL_ENGINE_COSTS_H
#define RTECL_ENGINE_COSTS_H
#include "engine_machine.h"

/* The counters a fetch's costs are read from, before it: L1 requests, L1 misses (a fetch asks one
 * L1 only), L1 merged misses, L2 misses. */
typedef struct { ulong requests, misses, merged, l2_misses; } CostMark;

ALWAYS_INLINE CostMark cost_mark(const Unit *unit)
{
    return (CostMark){COUNT(unit, L1_NODE_ACCESS) + COUNT(unit, L1_VERTEX_ACCESS),
                      COUNT(unit, L1_NODE_MISS) + COUNT(unit, L1_VERTEX_MISS),
                      COUNT(unit, L1_NODE_MERGED) + COUNT(unit, L1_VERTEX_MERGED),
                      COUNT(unit, L2_NODE_MISS) + COUNT(unit, L2_VERTEX_MISS)};
}

/* A fetch since `mark` of `bytes` bytes of kind COST_NODE_BYTES or COST_VERTEX_BYTES (`kind`;
 * a node fetch also counts COST_NODE_FETCHES), shared over the lanes of `thread` whose
 * interval near[i] <= far[i] is open. */
ALWAYS_INLINE void share_fetch(const Machine *machine, const Unit *unit, __global const EngineThread *thread,
                               const float *near, const float *far, CostMark mark, uint kind, uint bytes)
{
#if ATTRIBUTE
    uint lanes = 0u, n = 0u;
    for (int i = 0; i < 4; ++i)
        if (thread->lane_state[i] == LANE_ACTIVE && near[i] <= far[i]) { lanes |= 1u << i; ++n; }
    if (!n)
        for (int i = 0; i < 4; ++i)
            if (thread->lane_state[i] == LANE_ACTIVE) { lanes |= 1u << i; ++n; }
    if (!n) return;
    const CostMark now = cost_mark(unit);
    const uint share = COST_SHARE / n;
    for (int i = 0; i < 4; ++i) {
        if (!((lanes >> i) & 1u)) continue;
        __global uint *c = machine->ray_costs + (ulong)thread->id[i] * RAY_COSTS;
        c[kind] += bytes * share;
        c[COST_L1_REQUESTS] += (uint)(now.requests - mark.requests) * share;
        c[kind == COST_NODE_BYTES ? COST_L1_NODE_MISSES : COST_L1_VERTEX_MISSES] += (uint)(now.misses - mark.misses) * share;
        c[COST_L1_MERGED] += (uint)(now.merged - mark.merged) * share;
        c[COST_L2_MISSES] += (uint)(now.l2_misses - mark.l2_misses) * share;
        if (kind == COST_NODE_BYTES) c[COST_NODE_FETCHES] += share;
    }
#endif
}

/* A ray's own cost: `amount` of `kind` (COST_TRIANGLE_TESTS in 1/COST_SHARE units; COST_LATENCY
 * in cycles, modulo 2^32: its store cycle subtracted, its result cycle added). */
ALWAYS_INLINE void ray_cost(const Machine *machine, uint id, uint kind, uint amount)
{
#if ATTRIBUTE
    machine->ray_costs[(ulong)id * RAY_COSTS + kind] += amount;
#endif
}

#endif
