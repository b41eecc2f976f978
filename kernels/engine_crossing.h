/* The treelet crossing (SPEC §3, TREELETS=1): how a ray leaves one treelet for the queue of
 * the next, and how a load brings it back, with its stack.
 *
 * CROSSING_DEFER=0, the default: a ray stops when its next node is in another treelet. Its
 * stack lives in its queue record: a load brings the record's top entries that belong to the
 * treelet (at most RUN_LIMIT, the *run*) onto the thread's stack, reading one more entry to find
 * where the run ends; the entries below stay in the record, in memory. A store writes the
 * record's header and the entries the ray pushed since. So a ray's on-chip state is SPEC §1.1's
 * (the thread's stack and the ray state buffer) plus its record's slot. Rays of one thread that
 * resume at the same node share one entry: they traverse together.
 *
 * CROSSING_DEFER=1 keeps the earlier model: a ray never enters a child in another treelet but
 * keeps it on an on-chip stack of its own (RAY_STACK entries), finishes the treelet, and is
 * stored then with that whole stack. */
#ifndef RTECL_ENGINE_CROSSING_H
#define RTECL_ENGINE_CROSSING_H
#include "engine_queues.h"
#include "engine_threads.h"

#if TREELETS
ALWAYS_INLINE uint in_run(const Machine *machine, uint t, __global const TreeletEntry *e, uint space)
{
    return e->inst == space && !outside_treelet(machine, t, e->ref);
}

/* The entry at distance d below the top of a lane's run (see load_from_treelet). */
ALWAYS_INLINE TreeletEntry run_entry(__global const TreeletEntry *run, uint d)
{
#if CROSSING_DEFER && ACCEL == 2
    /* A deferred node-BVH entry stands for a sibling pair, both with the parent's interval. */
    TreeletEntry e = run[0];
    e.ref += d;
    return e;
#else
    return run[-(int)d];
#endif
}

/* Up to 4 rays from the head of treelet t's queue into idle thread `tid`. Each brings its run:
 * the thread's stack gets, from the deepest distance below the top of a run to the top, one
 * entry per distinct node at that distance, holding the interval of every ray whose run has
 * that node there; the thread then starts by popping. A ray's own order is kept; rays resuming
 * at the same node share its entry. */
ALWAYS_INLINE void load_from_treelet(const Machine *machine, const Unit *unit, __local EngineState *state,
                                     __global EngineThread *thread, int tid, uint t, ulong now)
{
    const uint n = MIN(4u, machine->queues[t].size);
    record_event(machine, EVENT_LOAD, t);  /* the whole load sequence, for the reference model */
    __global const TreeletEntry *top[4];
    uint run[4];
    ulong arrived = now;
    for (uint k = 0; k < 4; ++k) {
        empty_lane(thread, k);
        run[k] = 0u;
        if (k >= n) continue;
        const uint slot = treelet_queue_pop(machine, unit, state, t);
        __global TreeletRay *rec = machine->pool + slot;
        const uint sp = rec->sp;
        __global TreeletEntry *entries = record_stack(machine, slot);
        ulong r;
#if CROSSING_DEFER
        __global TreeletEntry *own = unit->lane_stacks + (tid * 4 + k) * RAY_STACK;
        for (uint j = 0; j < sp; ++j) own[j] = entries[j];
        COUNT(unit, TREELET_ENTRIES_LOADED) += sp;
        r = record_transfer(machine, slot, 0u, sp, 1, now);
        top[k] = own + sp - 1u;
        run[k] = ACCEL == 2 ? 2u : 1u;
        thread->lane_sp[k] = sp - 1u;
        pool_release(machine, state, slot);
#else
        top[k] = entries + sp - 1u;
        /* The run: entries of this treelet, in the top entry's space; a run longer than
         * RUN_LIMIT is cut (the ray comes back to this queue for the rest). */
        uint more = 0u;
        while (run[k] < sp && (more = in_run(machine, t, entries + sp - 1u - run[k], top[k]->inst)) && run[k] < RUN_LIMIT)
            run[k]++;
        COUNT(unit, TREELET_RUNS_CUT) += run[k] < sp && more;
        const uint read = run[k] + (run[k] < sp);  /* the run, and the entry that ends it */
        COUNT(unit, TREELET_ENTRIES_LOADED) += read;
        r = record_transfer(machine, slot, sp - read, sp, 1, now);
        rec->sp = sp - run[k];
        thread->slot[k] = slot;
#endif
        arrived = MAX(arrived, r);
        thread->ray[k] = rec->ray;
        thread->id[k] = rec->id;
        thread->rflags[k] = rec->flags;
        thread->spawn[k] = rec->spawn;
        thread->tmin[k] = rec->ray.tmin;
        thread->tmax[k] = rec->ray.tmax;
        thread->hit[k] = rec->hit;
        thread->best_t[k] = rec->hit.t;
        thread->lane_state[k] = LANE_ACTIVE;
        /* The ray goes on in the space of its run (world, or an instance's). */
        const uint space = top[k]->inst;
        thread->inst[k] = space;
        thread->pre[k] = ray_prepare(space ? instance_ray(image_instance(machine->image, space - 1u), rec->ray) : rec->ray);
    }
    COUNT(unit, RAYS_LOADED) += n;
    COUNT(unit, THREADS_LOADED)++;
    pointer_update(machine, QUEUE_POINTERS + 2u * t * POINTER_BYTES, now);  /* the queue's head */
    treelet_queue_changed(machine, state, t);
    thread_begin(thread, n, t, MAX(now + IO_LAT, arrived));
    __global StackEntry *stack = thread_stack(unit, tid);
    uint deepest = 0u;
    for (uint k = 0; k < n; ++k) deepest = MAX(deepest, run[k]);
    uint sp = 0u;
    for (uint d = deepest; d-- > 0u;) {
        uint taken = 0u;
        for (uint k = 0; k < n; ++k) {
            if (run[k] <= d || (taken >> k & 1u)) continue;
            const TreeletEntry e = run_entry(top[k], d);
            StackEntry s;
            s.ref = e.ref;
            for (uint i = 0; i < 4; ++i) { s.near[i] = 1.0f; s.far[i] = 0.0f; }
            for (uint k2 = k; k2 < n; ++k2) {
                if (run[k2] <= d || (taken >> k2 & 1u)) continue;
                const TreeletEntry e2 = run_entry(top[k2], d);
                if (e2.ref != e.ref) continue;
                s.near[k2] = e2.near;
                s.far[k2] = far_to_hit(e2.far, thread->best_t[k2]);
                taken |= 1u << k2;
            }
            stack[sp++] = s;
        }
    }
    thread->sp = sp;
    COUNT(unit, MAX_STACK_DEPTH) = MAX(COUNT(unit, MAX_STACK_DEPTH), (ulong)sp);
    thread->flags = TF_POP;
    thread->state = THREAD_TRAV;
}

/* Lane k leaves its thread for good: empty on the thread's `sp` stack entries. */
ALWAYS_INLINE void lane_leave(const Unit *unit, __global EngineThread *thread, int tid, uint k, uint sp)
{
    __global StackEntry *stack = thread_stack(unit, tid);
    for (uint j = 0; j < sp; ++j) { stack[j].near[k] = 1.0f; stack[j].far[k] = 0.0f; }
    thread->lane_state[k] = LANE_STORED;
}

/* Record `slot` gets lane k's ray and hit and a stack of `depth` entries, of which those from
 * `written` up are new, and joins the queue of the treelet of its top entry: of the treelet
 * holding it when it is an inner node, else (a leaf or an instance, which every treelet may
 * visit: a run cut at its limit can leave one on top) of the thread's treelet, where it was. */
ALWAYS_INLINE void store_record(const Machine *machine, const Unit *unit, __local EngineState *state,
                                __global const EngineThread *thread, uint k, uint slot, uint written,
                                uint depth, ulong now)
{
    __global TreeletRay *rec = machine->pool + slot;
    rec->ray = thread->ray[k];
    rec->id = thread->id[k];
    rec->flags = thread->rflags[k];
    rec->hit = thread->hit[k];
    rec->sp = depth;
    rec->spawn = thread->spawn[k];
    COUNT(unit, TREELET_ENTRIES_STORED) += depth - written;
    COUNT(unit, MAX_RECORD_DEPTH) = MAX(COUNT(unit, MAX_RECORD_DEPTH), (ulong)depth);
    record_transfer(machine, slot, written, depth, 1, now);
    const uint top = record_stack(machine, slot)[depth - 1u].ref;
    treelet_queue_push(machine, unit, state,
                       REF_KIND(top) == REF_INNER ? treelet_of(machine, state, REF_INDEX(top)) : thread->treelet, slot, now);
}

#if !CROSSING_DEFER
#define LANE_SPACE 0xFFFFFFFFu  /* `next` is in the space each lane is in */

/* Lane k's next node `next` (interval near..far, space `space`) lies in another treelet: the
 * ray stops and is stored with its stack: the entries still in its record, its entries on the
 * thread's `sp` stack entries, then `next`. 1 if its record has no room. The caller has made
 * sure that the pool has a free record. */
ALWAYS_INLINE int store_stopped_lane(const Machine *machine, const Unit *unit, __local EngineState *state,
                                     __global EngineThread *thread, int tid, uint k, uint sp, uint next,
                                     float near, float far, uint space, ulong now)
{
    uint slot = thread->slot[k];
    if (slot == NO_SLOT) { slot = pool_alloc(machine, state); machine->pool[slot].sp = 0u; }
    __global TreeletEntry *out = record_stack(machine, slot);
    const uint kept = machine->pool[slot].sp;
    uint depth = kept;
    const float best = thread->best_t[k];
    __global const StackEntry *stack = thread_stack(unit, tid);
    for (uint j = 0; j <= sp; ++j) {
        const TreeletEntry e = j < sp
            ? (TreeletEntry){stack[j].ref, stack[j].near[k], far_to_hit(stack[j].far[k], best), thread->inst[k]}
            : (TreeletEntry){next, near, far_to_hit(far, best), space};
        if (!(e.near <= e.far)) continue;  /* a pop would skip it */
        if (depth == RECORD_STACK) return 1;
        out[depth++] = e;
    }
    thread->slot[k] = NO_SLOT;  /* the record is the queue's now */
    store_record(machine, unit, state, thread, k, slot, kept, depth, now);
    lane_leave(unit, thread, tid, k, sp);
    return 0;
}

/* The lanes active in near..far at `next`, a node of another treelet (in space `next_space`),
 * stop there (their interval empties). 1 if a record has no room. */
ALWAYS_INLINE int stop_lanes(const Machine *machine, const Unit *unit, __local EngineState *state,
                             __global EngineThread *thread, int tid, uint sp, uint next,
                             float near[4], float far[4], uint next_space, ulong now)
{
    for (uint k = 0; k < 4; ++k) {
        if (!(near[k] <= far[k]) || thread->lane_state[k] != LANE_ACTIVE) continue;
        const uint space = next_space == LANE_SPACE ? thread->inst[k] : next_space;
        if (store_stopped_lane(machine, unit, state, thread, tid, k, sp, next, near[k], far[k], space, now)) return 1;
        near[k] = 1.0f;
        far[k] = 0.0f;
    }
    return 0;
}

/* A finished thread's lane k that did not stop: its stack may go on below its run, in its
 * record. Reading down from the entry read at the load, it finds the next entry the ray still
 * needs; the ray is then stored for its treelet (header only), else it is finished. */
ALWAYS_INLINE int lane_goes_on(const Machine *machine, const Unit *unit, __local EngineState *state,
                               __global EngineThread *thread, uint k, ulong now)
{
    const uint slot = thread->slot[k];
    if (slot == NO_SLOT) return 0;
    __global const TreeletEntry *e = record_stack(machine, slot);
    const uint sp = machine->pool[slot].sp;
    uint depth = sp;
    while (depth > 0u && !(e[depth - 1u].near <= far_to_hit(e[depth - 1u].far, thread->best_t[k]))) --depth;
    const uint examined = sp - depth + (depth > 0u);
    if (examined > 1u) {
        COUNT(unit, TREELET_ENTRIES_LOADED) += examined - 1u;
        record_transfer(machine, slot, sp - examined, sp - 1u, 0, now);
    }
    if (depth == 0u) return 0;
    thread->slot[k] = NO_SLOT;
    store_record(machine, unit, state, thread, k, slot, depth, depth, now);
    return 1;
}
#else
/* Defer crossing: lane k keeps the subtree `ref` (interval near..far, in space `space`) on its
 * own stack; 1 on overflow. */
ALWAYS_INLINE int defer_to_lane(const Unit *unit, __global EngineThread *thread, int tid, uint k, uint ref,
                                float near, float far, uint space)
{
    if (thread->lane_sp[k] >= RAY_STACK) return 1;
    unit->lane_stacks[(tid * 4 + k) * RAY_STACK + thread->lane_sp[k]++] = (TreeletEntry){ref, near, far, space};
    COUNT(unit, MAX_RECORD_DEPTH) = MAX(COUNT(unit, MAX_RECORD_DEPTH), (ulong)thread->lane_sp[k]);
    return 0;
}

/* Every ray active in near..far keeps `ref`, in space space[k]; 1 on overflow. */
ALWAYS_INLINE int defer(const Unit *unit, __global EngineThread *thread, int tid, uint ref,
                        const float near[4], const float far[4], const uint space[4])
{
    for (uint k = 0; k < 4; ++k)
        if (near[k] <= far[k] && defer_to_lane(unit, thread, tid, k, ref, near[k], far[k], space[k])) return 1;
    return 0;
}

/* A finished thread's lane k: if its own stack still holds a subtree it needs, the ray is
 * stored with that whole stack in the queue of the subtree's treelet. */
ALWAYS_INLINE int lane_goes_on(const Machine *machine, const Unit *unit, __local EngineState *state,
                               __global EngineThread *thread, int tid, uint k, ulong now)
{
    __global const TreeletEntry *own = unit->lane_stacks + (tid * 4 + k) * RAY_STACK;
    uint sp = thread->lane_sp[k];
    while (sp > 0u && !(own[sp - 1u].near <= far_to_hit(own[sp - 1u].far, thread->best_t[k]))) --sp;
    if (sp == 0u) return 0;
    const uint slot = pool_alloc(machine, state);
    __global TreeletEntry *out = record_stack(machine, slot);
    for (uint j = 0; j < sp; ++j) out[j] = own[j];
    store_record(machine, unit, state, thread, k, slot, 0u, sp, now);
    return 1;
}
#endif
#endif

#endif
