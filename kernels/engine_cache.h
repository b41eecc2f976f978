/* The caches (SPEC §1.4): each unit's L1 node and L1 vertex caches, the optional L2 the units
 * share; LRU, non-blocking, with requests for a line in flight merged into its fill. */
#ifndef RTECL_ENGINE_CACHE_H
#define RTECL_ENGINE_CACHE_H
#include "engine_memory.h"

typedef enum { CACHE_HIT, CACHE_MERGED, CACHE_MISS } CacheOutcome;
typedef enum { L1_NODE = 0, L1_VERTEX = 1 } L1Cache;

/* A way's tag is the line number it holds (below 2^28: 32-bit addresses, lines of 16 B at
 * least), with bit 30 set from the line's miss until a lookup finds its fill arrived by the
 * cycle the lookup was made in: only then is the way's fill cycle (a CacheFill beside it) read,
 * so that a hit reads the set's tags and ages alone (8 B a way, where the fill cycle beside them
 * took 16). A request can be for a cycle after the one it is made in (a port or a bank taken,
 * a prefetch stream), but none for one before: a fill that has arrived by the cycle a request is
 * made in has arrived for every later request, which may then skip its fill cycle. */
#define INFLIGHT 0x40000000u
/* Treelet prefetching (TREELET_PREFETCH 1: into the L1 node cache, 2: into the L2) marks a line
 * it filled in its tag's top bit until a demand request uses it; an empty way's tag (all ones)
 * is no mark. */
#define PREFETCHED 0x80000000u
#if TREELET_PREFETCH
#define TAG_OF(t) ((t) & ~(PREFETCHED | INFLIGHT))
#define MARKED(t) (((t) & PREFETCHED) && (t) != 0xFFFFFFFFu)
#else
#define TAG_OF(t) ((t) & ~INFLIGHT)
#define MARKED(t) 0
#endif

/* cache_find's outcome, for a request for cycle `at` made in cycle `now`, once `use` is the way
 * of `set` the line is in (`found`) or takes (`fill`: the set's fill cycles). */
ALWAYS_INLINE uint cache_use(__global CacheWay *set, __global const CacheFill *fill, uint use, int found, uint line,
                             ulong at, ulong now, CacheOutcome *outcome, uint *evicted)
{
    const uint tag = set[use].tag;
    if (found) {
        *outcome = CACHE_HIT;
        if (tag & INFLIGHT) {
            const ulong ready = fill[use].ready;
            if (ready > at) *outcome = CACHE_MERGED;
            if (ready <= now) set[use].tag = tag & ~INFLIGHT;
        }
    } else {
        *evicted = MARKED(tag);
        set[use].tag = line | INFLIGHT;
        *outcome = CACHE_MISS;
    }
    return use;
}

/* cache_find for a set of 4 ways (the spec's associativity of every cache), its tags and ages
 * as uint4: the way found, the oldest and the new ages by vector operations and no branch.
 * Conference 256x256x16 tail L2 on, one unit, Intel's runtime, 14 interleaved pairs: median
 * 1.047x the loops' speed (12 pairs faster); PoCL under Valgrind 2.4% fewer instructions. The
 * set's 32 B are read as one vector, its ways' tags and ages its even and odd lanes (where it
 * read each field apart: Intel's runtime 1.014x one unit, 1.052x eight units, interleaved pairs;
 * PoCL 0.7% fewer instructions); written back field by field, no slower than whole. */
ALWAYS_INLINE uint cache_find4(__global CacheWay *set, __global const CacheFill *fill, uint line, ulong at, ulong now,
                                CacheOutcome *outcome, uint *evicted)
{
    const uint8 whole = *(__global const uint8 *)set;  /* 32 B aligned: a set is 4 ways of 8 B */
    const uint4 tags = whole.even, ages = whole.odd;
    const int4 way = (int4)(0, 1, 2, 3);
    /* A line is in one way at most, and exactly one way is the oldest (the ages are a
     * permutation of 0..3): the index of the lane a mask picks is an OR of the lanes. */
    const int4 hit = TAG_OF(tags) == (uint4)(line), oldest = ages == (uint4)(3u);
    const int2 hit2 = hit.lo | hit.hi, hit_way2 = (way & hit).lo | (way & hit).hi;
    const int2 oldest_way2 = (way & oldest).lo | (way & oldest).hi;
    const int found = (hit2.s0 | hit2.s1) != 0;
    const uint use = (uint)(found ? hit_way2.s0 | hit_way2.s1 : oldest_way2.s0 | oldest_way2.s1);
    const uint4 used = as_uint4(way == (int4)((int)use));
    const uint2 age2 = (ages & used).lo | (ages & used).hi;
    const uint age = age2.s0 | age2.s1;
    /* Ways more recent than the one used age by one (a true comparison is all ones: -1). */
    const uint4 next = used ? (uint4)(0u) : ages - as_uint4(ages < (uint4)(age));
    set[0].age = next.s0; set[1].age = next.s1; set[2].age = next.s2; set[3].age = next.s3;
    return cache_use(set, fill, use, found, line, at, now, outcome, evicted);
}

/* LRU lookup of line number `line` for cycle `at`, made in cycle `now`: the index of the way
 * (in `cache` and its fill cycles `fill`) the line is in or takes; a miss allocates the least
 * recently used way at once, so that later requests for the line see it in flight (its fill
 * cycle later than theirs) and merge with it; *evicted: whether the way it took held a
 * prefetched line no request had used.
 *
 * Each way keeps its age, its rank in the set by last use (0: the most recent), so a set of 4
 * ways is 32 B of this simulator's own memory where 64-bit stamps took 64; the ages start in way
 * order (rtecl/engine/engine.py), the order a set's empty ways fill in. The loops over ways are
 * unrolled (PoCL unrolls none of its own accord): a third fewer instructions a lookup. */
ALWAYS_INLINE uint cache_find(__global CacheWay *cache, __global const CacheFill *fill, uint sets, uint ways,
                              uint line, ulong at, ulong now, CacheOutcome *outcome, uint *evicted)
{
    const uint first = (line & (sets - 1u)) * ways;
    __global CacheWay *set = cache + first;
    if (ways == 4u) return first + cache_find4(set, fill + first, line, at, now, outcome, evicted);
    uint hit = ways, oldest = 0u;
#pragma unroll
    for (uint w = 0; w < ways; ++w) {
        if (TAG_OF(set[w].tag) == line) hit = w;
        if (set[w].age == ways - 1u) oldest = w;
    }
    const uint use = hit < ways ? hit : oldest, age = set[use].age;
#pragma unroll
    for (uint w = 0; w < ways; ++w) set[w].age += set[w].age < age;
    set[use].age = 0u;
    return first + cache_use(set, fill + first, use, hit < ways, line, at, now, outcome, evicted);
}

/* A demand request's outcome on `way`: the first use of a prefetched line (late if its fill is
 * still in flight), or a prefetched line evicted unused. */
ALWAYS_INLINE void prefetch_track(const Unit *unit, __global CacheWay *way, CacheOutcome out, uint evicted)
{
#if TREELET_PREFETCH
    if (out == CACHE_MISS) {
        if (evicted) COUNT(unit, PREFETCH_EVICTED)++;
    } else if (MARKED(way->tag)) {
        way->tag &= ~PREFETCHED;
        COUNT(unit, PREFETCH_USED)++;
        if (out == CACHE_MERGED) COUNT(unit, PREFETCH_LATE)++;
    }
#endif
}

/* The cycle an access of `unit` asked for at `at` gets its L2 bank: with L2_PORTS the L2 has
 * L2_BANKS banks (by line), each accepting L2_PORTS accesses a cycle (a calendar of its own,
 * engine_memory.h); an access waits for a free one (C_L2_BANK_WAIT). */
ALWAYS_INLINE ulong l2_bank_at(const Machine *machine, const Unit *unit, uint addr, ulong now, ulong at)
{
#if L2_PORTS
    __global MemoryChannel *bank = machine->channels + MEM_CHANNELS + ((addr >> L2_SHIFT) & (L2_BANKS - 1u));
    ulong end;
    const ulong served = calendar_book(machine, &bank->calendar, now << FP_SHIFT, at << FP_SHIFT,
                                       (FP_ONE + L2_PORTS - 1u) / L2_PORTS, &end) >> FP_SHIFT;
    bank->bytes++;
    COUNT(unit, L2_BANK_WAIT) += served - at;
    return served;
#else
    return at;
#endif
}

/* An L1 miss of `unit` at the L2 (its counters C_L2_NODE_*, C_L2_VERTEX_* or, for a prefetch
 * into the L1, C_L2_PREFETCH_*, in the order access, hit, merged, miss), asked for at `at` (now
 * or later), through its bank (l2_bank_at): the cycle the L1 line is there. */
ALWAYS_INLINE ulong l2_request(const Machine *machine, const Unit *unit, uint counter_base, uint addr, ulong now,
                               ulong at)
{
    __local ulong *cnt = unit->counters;
    cnt[counter_base]++;
    record_event(machine, EVENT_L2, addr);
    at = l2_bank_at(machine, unit, addr, now, at);
    CacheOutcome out;
    uint evicted;
    const uint i = cache_find(machine->l2, machine->l2_fill, L2_SETS, L2_WAYS, addr >> L2_SHIFT, at, now, &out, &evicted);
    prefetch_track(unit, machine->l2 + i, out, evicted);
    if (out == CACHE_HIT) { cnt[counter_base + 1]++; return at + L2_LAT; }
    if (out == CACHE_MERGED) { cnt[counter_base + 2]++; return MAX(machine->l2_fill[i].ready, at + L2_LAT); }
    cnt[counter_base + 3]++;
    const ulong ready = memory_fill(machine, unit, addr & ~((1u << L2_SHIFT) - 1u), 1u << L2_SHIFT, now, at + L2_LAT);
    machine->l2_fill[i].ready = ready;
    return ready;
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

/* cache_find of the line holding byte `addr` in `unit`'s L1 `which`, for cycle `at`, made in
 * cycle `now`; *ways, *fills: that cache's arrays, which the way's index is into. */
ALWAYS_INLINE uint l1_find(const Unit *unit, L1Cache which, uint addr, ulong at, ulong now, CacheOutcome *outcome,
                           uint *evicted, __global CacheWay **ways, __global CacheFill **fills)
{
    *ways = which == L1_VERTEX ? unit->l1_vertex : unit->l1_node;
    *fills = which == L1_VERTEX ? unit->l1_vertex_fill : unit->l1_node_fill;
    return which == L1_VERTEX
        ? cache_find(*ways, *fills, L1V_SETS, L1V_WAYS, addr >> L1V_SHIFT, at, now, outcome, evicted)
        : cache_find(*ways, *fills, L1N_SETS, L1N_WAYS, addr >> L1N_SHIFT, at, now, outcome, evicted);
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
    uint evicted;
    __global CacheWay *ways;
    __global CacheFill *fills;
    const uint i = l1_find(unit, which, addr, at, now, &out, &evicted, &ways, &fills);
    __global CacheFill *fill = fills + i;
    prefetch_track(unit, ways + i, out, evicted);
    if (out == CACHE_HIT) { cnt[base + 1]++; return at; }
    if (out == CACHE_MERGED) { cnt[base + 2]++; return MAX(fill->ready, at); }
    cnt[base + 3]++;
#if L2
    const ulong ready = l2_request(machine, unit, which == L1_VERTEX ? C_L2_VERTEX_ACCESS : C_L2_NODE_ACCESS,
                                   addr, now, at);
#else
    const uint shift = which == L1_VERTEX ? L1V_SHIFT : L1N_SHIFT;
    const ulong ready = memory_fill(machine, unit, addr & ~((1u << shift) - 1u), 1u << shift, now, at);
#endif
    fill->ready = ready;
    return ready;
}

#if TREELET_PREFETCH
/* One request of a prefetch stream of `unit` for the line holding `addr`, asked for at `at`,
 * into its L1 (`which`; TREELET_PREFETCH 1) or the L2 (2, through its bank): a line there or
 * in flight is left as it is; a missing one is filled as a demand miss would be (through the
 * L2 and its banks, then the channels) and marked until a demand request uses it. */
ALWAYS_INLINE void prefetch_line(const Machine *machine, const Unit *unit, L1Cache which, uint addr, ulong now,
                                 ulong at)
{
    CacheOutcome out;
    uint evicted;
#if TREELET_PREFETCH == 1
    const uint shift = which == L1_VERTEX ? L1V_SHIFT : L1N_SHIFT;
    __global CacheWay *ways;
    __global CacheFill *fills;
    const uint i = l1_find(unit, which, addr, at, now, &out, &evicted, &ways, &fills);
#else
    const uint shift = L2_SHIFT;
    const ulong served = l2_bank_at(machine, unit, addr, now, at);
    __global CacheWay *ways = machine->l2;
    __global CacheFill *fills = machine->l2_fill;
    const uint i = cache_find(ways, fills, L2_SETS, L2_WAYS, addr >> shift, served, now, &out, &evicted);
#endif
    const uint line = addr & ~((1u << shift) - 1u);
    COUNT(unit, PREFETCH_LINES)++;
    record_event(machine, EVENT_PREFETCH, line);
    if (out != CACHE_MISS) return;
    if (evicted) COUNT(unit, PREFETCH_EVICTED)++;
    COUNT(unit, PREFETCH_FILLS)++;
#if TREELET_PREFETCH == 1 && L2
    fills[i].ready = l2_request(machine, unit, C_L2_PREFETCH_ACCESS, line, now, at);
#elif TREELET_PREFETCH == 1
    fills[i].ready = memory_fill(machine, unit, line, 1u << shift, now, at);
#else
    fills[i].ready = memory_fill(machine, unit, line, 1u << shift, now, served + L2_LAT);
#endif
    ways[i].tag |= PREFETCHED;
}

/* Treelet prefetching: when `unit` switches to treelet t's queue at `now`, its IO unit streams
 * the treelet's node lines (its nodes are contiguous, in layout order), PREFETCH_BYTES of them
 * from the first (0: all), one request a cycle from `now`; with PREFETCH_VERTICES (B-KD trees)
 * then the lines the geometry unit would fetch for the triangles of the streamed nodes' leaves,
 * in node order, child 0 first, a line asked for once in a row. */
ALWAYS_INLINE void prefetch_treelet(const Machine *machine, const Unit *unit, uint t, ulong now)
{
    const uint base = image_header(machine->image)->node_offset;
    const uint first = base + machine->treelet_start[t] * (uint)sizeof(AccelNode);
    uint end = base + machine->treelet_start[t + 1u] * (uint)sizeof(AccelNode);
    if (PREFETCH_BYTES && end - first > PREFETCH_BYTES) end = first + PREFETCH_BYTES;
    if (end <= first) return;
    const uint shift = TREELET_PREFETCH == 1 ? L1N_SHIFT : L2_SHIFT;
    ulong at = now;
    for (uint line = first >> shift; line <= (end - 1u) >> shift; ++line) prefetch_line(machine, unit, L1_NODE, line << shift, now, at++);
#if PREFETCH_VERTICES
    const uint vshift = TREELET_PREFETCH == 1 ? L1V_SHIFT : L2_SHIFT;
    const uint n0 = machine->treelet_start[t];
    const uint n1 = n0 + (end - first + (uint)sizeof(AccelNode) - 1u) / (uint)sizeof(AccelNode);
    uint last = 0xFFFFFFFFu;
    for (uint n = n0; n < n1; ++n) {
        __global const AccelNode *node = IMAGE_NODE(AccelNode, machine->image, n);
        for (int c = 0; c < 2; ++c) {
            const uint ref = node->child[c];
            if (REF_KIND(ref) != REF_TRIANGLE) continue;
            uint tri, count;
            accel_leaf(ref, &tri, &count);
            for (uint i = 0; i < count; ++i) {
                uint addr[4], m = 0u;
#if GEOM_INDEX_FETCH
                addr[m++] = geom_index_addr(machine->image, tri + i);
#endif
                geom_vertex_addrs(machine->image, tri + i, addr + m);
                m += 3u;
                for (uint j = 0; j < m; ++j) {
                    if (addr[j] >> vshift == last) continue;
                    last = addr[j] >> vshift;
                    prefetch_line(machine, unit, L1_VERTEX, addr[j], now, at++);
                }
            }
        }
    }
#endif
}
#endif

#endif
