/* UNITS ray traversal engines in one clock, cycle by cycle (SPEC §1, §7). Each unit (a Unit:
 * THREADS threads of 4 rays, its traversal unit (engine_traversal.h), geometry unit
 * (engine_geometry.h), L1 caches and IO unit (engine_io.h)) shares the L2 (engine_cache.h),
 * main memory (engine_memory.h) and the queues (engine_queues.h, engine_scheduler.h) with the
 * others (the Machine).
 *
 * One work-item runs the whole machine: it is one sequential state machine, and its state lives
 * in global buffers, so a launch simply resumes where the last one stopped. Time advances from
 * event to event: in the cycles skipped nothing can issue, and they are classified (idle by
 * cause) in one step. In a cycle the units act in order, each retiring, loading, then issuing
 * its traversal and geometry passes.
 *
 * The traversal step, stack pop and triangle test are the functional kernels' code (trav.h, the
 * structure's header, triangle.h) with PACKET = 4. */
#include "engine_geometry.h"
#include "engine_scheduler.h"

/* What a unit's threads wait for: the traversal unit, the geometry unit, the IO unit to write
 * their results (done), or rays (idle). Each is a tournament (winner) tree over the unit's
 * thread slots: leaf i holds thread i's key, ready << THREAD_INDEX_BITS | i (idle: i), or EMPTY
 * where the thread waits for something else; every inner node holds the smaller of its two
 * children, so the root is the thread that has waited longest, ties to the lowest index. A
 * thread that moves rewrites its leaf in the tree it leaves and the one it joins, each followed
 * by a walk of fixed length up to the root (branch-free: measured faster than stopping where a
 * node keeps its value). (An 8-ary tree, one 64 B line per node,
 * measured slower on PoCL.) The trees live in global memory, sized at launch. */
#define TREE_LEVELS THREAD_INDEX_BITS
#define TREE_LEAVES (1u << TREE_LEVELS)
#define TREE_ROOT 1u
#define TREE_NODES (2u * TREE_LEAVES)
#define THREAD_MASK ((1ul << THREAD_INDEX_BITS) - 1ul)
#define EMPTY ((ulong)-1)
enum { WAIT_TRAV, WAIT_GEOM, WAIT_DONE, WAIT_IDLE, WAIT_KINDS };

typedef __global ulong *ThreadTree;

ALWAYS_INLINE void tree_set(ThreadTree node, int i, ulong key)
{
    /* The new minimum of each node on the path is the running minimum of the key and the
     * siblings met on the way up: every load is a sibling's, none waits for a store. The walk
     * is unrolled by hand: PoCL unrolls no loop of its own accord. */
    uint k = TREE_LEAVES + (uint)i;
    ulong m = key;
    node[k] = key;
#pragma unroll
    for (uint l = 0; l < TREE_LEVELS; ++l, k >>= 1) {
        m = MIN(m, node[k ^ 1u]);
        node[k >> 1] = m;
    }
}

ALWAYS_INLINE ulong tree_top(ThreadTree node) { return node[TREE_ROOT]; }
ALWAYS_INLINE ulong tree_next(ThreadTree node) { return node[TREE_ROOT] == EMPTY ? NEVER : node[TREE_ROOT] >> THREAD_INDEX_BITS; }
ALWAYS_INLINE int tree_thread(ulong key) { return (int)(key & THREAD_MASK); }

typedef struct {
    ThreadTree tree[WAIT_KINDS];
    uint n_idle, n_mem;  /* idle threads; threads waiting for a cache fill */
} Waiting;

ALWAYS_INLINE uint wait_kind(uint state)
{
    return state == THREAD_TRAV ? WAIT_TRAV : state == THREAD_GEOM ? WAIT_GEOM
         : state == THREAD_DONE ? WAIT_DONE : WAIT_IDLE;
}

ALWAYS_INLINE ulong wait_key(__global const EngineThread *thread, int i)
{
    return thread->state == THREAD_IDLE ? (ulong)i : (thread->ready << THREAD_INDEX_BITS) | (ulong)i;
}

/* Thread i leaves tree `from` (the one it was taken from) and joins the tree of what it now
 * waits for. */
ALWAYS_INLINE void wait_for(Waiting *w, __global const EngineThread *thread, int i, uint from)
{
    const uint to = wait_kind(thread->state);
    if (to != from) {
        tree_set(w->tree[from], i, EMPTY);
        w->n_idle += (to == WAIT_IDLE) - (from == WAIT_IDLE);
    }
    tree_set(w->tree[to], i, wait_key(thread, i));
}

/* The trees of a unit's threads, built bottom-up from the thread records (the records are the
 * state: a launch may resume any engine). */
ALWAYS_INLINE void build_trees(Waiting *w, __global const EngineThread *threads)
{
    w->n_idle = w->n_mem = 0u;
    for (uint k = 0; k < WAIT_KINDS; ++k)
        for (uint i = 0; i < TREE_LEAVES; ++i) w->tree[k][TREE_LEAVES + i] = EMPTY;
    for (int i = 0; i < THREADS; ++i) {
        w->tree[wait_kind(threads[i].state)][TREE_LEAVES + i] = wait_key(threads + i, i);
        w->n_idle += threads[i].state == THREAD_IDLE;
        w->n_mem += (threads[i].flags & TF_MEMWAIT) != 0;
    }
    for (uint k = 0; k < WAIT_KINDS; ++k)
        for (uint n = TREE_LEAVES - 1; n >= 1u; --n) w->tree[k][n] = MIN(w->tree[k][2u * n], w->tree[k][2u * n + 1u]);
}

/* No ray waits in any queue the IO unit can load from. */
ALWAYS_INLINE int no_rays(const Machine *machine, const __local EngineState *state)
{
#if TREELETS
    return tournament_size(machine->tournament[1]) == 0u;
#else
    return input_queue_size(state) == 0u;
#endif
}

/* The cycles at which each of a unit's parts can act next. */
typedef struct { ulong trav, geom, done, io; } NextEvents;

ALWAYS_INLINE NextEvents next_events(const Waiting *w, const UnitState *regs, ulong now, int queue_empty)
{
    NextEvents e;
    const ulong t_trav = tree_next(w->tree[WAIT_TRAV]), t_geom = tree_next(w->tree[WAIT_GEOM]);
    e.trav = t_trav == NEVER ? NEVER : MAX(t_trav, regs->trav_free);
    e.geom = t_geom == NEVER ? NEVER : MAX(t_geom, regs->geom_free);
    e.done = tree_next(w->tree[WAIT_DONE]);
    e.io = (w->n_idle && !queue_empty) ? MAX(now, regs->io_free) : NEVER;
    return e;
}

/* resume_phase of a unit that stopped after its IO unit's part of a cycle, with whether its
 * traversal and geometry units were due to issue in it. */
#define PHASE_AFTER_IO 1u
#define PHASE_TRAV_DUE 2u
#define PHASE_GEOM_DUE 4u

/* The IO unit's part of a unit's cycle `now`: it writes finished threads' results and stores
 * leaving rays, then loads one idle thread (every IO_CYCLES cycles) from the queue the scheduler
 * picks. 0, or why the launch must stop; a stop for a store after the load keeps in
 * state->resume_phase that the IO unit is done and which passes were `due`. */
ALWAYS_INLINE uint io_cycle(const Machine *machine, const Unit *unit, __local EngineState *state, Waiting *w,
                            ulong now, uint due)
{
    __global EngineThread *threads = unit->threads;
    UnitState *regs = unit->regs;
    uint stop = 0u;
    while (tree_next(w->tree[WAIT_DONE]) <= now) {
        const int i = tree_thread(tree_top(w->tree[WAIT_DONE]));
        __global EngineThread *thread = threads + i;
        if ((stop = retire_thread(machine, unit, state, thread, i, now))) return stop;
        thread->state = THREAD_IDLE;
        thread->since = now;
        wait_for(w, thread, i, WAIT_DONE);
    }
    /* Rays the shader stores for this cycle's results count as there: with none stored yet,
     * the load below stops for them before anything else issues in this cycle. */
    const Unseen unseen_now = w->n_idle && regs->io_free <= now ? input_queue_unseen(state) : (Unseen){0u, 0u};
    const int waiting = unseen_now.coming || unseen_now.maybe;
    if (w->n_idle && regs->io_free <= now && (waiting || !no_rays(machine, state))) {
        const int i = tree_thread(tree_top(w->tree[WAIT_IDLE]));
        __global EngineThread *thread = threads + i;
#if TREELETS
        const uint t = schedule(machine, state, unit);
        const int from_input = t == 0u && machine->queues[0].size == 0u;
#else
        const uint t = 0u;
        const int from_input = 1;
#endif
        /* A thread takes up to 4 rays: fewer than 4 in the input queue, and it would take rays
         * the shader has stored for results it has not seen (those of this cycle count).
         * SHADE_EAGERLY (a test of exactness) stops whenever such rays exist. */
        if (t == SCHEDULE_SHADE || (waiting && (SHADE_EAGERLY || (from_input && input_queue_size(state) < 4u)))) {
            state->shade_cause = t == SCHEDULE_SHADE ? SHADE_DECISION : SHADE_LOAD;
            return ENGINE_STOP_SHADE;
        }
        COUNT(unit, TC_IDLE) += now - thread->since;
#if TREELETS
        if (!from_input) load_from_treelet(machine, unit, state, thread, i, t, now);
        else
#endif
        load_from_input(machine, unit, state, thread, now);
        wait_for(w, thread, i, WAIT_IDLE);
        regs->io_free = now + IO_CYCLES;
        if (host_store_due(state)) {
            state->resume_phase = due | PHASE_AFTER_IO;
            state->shade_cause = SHADE_STORE;
            return ENGINE_STOP_SHADE;
        }
    }
    return 0u;
}

/* One unit's work in cycle `now`: its IO unit's part (io_cycle), then the traversal and
 * geometry units issue. 0, or why the launch must stop. A launch that stopped for a store after
 * the load (host_store_due) resumes past it (state->resume_phase): the passes issue as they
 * were due at the cycle's start, whatever the thread loaded. */
ALWAYS_INLINE uint unit_cycle(const Machine *machine, const Unit *unit, __local EngineState *state, Waiting *w,
                              const NextEvents *e, ulong now)
{
    __global EngineThread *threads = unit->threads;
    UnitState *regs = unit->regs;
    uint stop = 0u;
    const uint resumed = state->resume_phase;
    const uint due = resumed ? resumed : (e->trav <= now ? PHASE_TRAV_DUE : 0u) | (e->geom <= now ? PHASE_GEOM_DUE : 0u);
    state->resume_phase = 0u;
    if (!resumed && (stop = io_cycle(machine, unit, state, w, now, due))) return stop;
    if (due & PHASE_TRAV_DUE) {
        const int i = tree_thread(tree_top(w->tree[WAIT_TRAV]));
        __global EngineThread *thread = threads + i;
        const uint was = thread->flags & TF_MEMWAIT;
        uint busy;
        if ((stop = trav_pass(machine, unit, state, thread, i, now, &busy))) {
            state->error_ray = stop == ENGINE_STOP_POOL ? 0u : thread->id[0];
            return stop;
        }
        regs->trav_free = now + busy;
        COUNT(unit, TRAV_BUSY_CYCLES) += busy;
        w->n_mem += (uint)((thread->flags & TF_MEMWAIT) != 0) - (uint)(was != 0);
        wait_for(w, thread, i, WAIT_TRAV);
    }
    if (due & PHASE_GEOM_DUE) {
        const int i = tree_thread(tree_top(w->tree[WAIT_GEOM]));
        __global EngineThread *thread = threads + i;
        const uint was = thread->flags & TF_MEMWAIT;
        const uint busy = geom_pass(machine, unit, state, thread, i, now, &stop);
        if (stop) {
            state->error_ray = thread->id[0];
            return stop;
        }
        regs->geom_free = now + busy;
        w->n_mem += (uint)((thread->flags & TF_MEMWAIT) != 0) - (uint)(was != 0);
        wait_for(w, thread, i, WAIT_GEOM);
    }
    return 0u;
}

__kernel void engine_run(__global const uchar *image, __global QueueRay *ring,
                         __global ulong *ring_loaded_at, __global Result *results,
                         __global EngineThread *threads, __global StackEntry *stacks,
                         __global CacheWay *l1_node, __global CacheWay *l1_vertex, __global CacheWay *l2,
                         __global EngineState *state_buffer, __global UnitState *unit_regs,
                         __global MemoryChannel *channels, __global ulong *counters,
                         __global ulong *latency_histogram,
                         __global uint2 *event_log, __global uint *event_count, const uint event_cap,
                         __global const uint *treelet_start, __global TreeletQueue *queues,
                         __global ulong *tournament, __global TreeletRay *pool,
                         __global TreeletEntry *pool_stack, __global QueueChunk *chunks,
                         __global TreeletEntry *lane_stacks,
                         __global ulong *thread_trees, __global const uint *spawn_first,
                         __global const QueueRay *prepared, const ulong max_cycle)
{
    const Machine mach = {image, l2, channels, counters, unit_regs, event_log, event_count, event_cap,
                          ring, ring_loaded_at, results, treelet_start, queues, tournament, pool, pool_stack,
                          chunks, spawn_first, prepared};
    const Machine *machine = &mach;
    Unit units[UNITS];
    Waiting waiting[UNITS];
    /* The units' counters, row u + 1 of `counters`, and the engine's state are kept in local
     * memory while the launch runs: stores to them cannot alias the machine's buffers, and,
     * unlike a private copy, the compiler keeps them in memory rather than carrying every
     * field through the event loop in registers (a private copy of each cost PoCL 9-10% of
     * the kernel's instructions in moves). Local memory bounds the units (check_units_fit). */
    __local ulong unit_counters[UNITS * N_COUNTERS];
    for (uint i = 0; i < UNITS * N_COUNTERS; ++i) unit_counters[i] = counters[N_COUNTERS + i];
    __local EngineState state_l;
    __local EngineState *state = &state_l;
    *state = *state_buffer;
    /* The units' registers, read and written at every event, are private (schedulers share
     * `active`, in unit_regs): in local memory they measured 1% more instructions. */
    UnitState regs[UNITS];
    for (uint u = 0; u < UNITS; ++u) regs[u] = unit_regs[u];
    ulong now = state->now;
    uint stop = 0u;
    for (uint u = 0; u < UNITS; ++u) {
        const ulong t0 = (ulong)u * THREADS;
        units[u] = (Unit){u, regs + u, unit_counters + u * N_COUNTERS, latency_histogram + u * LATENCY_BINS,
                          l1_node + u * L1N_SETS * L1N_WAYS, l1_vertex + u * L1V_SETS * L1V_WAYS,
                          threads + t0, stacks + t0 * STACK_CAP, lane_stacks + t0 * 4 * RAY_STACK};
        Waiting *w = waiting + u;
        for (uint k = 0; k < WAIT_KINDS; ++k) w->tree[k] = thread_trees + ((ulong)u * WAIT_KINDS + k) * TREE_NODES;
        build_trees(w, units[u].threads);
    }
    input_queue_admit(machine, state);  /* rays the host handed over since */
#if TREELETS
    treelet_queue_changed(machine, state, 0u);
#endif
    NextEvents events[UNITS];
    /* A launch that stopped in unit u resumes there: the units before it have run that cycle,
     * as they would have had the launch gone on. */
    const ulong resumed_at = now;
    uint resume = state->resume_unit;
    for (;;) {
        const int queue_empty = no_rays(machine, state);
        ulong next = NEVER;
        int any_idle = 0;
        for (uint u = 0; u < UNITS; ++u) {
            events[u] = next_events(waiting + u, units[u].regs, now, queue_empty);
            next = MIN(next, MIN(MIN(events[u].trav, events[u].geom), MIN(events[u].done, events[u].io)));
            any_idle |= waiting[u].n_idle != 0;
        }
        if (host_store_due(state)) {  /* the host had not stored for the last results yet */
            stop = ENGINE_STOP_SHADE;
            state->shade_cause = SHADE_STORE;
            break;
        }
        /* Threads idle for want of rays that the host is still to store: let it shade now, so
         * that they reach the engine at the cycle they are stored, not a launch later. */
        if (any_idle && queue_empty) {
            const Unseen unseen = input_queue_unseen(state);
            if (unseen.coming || unseen.maybe) {
                stop = ENGINE_STOP_SHADE;
                state->shade_cause = SHADE_IDLE;
                break;
            }
        }
        if (next == NEVER) { stop = ENGINE_STOP_IDLE; break; }
        const ulong until = MIN(next, max_cycle);
        /* Cycles [now, until) in which a unit issues nothing, by cause: some thread waiting for
         * a cache fill first, else idle threads that find no ray, else other (pipeline latency). */
        for (uint u = 0; u < UNITS; ++u) {
            UnitState *regs = units[u].regs;
            const uint cause = waiting[u].n_mem ? 0u : (waiting[u].n_idle && queue_empty) ? 1u : 2u;
            const ulong trav_idle = until > MAX(now, regs->trav_free) ? until - MAX(now, regs->trav_free) : 0;
            const ulong geom_idle = until > MAX(now, regs->geom_free) ? until - MAX(now, regs->geom_free) : 0;
            units[u].counters[C_TRAV_IDLE_MEM + cause] += trav_idle;
            units[u].counters[C_GEOM_IDLE_MEM + cause] += geom_idle;
            regs->trav_free = MAX(regs->trav_free, until);
            regs->geom_free = MAX(regs->geom_free, until);
        }
        now = until;
        if (now != resumed_at) resume = state->resume_phase = 0u;
        if (next >= max_cycle) { stop = ENGINE_STOP_LAUNCH; break; }
        uint u = resume;
        resume = 0u;
        for (; u < UNITS && !stop; ++u)
            stop = unit_cycle(machine, units + u, state, waiting + u, events + u, now);
        if (stop) { resume = u - 1u; break; }
    }
    state->resume_unit = resume;
    state->now = now;
    state->stop = stop;
    *state_buffer = *state;
    for (uint i = 0; i < UNITS * N_COUNTERS; ++i) counters[N_COUNTERS + i] = unit_counters[i];
    for (uint u = 0; u < UNITS; ++u) {
        unit_regs[u].trav_free = regs[u].trav_free;
        unit_regs[u].geom_free = regs[u].geom_free;
        unit_regs[u].io_free = regs[u].io_free;
    }
}
