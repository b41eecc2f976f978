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
 * access, hit, merged, miss), asked for at `at` (now or later): the cycle the L1 line is there.
 * With L2_PORTS the L2 has L2_BANKS banks (by line), each accepting L2_PORTS accesses a cycle
 * (a calendar of its own, engine_memory.h); an access waits for a free one (C_L2_BANK_WAIT). */
ALWAYS_INLINE ulong l2_request(const Machine *machine, const Unit *unit, uint counter_base, uint addr, ulong now,
                               ulong at)
{
    __local ulong *cnt = unit->counters;
    cnt[counter_base]++;
    record_event(machine, EVENT_L2, addr);
#if L2_PORTS
    {
        __global MemoryChannel *bank = machine->channels + MEM_CHANNELS + ((addr >> L2_SHIFT) & (L2_BANKS - 1u));
        ulong end;
        const ulong served = calendar_book(machine, &bank->calendar, now << FP_SHIFT, at << FP_SHIFT,
                                           (FP_ONE + L2_PORTS - 1u) / L2_PORTS, &end) >> FP_SHIFT;
        bank->bytes++;
        COUNT(unit, L2_BANK_WAIT) += served - at;
        at = served;
    }
#endif
    CacheOutcome out;
    __global CacheWay *way = cache_find(machine->l2, L2_SETS, L2_WAYS, addr >> L2_SHIFT, at, &out);
    if (out == CACHE_HIT) { cnt[counter_base + 1]++; return at + L2_LAT; }
    if (out == CACHE_MERGED) { cnt[counter_base + 2]++; return MAX(way->ready, at + L2_LAT); }
    cnt[counter_base + 3]++;
    way->ready = memory_fill(machine, unit, addr & ~((1u << L2_SHIFT) - 1u), 1u << L2_SHIFT, now, at + L2_LAT);
    return way->ready;
}

/* The cycle an L1 accepts the k-th line request of one pass issued at `now`: L1_PORTS a cycle
 * (0: any number). The pass holds its unit until the last is accepted (port_cycles). */
ALWAYS_INLINE ulong port_cycle(ulong now, uint k)
{
#if L1_PORTS
    return now + k / L1_PORTS;
#else
    return now;
#endif
}

ALWAYS_INLINE uint port_cycles(uint requests)
{
#if L1_PORTS
    return (requests + L1_PORTS - 1u) / L1_PORTS;
#else
    return 1u;
#endif
}

/* The k-th line request of a pass of `unit` issued at `now`, for the line of an L1 holding
 * byte `addr`: the cycle the line is there (the cycle the L1 accepts the request, on a hit).
 * A miss goes to the L2 when there is one, else to main memory, one L1 line. */
ALWAYS_INLINE ulong l1_request(const Machine *machine, const Unit *unit, L1Cache which, uint addr, ulong now, uint k)
{
    __local ulong *cnt = unit->counters;
    const uint base = which == L1_VERTEX ? C_L1_VERTEX_ACCESS : C_L1_NODE_ACCESS;
    const ulong at = port_cycle(now, k);
    cnt[base]++;
    cnt[which == L1_VERTEX ? C_L1_VERTEX_PORT_WAIT : C_L1_NODE_PORT_WAIT] += at - now;
    record_event(machine, which == L1_VERTEX ? EVENT_L1_VERTEX : EVENT_L1_NODE, addr);
    CacheOutcome out;
    __global CacheWay *way = which == L1_VERTEX
        ? cache_find(unit->l1_vertex, L1V_SETS, L1V_WAYS, addr >> L1V_SHIFT, at, &out)
        : cache_find(unit->l1_node, L1N_SETS, L1N_WAYS, addr >> L1N_SHIFT, at, &out);
    if (out == CACHE_HIT) { cnt[base + 1]++; return at; }
    if (out == CACHE_MERGED) { cnt[base + 2]++; return MAX(way->ready, at); }
    cnt[base + 3]++;
#if L2
    way->ready = l2_request(machine, unit, which == L1_VERTEX ? C_L2_VERTEX_ACCESS : C_L2_NODE_ACCESS,
                            addr, now, at);
#else
    const uint shift = which == L1_VERTEX ? L1V_SHIFT : L1N_SHIFT;
    way->ready = memory_fill(machine, unit, addr & ~((1u << shift) - 1u), 1u << shift, now, at);
#endif
    return way->ready;
}

#endif
