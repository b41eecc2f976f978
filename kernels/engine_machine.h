/* The machine as the kernel sees it: UNITS ray traversal engines (SPEC §7), each with its
 * threads, traversal and geometry units, stacks, L1 caches and IO unit (a Unit), sharing the
 * L2, main memory and the ray queues (the Machine). Build-time parameters come from
 * rtecl/engine/engine.py (Engine._defines); counter indices C_<NAME> from
 * rtecl/engine/counters.py; the enumerations from rtecl/engine/records.py. */
#ifndef RTECL_ENGINE_MACHINE_H
#define RTECL_ENGINE_MACHINE_H
#define STACK_SPACE __global
#include "engine_layouts.h"
#include "accel.h"
#include "vertices.h"

/* Whether a pass fetches `ref`'s record through the L1 node cache: an inner node always; a
 * B-KD leaf with LEAF_FETCH, where a leaf is a node-sized record of its own (at LEAF_BASE, in
 * triangle order) rather than decoded from its parent's child reference. */
#if LEAF_FETCH
#define FETCHED_REF(ref) (REF_KIND(ref) == REF_INNER || REF_KIND(ref) == REF_TRIANGLE)
#else
#define FETCHED_REF(ref) (REF_KIND(ref) == REF_INNER)
#endif

#define NEVER ((ulong)-1)
#define NO_SLOT 0xFFFFFFFFu

/* Why a pass could not complete: the launch stops with ENGINE_STOP_*. */
#define PASS_OK 0u
#define PASS_STACK_OVERFLOW ENGINE_STOP_OVERFLOW
#define PASS_RAY_STACK_OVERFLOW ENGINE_STOP_RAY_STACK
#define PASS_POOL_FULL ENGINE_STOP_POOL

/* What the units share. */
typedef struct {
    __global const uchar *image;
    __global CacheWay *l2;
    __global CacheFill *l2_fill;  /* beside each way of the L2, its fill's cycle */
    __global MemoryChannel *channels;
    __global ulong *shared_counters;  /* counters of no unit: stores into the input queue */
    __global UnitState *unit_regs;    /* every unit's registers (schedulers look at the others') */
    __global uint2 *event_log;
    __global uint *event_count;
    uint event_cap;
    /* The input queue: ring slots and, per slot, the cycle its last ray was loaded. */
    __global QueueRay *ring;
    __global ulong *ring_loaded_at;
    __global Result *results;
    /* Treelets (TREELETS=1; 1-element placeholders otherwise): each treelet's first node, its
     * queue, the scheduler's tournament tree over queue sizes, the pool of queue records and
     * their stacks, and the chunks that hold the queues' order. */
    __global const uint *treelet_start;
    __global TreeletQueue *queues;
    __global ulong *tournament;
    __global TreeletRay *pool;
    __global TreeletEntry *pool_stack;
    __global QueueChunk *chunks;
    /* Rays prepared ahead (rtecl/engine/launches.py Launches.prepare): for ray id i below
     * prepared_ids, spawn_first[i] is the first of the prepared records its result makes the
     * shader store (LIST_END: none prepared). */
    __global const uint *spawn_first;
    __global const QueueRay *prepared;
    /* ATTRIBUTE=1: each ray's costs, RAY_COSTS per ray id (engine_costs.h); a 1-element
     * placeholder otherwise. */
    __global uint *ray_costs;
} Machine;

/* One unit: its registers, its counters, its caches and its threads. */
typedef struct {
    uint index;
    UnitState *regs;  /* a copy in private memory for the launch (engine_run); the treelet its
                       * IO unit loads from (`active`) is read and written in unit_regs */
    __local ulong *counters;  /* a copy in local memory for the launch (engine_run) */
    __global ulong *latency_histogram;
    __global CacheWay *l1_node, *l1_vertex;
    __global CacheFill *l1_node_fill, *l1_vertex_fill;
    __global EngineThread *threads;
    __global StackEntry *stacks;
    __global TreeletEntry *lane_stacks;  /* defer crossing: every ray's on-chip stack */
} Unit;

#define COUNT(unit, name) ((unit)->counters[C_##name])

/* With EVENTS=1, the first event_cap events as (kind, value) pairs: an EVENT_* kind. */
ALWAYS_INLINE void record_event(const Machine *machine, uint kind, uint value)
{
#if EVENTS
    uint k = *machine->event_count;
    if (k < machine->event_cap) { machine->event_log[k] = (uint2)(kind, value); *machine->event_count = k + 1; }
#endif
}

/* Thread `tid`'s stack in its unit's stack buffer. */
ALWAYS_INLINE __global StackEntry *thread_stack(const Unit *unit, int tid)
{
    return unit->stacks + tid * STACK_CAP;
}

#endif
