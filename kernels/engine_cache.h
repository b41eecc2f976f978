/* The caches (SPEC §1.4): each unit's L1 node and L1 vertex caches, the optional L2 the units
 * share; LRU, non-blocking, with requests for a line in flight merged into its fill. */
#ifndef RTECL_ENGINE_CACHE_H
#define RTECL_ENGINE_CACHE_H
#include "engine_memory.h"

typedef enum { CACHE_HIT, CACHE_MERGED, CACHE_MISS } CacheOutcome;
typedef enum { L1_NODE = 0, L1_VERTEX = 1 } L1Cache;

/* LRU lookup of line number `line`; a miss allocates the least recently used way at once, so
 * that later requests for the line see it in flight (ready > now) and merge with it.
 *
 * Each way keeps its age, its rank in the set by last use (0: the most recent), so a set is
 * one 64 B line of this simulator's own memory with 4 ways where 64-bit stamps took two; the
 * ages start in way order (rtecl/engine/engine.py), the order a set's empty ways fill in.
 * The loops over ways are unrolled (PoCL unrolls none of its own accord): a third fewer
 * instructions a lookup. */
ALWAYS_INLINE __global CacheWay *cache_find(__global CacheWay *cache, uint sets, uint ways, uint line,
                                            ulong now, CacheOutcome *outcome)
{
    __global CacheWay *set = cache + (line & (sets - 1u)) * ways;
    uint hit = ways, oldest = 0u;
#pragma unroll
    for (uint w = 0; w < ways; ++w) {
        if (set[w].tag == line) hit = w;
        if (set[w].age == ways - 1u) oldest = w;
    }
    const uint use = hit < ways ? hit : oldest, age = set[use].age;
#pragma unroll
    for (uint w = 0; w < ways; ++w) set[w].age += set[w].age < age;
    set[use].age = 0u;
    if (hit < ways) {
        *outcome = set[use].ready <= now ? CACHE_HIT : CACHE_MERGED;
    } else {
        set[use].tag = line;
        *outcome = CACHE_MISS;
    }
    return set + use;
}

/* An L1 miss of `unit` at the L2 (its counters C_L2_NODE_* or C_L2_VERTEX_*, in the order
 * access, hit, merged, miss): the cycle the L1 line is there. */
ALWAYS_INLINE ulong l2_request(const Machine *machine, const Unit *unit, uint counter_base, uint addr, ulong now)
{
    __local ulong *cnt = unit->counters;
    cnt[counter_base]++;
    record_event(machine, EVENT_L2, addr);
    CacheOutcome out;
    __global CacheWay *way = cache_find(machine->l2, L2_SETS, L2_WAYS, addr >> L2_SHIFT, now, &out);
    if (out == CACHE_HIT) { cnt[counter_base + 1]++; return now + L2_LAT; }
    if (out == CACHE_MERGED) { cnt[counter_base + 2]++; return MAX(way->ready, now + L2_LAT); }
    cnt[counter_base + 3]++;
    way->ready = memory_fill(machine, unit, addr & ~((1u << L2_SHIFT) - 1u), 1u << L2_SHIFT, now + L2_LAT);
    return way->ready;
}

/* One request of an L1 of `unit` for the line holding byte `addr`: the cycle the line is
 * there (now on a hit). A miss goes to the L2 when there is one, else to main memory, one L1
 * line. */
ALWAYS_INLINE ulong l1_request(const Machine *machine, const Unit *unit, L1Cache which, uint addr, ulong now)
{
    __local ulong *cnt = unit->counters;
    const uint base = which == L1_VERTEX ? C_L1_VERTEX_ACCESS : C_L1_NODE_ACCESS;
    cnt[base]++;
    record_event(machine, which == L1_VERTEX ? EVENT_L1_VERTEX : EVENT_L1_NODE, addr);
    CacheOutcome out;
    __global CacheWay *way = which == L1_VERTEX
        ? cache_find(unit->l1_vertex, L1V_SETS, L1V_WAYS, addr >> L1V_SHIFT, now, &out)
        : cache_find(unit->l1_node, L1N_SETS, L1N_WAYS, addr >> L1N_SHIFT, now, &out);
    if (out == CACHE_HIT) { cnt[base + 1]++; return now; }
    if (out == CACHE_MERGED) { cnt[base + 2]++; return way->ready; }
    cnt[base + 3]++;
#if L2
    way->ready = l2_request(machine, unit, which == L1_VERTEX ? C_L2_VERTEX_ACCESS : C_L2_NODE_ACCESS,
                            addr, now);
#else
    const uint shift = which == L1_VERTEX ? L1V_SHIFT : L1N_SHIFT;
    way->ready = memory_fill(machine, unit, addr & ~((1u << shift) - 1u), 1u << shift, now);
#endif
    return way->ready;
}

#endif
