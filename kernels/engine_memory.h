/* Main memory (SPEC §1.4, §7): MEM_CHANNELS channels, interleaved by MEM_INTERLEAVE-byte blocks.
 * A request waits while its channel transfers earlier blocks, then takes the memory latency
 * (MEM_LAT, or with an open-row model MEM_ROW_HIT / MEM_ROW_MISS cycles by whether the channel's
 * open row holds it). Channel time is kept in 1/65536 cycles. MEM_FP_PER_BYTE = 0: unlimited
 * bandwidth, the design's model (without the open-row model every fill then arrives MEM_LAT
 * cycles after it is asked for, and no channel state is kept).
 * Ray-queue records cross the same channels (memory_transfer): they take bandwidth, and a load
 * waits for its transfer but not for the latency, which the IO unit's read-ahead hides. */
#ifndef RTECL_ENGINE_MEMORY_H
#define RTECL_ENGINE_MEMORY_H
#include "engine_machine.h"

#define FP_SHIFT 16

ALWAYS_INLINE ulong fp_to_cycle(ulong fp) { return (fp + ((1ul << FP_SHIFT) - 1ul)) >> FP_SHIFT; }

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

#define MEM_CHANNEL_MODEL (MEM_FP_PER_BYTE || MEM_ROW_BYTES)

#if MEM_CHANNEL_MODEL
/* The channel that serves the block of byte `addr`, and the cycle (fixed point) its transfer
 * of `bytes` from `addr` starts; the channel is then busy for their transfer. */
ALWAYS_INLINE ulong channel_book(const Machine *machine, uint addr, uint bytes, ulong now_fp,
                                 __global MemoryChannel **served)
{
    __global MemoryChannel *ch = machine->channels + (addr >> MEM_INTERLEAVE_SHIFT) % MEM_CHANNELS;
    const ulong start = MAX(now_fp, ch->free_fp);
    ch->free_fp = start + (ulong)bytes * MEM_FP_PER_BYTE;
    ch->bytes += bytes;
    *served = ch;
    return start;
}
#endif

/* A line fill of `bytes` at byte `addr`, asked for by `unit` at `now`: the cycle it arrives. */
ALWAYS_INLINE ulong memory_fill(const Machine *machine, const Unit *unit, uint addr, uint bytes, ulong now)
{
    COUNT(unit, MEM_LINES)++;
    COUNT(unit, MEM_LINE_BYTES) += bytes;
    ulong start = now;
    uint latency = MEM_LAT;
#if MEM_CHANNEL_MODEL
    __global MemoryChannel *ch;
    start = fp_to_cycle(channel_book(machine, addr, bytes, now << FP_SHIFT, &ch));
#if MEM_ROW_BYTES
    const uint row = addr / MEM_ROW_BYTES;
    latency = row == ch->open_row ? MEM_ROW_HIT : MEM_ROW_MISS;
    ch->open_row = row;
#endif
#endif
    const ulong ready = start + latency;
    COUNT(unit, MEM_QUEUE_CYCLES) += start - now;
    COUNT(unit, MEM_LATENCY_SUM) += ready - now;
    unit->latency_histogram[latency_bin(ready - now)]++;
    return ready;
}

/* `bytes` of ray-queue records at `addr` cross the memory at `now` (a load or a store): the
 * cycle their transfer is done (now with unlimited bandwidth). */
ALWAYS_INLINE ulong memory_transfer(const Machine *machine, uint addr, uint bytes, ulong now)
{
#if MEM_FP_PER_BYTE
    ulong done = now << FP_SHIFT;
    for (uint a = addr; a < addr + bytes;) {  /* block by block: each has its channel */
        const uint next = ((a >> MEM_INTERLEAVE_SHIFT) + 1u) << MEM_INTERLEAVE_SHIFT;
        const uint chunk = MIN(next, addr + bytes) - a;
        __global MemoryChannel *ch;
        const ulong start = channel_book(machine, a, chunk, now << FP_SHIFT, &ch);
        done = MAX(done, start + (ulong)chunk * MEM_FP_PER_BYTE);
        a += chunk;
    }
    return fp_to_cycle(done);
#else
    return now;
#endif
}

#endif
