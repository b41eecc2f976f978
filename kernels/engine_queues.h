/* The ray queues in main memory (SPEC §1.5, §3, §4).
 *
 * The input queue holds at most `capacity` rays; a store the shader makes while it is full waits
 * (in ring slots past the stored ones, or on the host) and enters when room frees: at the cycle
 * the ray `capacity` places ahead of it was loaded, or at its own submission if that is later.
 * A ray's latency counts from that store (C_STORE_CYCLE_SUM).
 *
 * With treelets every treelet has a queue: a FIFO of queue records in a pool (the order is kept
 * in the simulator's own chunks; the hardware's queue pointer updates are counted as ray
 * traffic). The root
 * treelet's queue is the input queue plus the records of rays that come back to it. */
#ifndef RTECL_ENGINE_QUEUES_H
#define RTECL_ENGINE_QUEUES_H
#include "engine_costs.h"
#include "engine_memory.h"
#include "engine_tournament.h"

ALWAYS_INLINE uint input_queue_size(const __local EngineState *state)
{
    return (uint)(state->ring_stored - state->ring_head);
}

/* Byte addresses of the queues' records, for the memory channels (rtecl/engine/memory.py
 * MemoryMap: the image, then the ring, the results, the pool's records and their stacks). */
ALWAYS_INLINE uint ring_addr(const __local EngineState *state, ulong k)
{
    return RING_BASE + (uint)(k % state->ring_slots) * QUEUE_RAY_BYTES;
}

/* The shader's store of ray k crosses memory when it enters the queue, and moves the queue's
 * tail pointer (the head pointer is at RING_POINTERS, the tail after it). */
ALWAYS_INLINE void shader_store(const Machine *machine, const __local EngineState *state, ulong k, ulong at)
{
    memory_transfer(machine, ring_addr(state, k), QUEUE_RAY_BYTES, at);
    pointer_update(machine, RING_POINTERS + POINTER_BYTES, at);
}

/* Waiting stores enter the queue while it has room. */
ALWAYS_INLINE void input_queue_admit(const Machine *machine, __local EngineState *state)
{
    while (state->ring_stored < state->ring_tail && input_queue_size(state) < state->capacity) {
        const ulong k = state->ring_stored++;
        ulong at = machine->ring[k % state->ring_slots].cycle;
        if (k >= state->capacity) at = MAX(at, machine->ring_loaded_at[(k - state->capacity) % state->ring_slots]);
        machine->shared_counters[C_STORE_CYCLE_SUM] += at;
        ray_cost(machine, machine->ring[k % state->ring_slots].id, COST_LATENCY, (uint)-at);
        shader_store(machine, state, k, at);
    }
}

/* The IO unit of `unit` takes the n rays at the head of the input queue at `now`: the cycle
 * they are read. */
ALWAYS_INLINE ulong input_queue_take(const Machine *machine, const Unit *unit, __local EngineState *state,
                                     uint n, ulong now)
{
    ulong ready = now;
    for (uint i = 0; i < n; ++i) {
        machine->ring_loaded_at[(state->ring_head + i) % state->ring_slots] = now;
        const ulong r = memory_transfer(machine, ring_addr(state, state->ring_head + i), QUEUE_RAY_BYTES, now);
        ready = MAX(ready, r);
    }
    pointer_update(machine, RING_POINTERS, now);
    state->ring_head += n;
    COUNT(unit, INPUT_RAYS_LOADED) += n;
    input_queue_admit(machine, state);
    return ready;
}

/* Rays the shader stores for the results it has not seen yet: they join the input queue (the
 * root treelet's) at once, as far as it has room after the stores that wait on the host, which
 * come first. `coming` are sure to; at most `maybe` more may (input_queue_unseen). */
typedef struct { uint coming, maybe; } Unseen;

ALWAYS_INLINE Unseen input_queue_unseen(const __local EngineState *state)
{
    Unseen u = {0u, 0u};
    const ulong held = state->ring_tail - state->ring_head;
    if (held >= state->capacity) return u;
    const uint room = (uint)(state->capacity - held);
    u.coming = MIN(room, state->host_waiting + state->spawn_exact);
    u.maybe = MIN(room - u.coming, state->spawn_bound);
    return u;
}

/* Under finite bandwidth a store crosses the channels when it enters the input queue, and a
 * channel serves in the order it is booked. A store the host owes that would enter now (the
 * queue has room for it: input_queue_unseen) must be booked before anything the engine books
 * later, so the launch stops for it at once: after the result that owes it is written, after
 * the load that makes room for it, and at a launch's start. The next launch admits it first, at
 * this cycle, in the order a store the engine makes itself (store_prepared) is booked. With
 * unlimited bandwidth a store books nothing and no such stop is needed. */
ALWAYS_INLINE int host_store_due(const __local EngineState *state)
{
#if MEM_FP_PER_BYTE
    const Unseen u = input_queue_unseen(state);
    return u.coming || u.maybe;
#else
    return 0;
#endif
}

#if TREELETS
/* The scheduler's tournament (engine_tournament.h) over the treelet queues: leaf t holds
 * ~size << 32 | t, so the least key is the largest queue, ties to the lowest treelet
 * (host/scheduler.py LazyScheduler is the reference). */
ALWAYS_INLINE void queue_tournament_set(const Machine *machine, uint t, uint size)
{
    tournament_set(machine->tournament, TOURNAMENT_LEVELS, t, ((ulong)(0xFFFFFFFFu - size) << 32) | (ulong)t, 1);
}

ALWAYS_INLINE uint queue_key_treelet(ulong key) { return (uint)key; }
ALWAYS_INLINE uint queue_key_size(ulong key) { return 0xFFFFFFFFu - (uint)(key >> 32); }

/* The largest queue but the root treelet's (its leaf is the first). */
ALWAYS_INLINE ulong largest_queue_but_root(const Machine *machine)
{
    return tournament_least_but_first(machine->tournament, TOURNAMENT_LEVELS);
}

/* Rays waiting for treelet t: its queue, and for the root the input queue too. */
ALWAYS_INLINE uint treelet_queue_size(const Machine *machine, const __local EngineState *state, uint t)
{
    return machine->queues[t].size + (t == 0u ? input_queue_size(state) : 0u);
}

ALWAYS_INLINE void treelet_queue_changed(const Machine *machine, const __local EngineState *state, uint t)
{
    queue_tournament_set(machine, t, treelet_queue_size(machine, state, t));
}

/* The treelet holding node index `node`: a binary search of the treelets' first nodes. */
ALWAYS_INLINE uint treelet_of(const Machine *machine, const __local EngineState *state, uint node)
{
    uint lo = 0, hi = state->n_treelets;
    while (hi - lo > 1u) {
        const uint mid = (lo + hi) / 2u;
        if (machine->treelet_start[mid] <= node) lo = mid; else hi = mid;
    }
    return lo;
}

ALWAYS_INLINE int outside_treelet(const Machine *machine, uint t, uint ref)
{
    return REF_KIND(ref) == REF_INNER &&
           (REF_INDEX(ref) < machine->treelet_start[t] || REF_INDEX(ref) >= machine->treelet_start[t + 1]);
}

/* A hint to the CPU running the simulator to fetch the `bytes` at p into its caches, one 64 B
 * line at a time. OpenCL's prefetch() is a no-op in PoCL; clang's builtin reaches the CPU. A
 * GPU (the host defines CPU_DEVICE only for CPUs) or another compiler gets nothing. */
#if defined(CPU_DEVICE) && defined(__clang__)
#define HOST_PREFETCHES 1
#define HOST_PREFETCH(p, bytes) \
    for (uint _at = 0; _at < (uint)(bytes); _at += 64u) __builtin_prefetch((__global const uchar *)(p) + _at)
#else
#define HOST_PREFETCHES 0
#endif

ALWAYS_INLINE __global TreeletEntry *record_stack(const Machine *machine, uint slot)
{
    return machine->pool_stack + (ulong)slot * RECORD_STACK;
}

/* The pool hands out the records released since it last grew, the last released first, then
 * the records it has never used (pool_fresh up to pool_cap, in order), then those it had left
 * when it last grew (pool_rest, linked; rtecl/engine/memory.py TreeletPool.grow). */
ALWAYS_INLINE uint pool_alloc(const Machine *machine, __local EngineState *state)
{
    uint slot;
    if (state->pool_free != LIST_END) {
        slot = state->pool_free;
        state->pool_free = machine->pool[slot].next;
    } else if (state->pool_fresh < state->pool_cap) {
        slot = state->pool_fresh++;
    } else {
        slot = state->pool_rest;
        state->pool_rest = machine->pool[slot].next;
    }
    state->pool_used++;
    return slot;
}

ALWAYS_INLINE void pool_release(const Machine *machine, __local EngineState *state, uint slot)
{
    machine->pool[slot].next = state->pool_free;
    state->pool_free = slot;
    state->pool_used--;
}

/* A queue keeps its records' slots in order in a list of chunks (QueueChunk), this simulator's
 * own layout; its head and tail are positions, chunk << 4 | index (index < CHUNK_SLOTS while
 * the queue holds a record there). The host sizes the chunks so that they cannot run out:
 * a queue of n records spans fewer than n / CHUNK_SLOTS + 2 (rtecl/engine/memory.py). */
#define CHUNK_OF(pos) ((pos) >> 4)
#define CHUNK_INDEX(pos) ((pos) & 15u)

ALWAYS_INLINE uint chunk_alloc(const Machine *machine, __local EngineState *state)
{
    const uint c = state->chunk_free;
    state->chunk_free = machine->chunks[c].next;
    return c;
}

ALWAYS_INLINE void chunk_release(const Machine *machine, __local EngineState *state, uint c)
{
    machine->chunks[c].next = state->chunk_free;
    state->chunk_free = c;
}

/* The slot k places behind the head of a queue that holds more than k records (k < CHUNK_SLOTS). */
ALWAYS_INLINE uint queue_behind(const Machine *machine, uint head, uint k)
{
    __global const QueueChunk *c = machine->chunks + CHUNK_OF(head);
    const uint i = CHUNK_INDEX(head) + k;
    return i < CHUNK_SLOTS ? c->slot[i] : machine->chunks[c->next].slot[i - CHUNK_SLOTS];
}

/* Record `slot`, written by `unit`, joins the tail of treelet t's queue. */
ALWAYS_INLINE void treelet_queue_push(const Machine *machine, const Unit *unit, __local EngineState *state, uint t,
                                      uint slot, ulong now)
{
    __global TreeletQueue *q = machine->queues + t;
    if (q->size == 0u) {
        q->head = q->tail = chunk_alloc(machine, state) << 4;
    } else if (CHUNK_INDEX(q->tail) == CHUNK_SLOTS) {
        const uint c = chunk_alloc(machine, state);
        machine->chunks[CHUNK_OF(q->tail)].next = c;
        q->tail = c << 4;
    }
    machine->chunks[CHUNK_OF(q->tail)].slot[CHUNK_INDEX(q->tail)] = slot;
    q->tail++;
    q->size++;
    state->queued++;
    treelet_queue_changed(machine, state, t);
    COUNT(unit, TREELET_RAYS_STORED)++;
    pointer_update(machine, QUEUE_POINTERS + (2u * t + 1u) * POINTER_BYTES, now);  /* its tail */
}

/* How far behind the head a pop has the CPU fetch a record's header, and its stack's top
 * entries (whose place the header gives); below CHUNK_SLOTS. */
#define AHEAD_HEADER 8u
#define AHEAD_STACK 4u
#define AHEAD_ENTRIES 4u

/* The record at the head of treelet t's queue leaves it, for `unit` (the load that takes it
 * moves the head pointer once for all its records: load_from_treelet). */
ALWAYS_INLINE uint treelet_queue_pop(const Machine *machine, const Unit *unit, __local EngineState *state, uint t)
{
    __global TreeletQueue *q = machine->queues + t;
    const uint c = CHUNK_OF(q->head), slot = machine->chunks[c].slot[CHUNK_INDEX(q->head)];
    q->head++;
    q->size--;
    if (q->size == 0u) {
        chunk_release(machine, state, c);
    } else if (CHUNK_INDEX(q->head) == CHUNK_SLOTS) {
        q->head = machine->chunks[c].next << 4;
        chunk_release(machine, state, c);
    }
#if HOST_PREFETCHES
    /* For this simulator's own caches (no effect on the model): on a CPU, loading from a long
     * queue waited on its records' lines more than on anything else (perf, with treelets). A
     * loaded ray's run reads its stack from the top down. */
    if (q->size > AHEAD_HEADER) HOST_PREFETCH(machine->pool + queue_behind(machine, q->head, AHEAD_HEADER), sizeof(TreeletRay));
    if (q->size > AHEAD_STACK) {
        const uint r = queue_behind(machine, q->head, AHEAD_STACK);
        const uint top = machine->pool[r].sp, from = top > AHEAD_ENTRIES ? top - AHEAD_ENTRIES : 0u;
        HOST_PREFETCH(record_stack(machine, r) + from, (top - from) * sizeof(TreeletEntry));
    }
    if (CHUNK_INDEX(q->head) == 0u && q->size > CHUNK_SLOTS) HOST_PREFETCH(machine->chunks + machine->chunks[CHUNK_OF(q->head)].next, 64u);
#endif
    state->queued--;
    COUNT(unit, TREELET_RAYS_LOADED)++;
    return slot;
}

/* A record's header and its stack entries j0 .. j1 - 1 cross memory at `now` (stored or loaded):
 * the cycle their transfer is done. */
ALWAYS_INLINE ulong record_transfer(const Machine *machine, uint slot, uint j0, uint j1, int header, ulong now)
{
    ulong done = now;
    if (header) done = memory_transfer(machine, POOL_BASE + slot * TREELET_RAY_BYTES, TREELET_RAY_BYTES, now);
    if (j1 > j0) {
        const ulong r = memory_transfer(machine, POOL_STACK_BASE + slot * RECORD_STACK_STRIDE + j0 * TREELET_ENTRY_BYTES,
                                        (j1 - j0) * TREELET_ENTRY_BYTES, now);
        done = MAX(done, r);
    }
    return done;
}
#endif

/* No ray waits in any queue the IO unit can load from. */
ALWAYS_INLINE int no_rays(const Machine *machine, const __local EngineState *state)
{
#if TREELETS
    return queue_key_size(machine->tournament[TOURNAMENT_ROOT]) == 0u;
#else
    return input_queue_size(state) == 0u;
#endif
}


#endif
