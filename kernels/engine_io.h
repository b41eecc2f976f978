/* A unit's IO unit (SPEC §1.5, §3): in its part of each cycle (io_cycle) it writes the results
 * of finished rays or, with treelets, stores rays that leave a treelet into the queue of the
 * treelet they go to next (engine_crossing.h), then loads an idle thread with rays from the
 * queue the scheduler picks (engine_scheduler.h). Every record it moves crosses main memory
 * (memory_transfer); a load's thread waits for its records to arrive. */
#ifndef RTECL_ENGINE_IO_H
#define RTECL_ENGINE_IO_H
#include "engine_crossing.h"
#include "engine_scheduler.h"

/* Up to 4 rays from the head of the input queue into idle thread `thread`; they start at the
 * root. */
ALWAYS_INLINE void load_from_input(const Machine *machine, const Unit *unit, __local EngineState *state,
                                   __global EngineThread *thread, ulong now)
{
    const uint n = MIN(4u, input_queue_size(state));
#if TREELETS
    record_event(machine, EVENT_LOAD, 0u);  /* a load from the root treelet's queue (load_from_treelet) */
#endif
    float near[4], far[4];
    for (uint k = 0; k < 4; ++k) {
        const QueueRay q = machine->ring[(state->ring_head + (k < n ? k : 0u)) % state->ring_slots];
        empty_lane(thread, k);
        thread->pre[k] = ray_prepare(q.ray);
        thread->ray[k] = q.ray;
        thread->tmin[k] = q.ray.tmin;
        thread->tmax[k] = q.ray.tmax;
        near[k] = k < n ? q.ray.tmin : 1.0f;
        far[k] = k < n ? q.ray.tmax : 0.0f;
        if (k < n) {
            thread->id[k] = q.id; thread->rflags[k] = q.flags; thread->spawn[k] = q.spawn;
            thread->lane_state[k] = LANE_ACTIVE;
        }
    }
    const ulong arrived = input_queue_take(machine, unit, state, n, now);
    COUNT(unit, RAYS_LOADED) += n;
    COUNT(unit, THREADS_LOADED)++;
    const uint ref = accel_root(machine->image, thread->pre, near, far);
    for (uint k = 0; k < 4; ++k) { thread->near[k] = near[k]; thread->far[k] = far[k]; }
    thread_begin(thread, n, 0u, MAX(now + IO_LAT, arrived));
    thread->ref = ref;
    thread->state = !packet_active(near, far) ? THREAD_DONE : FETCHED_REF(ref) ? THREAD_TRAV : THREAD_GEOM;
#if TREELETS
    treelet_queue_changed(machine, state, 0u);
#endif
}

/* The shader stores, at `now`, the n rays the host prepared for ray `id`'s result
 * (rtecl/engine/shading_ahead.py), as it would after reading the result: they join the
 * input queue now, in the order of the results. Only while every earlier store has been made
 * (none waits on the host, no result still owes rays) and the ring has room for them; else the
 * host makes this store too, as for any result (0 returned). */
ALWAYS_INLINE uint store_prepared(const Machine *machine, __local EngineState *state, uint id, uint n, ulong now)
{
    if (n == 0u || id >= state->prepared_ids) return 0u;
    const uint first = machine->spawn_first[id];
    if (first == LIST_END || state->host_waiting || state->spawn_exact || state->spawn_bound ||
        state->ring_tail - state->ring_head + n > state->ring_slots)
        return 0u;
    for (uint j = 0; j < n; ++j) {
        QueueRay q = machine->prepared[first + j];
        q.cycle = now;
        machine->ring[state->ring_tail++ % state->ring_slots] = q;
    }
    input_queue_admit(machine, state);
#if TREELETS
    treelet_queue_changed(machine, state, 0u);
#endif
    return SPAWN_STORED;
}

/* The IO unit writes lane k's result; the shader reads it (both cross memory). */
ALWAYS_INLINE void write_result(const Machine *machine, const Unit *unit, __local EngineState *state,
                                __global EngineThread *thread, uint k, ulong now)
{
    const uint at = RESULTS_BASE + (uint)(state->res_written++ % RESULT_SLOTS) * RESULT_BYTES;
    const uint w = thread->spawn[k];
    memory_transfer(machine, at, RESULT_BYTES, now);  /* the IO unit's store, at the result queue's tail */
    pointer_update(machine, RESULT_POINTERS + POINTER_BYTES, now);
    memory_transfer(machine, at, RESULT_BYTES, now);  /* the shader's read, from its head */
    pointer_update(machine, RESULT_POINTERS, now);
    COUNT(unit, RAYS_FINISHED)++;
    COUNT(unit, RESULT_CYCLE_SUM) += now;
    ray_cost(machine, thread->id[k], COST_LATENCY, (uint)now);
    const uint n = thread->hit[k].prim >= 0 ? SPAWN_ON_HIT(w) : SPAWN_ON_MISS(w);
    const uint stored = SPAWN_IS_BOUND(w) ? 0u : store_prepared(machine, state, thread->id[k], n, now);
    if (!stored) {
        if (SPAWN_IS_BOUND(w)) state->spawn_bound += n; else state->spawn_exact += n;
    }
    /* The spawn word goes with the result, so that the host knows which rays it will store. */
    machine->results[state->res_count++] = (Result){thread->hit[k], thread->id[k], w | stored, now};
}

/* A finished thread's rays: each is written as a result, or (treelets) stored in the queue of
 * the treelet it needs next. 0, or why the launch must stop: nothing is changed then, but for a
 * STORE stop (host_store_due) after a lane's result, where the lanes done are RETIRED and the
 * next launch goes on with the others. */
ALWAYS_INLINE uint retire_thread(const Machine *machine, const Unit *unit, __local EngineState *state,
                                 __global EngineThread *thread, int tid, ulong now)
{
    if (state->res_count + thread->nrays > state->res_cap) return ENGINE_STOP_RESULTS;
#if TREELETS && CROSSING_DEFER
    if (state->pool_used + thread->nrays > state->pool_cap) return ENGINE_STOP_POOL;
#endif
    for (uint k = 0; k < thread->nrays; ++k) {
        if (thread->lane_state[k] != LANE_ACTIVE) continue;
        thread->lane_state[k] = LANE_RETIRED;  /* nothing below reads it: a stop resumes past it */
#if TREELETS
        const int done = (thread->rflags[k] & QUEUE_RAY_ANY_HIT) && thread->hit[k].prim >= 0;
#if CROSSING_DEFER
        if (!done && lane_goes_on(machine, unit, state, thread, tid, k, now)) continue;
#else
        if (!done && lane_goes_on(machine, unit, state, thread, k, now)) continue;
        if (thread->slot[k] != NO_SLOT) pool_release(machine, state, thread->slot[k]);
#endif
#endif
        write_result(machine, unit, state, thread, k, now);
        if (host_store_due(state)) {
            state->shade_cause = SHADE_STORE;
            return ENGINE_STOP_SHADE;
        }
    }
    return 0u;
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
        const uint t = schedule(machine, state, unit, now);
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

#endif
