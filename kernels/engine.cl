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
#include "engine_io.h"
#include "engine_traversal.h"

/* The cycles at which each of a unit's parts can act next. */
typedef struct { ulong trav, geom, done, io; } NextEvents;

/* The IO unit's: it loads for idle threads while the queues hold rays. */
ALWAYS_INLINE ulong io_event(const Waiting *w, const UnitState *regs, ulong now, int queue_empty)
{
    return (w->n_idle && !queue_empty) ? MAX(now, regs->io_free) : NEVER;
}

ALWAYS_INLINE NextEvents next_events(const Waiting *w, const UnitState *regs, ulong now, int queue_empty)
{
    NextEvents e;
    const ulong t_trav = tree_next(w->tree[WAIT_TRAV]), t_geom = tree_next(w->tree[WAIT_GEOM]);
    e.trav = t_trav == NEVER ? NEVER : MAX(t_trav, regs->trav_free);
    e.geom = t_geom == NEVER ? NEVER : MAX(t_geom, regs->geom_free);
    e.done = tree_next(w->tree[WAIT_DONE]);
    e.io = io_event(w, regs, now, queue_empty);
    return e;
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
        w->n_mem[WAIT_TRAV] += (uint)((thread->flags & TF_MEMWAIT) != 0) - (uint)(was != 0);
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
        COUNT(unit, GEOM_BUSY_CYCLES) += busy;
        w->n_mem[WAIT_GEOM] += (uint)((thread->flags & TF_MEMWAIT) != 0) - (uint)(was != 0);
        wait_for(w, thread, i, WAIT_GEOM);
    }
    return 0u;
}

/* The first cycle at which any of a unit's parts can act (next_events). */
ALWAYS_INLINE ulong wake_of(const NextEvents *e) { return MIN(MIN(e->trav, e->geom), MIN(e->done, e->io)); }

/* Cycles [from, until) in which a unit's traversal or geometry unit issues nothing, by cause:
 * one of the threads that go on in it waiting for memory first, else idle threads that find no
 * ray, else other (pipeline latency, the other unit). The cause holds from `from` on: it changes
 * only when the unit acts or, for a unit with idle threads, when the queues empty or fill, and
 * each of those first accounts the cycles before it. */
ALWAYS_INLINE void account_idle(const Unit *unit, const Waiting *w, ulong from, ulong until, int queue_empty)
{
    UnitState *regs = unit->regs;
    const uint other = (w->n_idle && queue_empty) ? 1u : 2u;
    const ulong trav_idle = until > MAX(from, regs->trav_free) ? until - MAX(from, regs->trav_free) : 0;
    const ulong geom_idle = until > MAX(from, regs->geom_free) ? until - MAX(from, regs->geom_free) : 0;
    unit->counters[C_TRAV_IDLE_MEM + (w->n_mem[WAIT_TRAV] ? 0u : other)] += trav_idle;
    unit->counters[C_GEOM_IDLE_MEM + (w->n_mem[WAIT_GEOM] ? 0u : other)] += geom_idle;
    regs->trav_free = MAX(regs->trav_free, until);
    regs->geom_free = MAX(regs->geom_free, until);
}

__kernel void engine_run(__global const uchar *image, __global QueueRay *ring,
                         __global ulong *ring_loaded_at, __global Result *results,
                         __global EngineThread *threads, __global StackEntry *stacks,
                         __global CacheWay *l1_node, __global CacheWay *l1_vertex, __global CacheWay *l2,
                         __global CacheFill *l1_node_fill, __global CacheFill *l1_vertex_fill,
                         __global CacheFill *l2_fill,
                         __global EngineState *state_buffer, __global UnitState *unit_regs,
                         __global MemoryChannel *channels, __global ulong *counters,
                         __global ulong *latency_histogram,
                         __global uint2 *event_log, __global uint *event_count, const uint event_cap,
                         __global const uint *treelet_start, __global TreeletQueue *queues,
                         __global ulong *tournament, __global TreeletRay *pool,
                         __global TreeletEntry *pool_stack, __global QueueChunk *chunks,
                         __global TreeletEntry *lane_stacks,
                         __global ulong *thread_trees, __global const uint *spawn_first,
                         __global const QueueRay *prepared, __global uint *ray_costs, const ulong max_cycle)
{
    const Machine mach = {image, l2, l2_fill, channels, counters, unit_regs, event_log, event_count, event_cap,
                          ring, ring_loaded_at, results, treelet_start, queues, tournament, pool, pool_stack,
                          chunks, spawn_first, prepared, ray_costs};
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
                          l1_node_fill + u * L1N_SETS * L1N_WAYS, l1_vertex_fill + u * L1V_SETS * L1V_WAYS,
                          threads + t0, stacks + t0 * STACK_CAP, lane_stacks + t0 * 4 * RAY_STACK};
        Waiting *w = waiting + u;
        for (uint k = 0; k < WAIT_KINDS; ++k) w->tree[k] = thread_trees + ((ulong)u * WAIT_KINDS + k) * TREE_NODES;
        build_trees(w, units[u].threads);
    }
    input_queue_admit(machine, state);  /* rays the host handed over since */
#if TREELETS
    treelet_queue_changed(machine, state, 0u);
#endif
    /* Each unit's next events, the first of them (its wake: the loop's scan over the units reads
     * one word a unit, where taking the least of four cost 8 units a quarter of the kernel's extra
     * instructions over one) and the cycle from which its idle cycles are still to be accounted.
     * A cycle costs only the units that act in it: another unit's events change only with its
     * own actions, but for its IO unit's, which the queues' emptying or filling moves. */
    NextEvents events[UNITS];
    ulong wake[UNITS], since[UNITS];
    int queue_empty = no_rays(machine, state);
    for (uint u = 0; u < UNITS; ++u) {
        events[u] = next_events(waiting + u, units[u].regs, now, queue_empty);
        wake[u] = wake_of(events + u);
        since[u] = now;
    }
    /* A launch that stopped in unit u resumes there: the units before it have run that cycle,
     * as they would have had the launch gone on. */
    const ulong resumed_at = now;
    uint resume = state->resume_unit;
    for (;;) {
        ulong next = NEVER;
        int any_idle = 0;
        for (uint u = 0; u < UNITS; ++u) {
            next = MIN(next, wake[u]);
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
        now = MIN(next, max_cycle);
        if (now != resumed_at) resume = state->resume_phase = 0u;
        if (next >= max_cycle) { stop = ENGINE_STOP_LAUNCH; break; }
        /* The units act in order. One acts where an event of its own is due, where it resumes a
         * cycle, or where its idle threads could load rays the shader is still to store (the
         * launch stops for them there). */
        uint u = resume;
        resume = 0u;
        for (; u < UNITS; ++u) {
            Waiting *w = waiting + u;
            UnitState *regs = units[u].regs;
            if (wake[u] > now && !state->resume_phase) {
                if (!(w->n_idle && regs->io_free <= now)) continue;
                const Unseen unseen = input_queue_unseen(state);
                if (!(unseen.coming || unseen.maybe)) continue;
            }
            account_idle(units + u, w, since[u], now, queue_empty);
            since[u] = now;
            stop = unit_cycle(machine, units + u, state, w, events + u, now);
            const int empty = no_rays(machine, state);
            if (empty != queue_empty)  /* the other units' idle threads now find rays, or none */
                for (uint v = 0; v < UNITS; ++v) {
                    if (v == u || !waiting[v].n_idle) continue;
                    account_idle(units + v, waiting + v, since[v], now, queue_empty);
                    since[v] = now;
                    events[v].io = io_event(waiting + v, units[v].regs, now, empty);
                    wake[v] = wake_of(events + v);
                }
            queue_empty = empty;
            events[u] = next_events(w, regs, now, queue_empty);
            wake[u] = wake_of(events + u);
            if (stop) break;
        }
        if (stop) { resume = u; break; }
    }
    for (uint u = 0; u < UNITS; ++u) account_idle(units + u, waiting + u, since[u], now, queue_empty);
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
