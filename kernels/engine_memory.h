/* Main memory (SPEC §1.4, §7): MEM_CHANNELS channels, interleaved by MEM_INTERLEAVE-byte blocks.
 * A request takes the memory latency (MEM_LAT, or with an open-row model MEM_ROW_HIT /
 * MEM_ROW_MISS cycles by whether its channel's open row holds it) from the cycle its channel
 * starts its transfer. MEM_FP_PER_BYTE = 0: unlimited bandwidth, the design's model (without the
 * open-row model every fill then arrives MEM_LAT cycles after it is asked for, and no channel
 * state is kept).
 * Ray-queue records and stack spills cross the same channels (memory_transfer): they take
 * bandwidth, and a load waits for its transfer but not for the latency, which the IO unit's
 * read-ahead hides.
 *
 * Requests are not asked for in time order (an L2 miss asks for its fill L2_LAT cycles after
 * the L1 miss, a ray load at once), so a channel keeps a calendar of when it is busy, and no
 * request waits while its channel is idle (calendar_book). The L2's banks keep the same
 * calendar (engine_cache.h). Time in a calendar is kept in 1/65536 cycles. */
#ifndef RTECL_ENGINE_MEMORY_H
#define RTECL_ENGINE_MEMORY_H
#include "engine_machine.h"

#define FP_SHIFT 16
#define FP_ONE (1ul << FP_SHIFT)

ALWAYS_INLINE ulong fp_to_cycle(ulong fp) { return (fp + (FP_ONE - 1ul)) >> FP_SHIFT; }

/* The latency histogram (rtecl/engine/memory.py latency_bin_edges): 1-cycle bins below
 * 2^LATENCY_LINEAR_SHIFT cycles, then 2^LATENCY_OCTAVE_SHIFT bins per octave. */
#define LINEAR_BINS (1u << LATENCY_LINEAR_SHIFT)
#define OCTAVE_BINS (1u << LATENCY_OCTAVE_SHIFT)
ALWAYS_INLINE uint latency_bin(ulong cycles)
{
    if (cycles < LINEAR_BINS) return (uint)cycles;
    const uint octave = 63u - (uint)clz(cycles);  /* LATENCY_LINEAR_SHIFT or more */
    const uint sub = (uint)(cycles >> (octave - LATENCY_OCTAVE_SHIFT)) & (OCTAVE_BINS - 1u);
    return LINEAR_BINS + (octave - LATENCY_LINEAR_SHIFT) * OCTAVE_BINS + sub;
}

/* Book `dur` of a resource's time (fixed point), asked for at `ask` >= now_fp: the transfer
 * starts at the first instant from `ask` on at which the resource is free and takes its free
 * time from there, across the gaps between earlier bookings if one is too short. Returns the
 * start; *end: when the last of it is done. A calendar holds CALENDAR_SLOTS busy intervals,
 * sorted and disjoint; those that ended by now_fp can delay nothing more (every booking asks
 * for now or later) and are dropped; when a booking would need one more, the two intervals
 * with the shortest gap between them are joined (the gap is given up, C_CALENDAR_MERGES). */
ALWAYS_INLINE ulong calendar_book(const Machine *machine, __global Calendar *c, ulong now_fp, ulong ask, ulong dur,
                                  ulong *end)
{
    uint n = c->used, dead = 0u;
    while (dead < n && c->end[dead] <= now_fp) ++dead;
    for (uint k = dead; k < n; ++k) { c->start[k - dead] = c->start[k]; c->end[k - dead] = c->end[k]; }
    n -= dead;
    uint i = 0u;  /* the first interval the booking touches: those before it end before `ask` */
    while (i < n && c->end[i] < ask) ++i;
    uint j = i;
    ulong lo = NEVER, e = ask;
    if (j < n && c->start[j] <= ask) {  /* `ask` falls in (or at the end of) interval j */
        lo = c->start[j];
        e = c->end[j++];
    }
    ulong start = NEVER, left = dur;
    for (;;) {
        const ulong gap_end = j < n ? c->start[j] : NEVER;
        if (gap_end > e) {
            if (start == NEVER) start = e;
            if (gap_end - e >= left) { e += left; break; }
            left -= gap_end - e;
        }
        e = c->end[j++];
    }
    if (j < n && c->start[j] == e) e = c->end[j++];  /* it ends where the next begins */
    lo = MIN(lo, start);
    /* Intervals i .. j-1 become one, [lo, e). */
    const uint removed = j - i, kept = n - removed + 1u;
    if (removed == 0u) {
        for (uint k = n; k > i; --k) { c->start[k] = c->start[k - 1u]; c->end[k] = c->end[k - 1u]; }
    } else {
        for (uint k = j; k < n; ++k) { c->start[k - removed + 1u] = c->start[k]; c->end[k - removed + 1u] = c->end[k]; }
    }
    c->start[i] = lo;
    c->end[i] = e;
    n = kept;
    if (n > CALENDAR_SLOTS) {
        uint best = 0u;
        for (uint k = 1u; k + 1u < n; ++k)
            if (c->start[k + 1u] - c->end[k] < c->start[best + 1u] - c->end[best]) best = k;
        c->end[best] = c->end[best + 1u];
        for (uint k = best + 1u; k + 1u < n; ++k) { c->start[k] = c->start[k + 1u]; c->end[k] = c->end[k + 1u]; }
        --n;
        machine->shared_counters[C_CALENDAR_MERGES]++;
    }
    c->used = n;
    *end = e;
    return start;
}

#define MEM_CHANNEL_MODEL (MEM_FP_PER_BYTE || MEM_ROW_BYTES)

ALWAYS_INLINE __global MemoryChannel *channel_of(const Machine *machine, uint addr)
{
    return machine->channels + (addr >> MEM_INTERLEAVE_SHIFT) % MEM_CHANNELS;
}

/* The latency of a request for byte `addr` on its channel `ch`: with the open-row model, by
 * whether the row it opened last (in booking order) holds it. A channel's rows are rows of its
 * own address space: the blocks it serves, one after another. */
ALWAYS_INLINE uint channel_latency(__global MemoryChannel *ch, uint addr)
{
#if MEM_ROW_BYTES
    const uint block = addr >> MEM_INTERLEAVE_SHIFT;
    const uint own = ((block / MEM_CHANNELS) << MEM_INTERLEAVE_SHIFT) | (addr & ((1u << MEM_INTERLEAVE_SHIFT) - 1u));
    const uint row = own / MEM_ROW_BYTES;
    const uint latency = row == ch->open_row ? MEM_ROW_HIT : MEM_ROW_MISS;
    ch->open_row = row;
    return latency;
#else
    return MEM_LAT;
#endif
}

/* `bytes` at `addr`, within one interleave block, booked on its channel asked for at `ask`:
 * the start (fixed point); *end: when the transfer is done. */
ALWAYS_INLINE ulong channel_book(const Machine *machine, __global MemoryChannel *ch, uint bytes, ulong now, ulong ask,
                                 ulong *end)
{
    ch->bytes += bytes;
#if MEM_FP_PER_BYTE
    return calendar_book(machine, &ch->calendar, now << FP_SHIFT, ask << FP_SHIFT, (ulong)bytes * MEM_FP_PER_BYTE, end);
#else
    *end = ask << FP_SHIFT;
    return ask << FP_SHIFT;
#endif
}

/* A line fill of `bytes` at byte `addr`, asked for by `unit` at `ask` (now or later): the
 * cycle it arrives. */
ALWAYS_INLINE ulong memory_fill(const Machine *machine, const Unit *unit, uint addr, uint bytes, ulong now, ulong ask)
{
    COUNT(unit, MEM_LINES)++;
    COUNT(unit, MEM_LINE_BYTES) += bytes;
    ulong start = ask;
    uint latency = MEM_LAT;
#if MEM_CHANNEL_MODEL
    __global MemoryChannel *ch = channel_of(machine, addr);
    ulong end;
    start = fp_to_cycle(channel_book(machine, ch, bytes, now, ask, &end));
    latency = channel_latency(ch, addr);
#endif
    const ulong ready = start + latency;
    COUNT(unit, MEM_QUEUE_CYCLES) += start - ask;
    COUNT(unit, MEM_LATENCY_SUM) += ready - ask;
    unit->latency_histogram[latency_bin(ready - ask)]++;
    return ready;
}

/* `bytes` at `addr` cross the memory at `now` (a store, or a load whose latency is hidden),
 * block by block, each on its channel: the cycle the last is done (now with unlimited
 * bandwidth). *first: the cycle the first block's transfer starts. */
ALWAYS_INLINE ulong memory_transfer_from(const Machine *machine, uint addr, uint bytes, ulong now, ulong *first)
{
    *first = now;
#if MEM_FP_PER_BYTE
    ulong done = now << FP_SHIFT;
    for (uint a = addr; a < addr + bytes;) {
        const uint next = ((a >> MEM_INTERLEAVE_SHIFT) + 1u) << MEM_INTERLEAVE_SHIFT;
        const uint chunk = MIN(next, addr + bytes) - a;
        ulong end;
        const ulong start = channel_book(machine, channel_of(machine, a), chunk, now, now, &end);
        if (a == addr) *first = fp_to_cycle(start);
        done = MAX(done, end);
        a += chunk;
    }
    return fp_to_cycle(done);
#else
    return now;
#endif
}

ALWAYS_INLINE ulong memory_transfer(const Machine *machine, uint addr, uint bytes, ulong now)
{
    ulong first;
    return memory_transfer_from(machine, addr, bytes, now, &first);
}

/* A queue's head or tail pointer (4 B at its own address) is updated: it crosses memory. */
ALWAYS_INLINE void pointer_update(const Machine *machine, uint addr, ulong now)
{
    machine->shared_counters[C_QUEUE_POINTER_UPDATES]++;
    memory_transfer(machine, addr, POINTER_BYTES, now);
}

/* Stack entries spilled to main memory (STACK_SPILL): entries j0 .. j1 - 1 of thread `tid`'s
 * stack, written (a push: the thread waits until they are stored) or read (a pop: it waits for
 * the read's latency too, as for a fill). The cycle the thread may go on. */
ALWAYS_INLINE ulong spill_transfer(const Machine *machine, const Unit *unit, int tid, uint j0, uint j1, int read,
                                   ulong now)
{
    const uint bytes = (j1 - j0) * (uint)sizeof(StackEntry);
    COUNT(unit, STACK_SPILL_BYTES) += bytes;
    const uint addr = SPILL_BASE + ((unit->index * THREADS + (uint)tid) * STACK_CAP + j0) * (uint)sizeof(StackEntry);
    ulong first;
    const ulong done = memory_transfer_from(machine, addr, bytes, now, &first);
    if (!read) return done;
#if MEM_CHANNEL_MODEL
    const uint latency = channel_latency(channel_of(machine, addr), addr);  /* once: it opens the row */
    return MAX(done, first + latency);
#else
    return MAX(done, now + MEM_LAT);
#endif
}

#endif
