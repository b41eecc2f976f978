/* A unit's geometry unit (SPEC §1.3): triangle tests and, in a two-level hierarchy, the
 * transformation of rays into a bottom tree's space. It fetches three vertices or three matrix
 * rows through the L1 vertex cache and waits for all three; a thread holds it GEOM_CYCLES
 * cycles (2 per ray, or per active ray with GEOM_SKIP_MASKED), latency GEOM_LAT. With vertex
 * layout INDEXED (kernels/vertices.h) a triangle's 16 B index record is fetched first through
 * the same cache, and the vertex fetches wait for it: a miss on it sends the thread away until
 * it arrives (the issue cycle used), and every indexed triangle holds the unit GEOM_INDEX_CYCLES
 * more cycles to issue the dependent fetch. */
#ifndef RTECL_ENGINE_GEOMETRY_H
#define RTECL_ENGINE_GEOMETRY_H
#include "engine_cache.h"
#include "engine_costs.h"
#include "engine_crossing.h"

/* The 16 B line requests of a geometry pass through the L1 vertex cache (vertices, index
 * records or an instance's matrix rows), from the pass's k-th request on: the cycle all are
 * there (at the earliest when the last is accepted). */
ALWAYS_INLINE ulong fetch_rows(const Machine *machine, const Unit *unit, __global const EngineThread *thread,
                               const uint *addr, uint n, ulong now, uint *k)
{
    const CostMark mark = cost_mark(unit);
    ulong ready = now;
    for (uint i = 0; i < n; ++i) {
        const ulong r = l1_request(machine, unit, L1_VERTEX, addr[i], now, (*k)++);  /* MAX evaluates twice */
        ready = MAX(ready, r);
    }
    COUNT(unit, L1_VERTEX_BYTES) += n * (uint)sizeof(Vertex);  /* a vertex, an index record and a matrix row are 16 B alike */
#if ATTRIBUTE
    float near[4], far[4];
    for (int i = 0; i < 4; ++i) { near[i] = thread->near[i]; far[i] = thread->far[i]; }
    share_fetch(machine, unit, thread, near, far, mark, COST_VERTEX_BYTES, n * (uint)sizeof(Vertex));
#endif
    return ready;
}

/* A geometry issue whose lines are not all there when its last request is accepted (its k
 * requests): the thread leaves the unit until `ready`, having held it for the issue. 0 if they
 * are there. */
ALWAYS_INLINE int geom_miss(const Unit *unit, __global EngineThread *thread, ulong ready, ulong now, uint k)
{
    if (ready <= port_cycle(now, k - 1u)) return 0;
    thread->flags |= TF_FETCHED | TF_MEMWAIT;
    thread->ready = ready;
    COUNT(unit, TC_GEOM_MEM) += ready - now;
    return 1;
}

/* A pass whose first test issues at `now` and last at `last` is done: the thread's results are
 * there a latency after the last. */
ALWAYS_INLINE void geom_done(const Unit *unit, __global EngineThread *thread, ulong now, ulong last, uint passes)
{
    COUNT(unit, GEOM_PASSES) += passes;
    thread->ready = last + GEOM_LAT;
    COUNT(unit, TC_GEOM_PIPE) += thread->ready - now;
}

/* Two-level: the matrix rows of the instance the thread's leaf places transform its rays into
 * object space, and the thread goes on in the bottom tree with an exit entry on its stack. With
 * treelets the bottom tree is always entered through its treelet's queue: the rays stop there
 * (or, defer crossing, keep its root on their own stacks), in the instance's space; the IO unit
 * transforms them again when it loads them. *status: a PASS_* code. */
ALWAYS_INLINE uint instance_pass(const Machine *machine, const Unit *unit, __local EngineState *state,
                                 __global EngineThread *thread, int tid, ulong now, uint *status)
{
    const uint index = REF_INDEX(thread->ref);
    const uint base = image_header(machine->image)->inst_offset + index * (uint)sizeof(Instance);
    const uint rows[3] = {base, base + 16u, base + 32u};
    uint k = 0u;
    ulong at = now;  /* when the pass's last request is accepted */
    if (!(thread->flags & TF_FETCHED)) {
        if (geom_miss(unit, thread, fetch_rows(machine, unit, thread, rows, 3u, now, &k), now, k)) return port_cycles(k);
        at = port_cycle(now, k - 1u);
    }
    thread->flags &= ~(TF_FETCHED | TF_MEMWAIT);
    ulong spilled = now;
    __global const Instance *inst = image_instance(machine->image, index);
#if TREELETS
    float near[4], far[4];
    for (int i = 0; i < 4; ++i) { near[i] = thread->near[i]; far[i] = thread->far[i]; }
#if CROSSING_DEFER
    uint space[4];
    for (int i = 0; i < 4; ++i) space[i] = index + 1u;
    if (defer(unit, thread, tid, inst->root, near, far, space)) { *status = PASS_RAY_STACK_OVERFLOW; return 1u; }
#else
    if (stop_lanes(machine, unit, state, thread, tid, thread->sp, inst->root, near, far, index + 1u, now)) {
        *status = PASS_RAY_STACK_OVERFLOW;
        return 1u;
    }
    for (int i = 0; i < 4; ++i) { thread->near[i] = near[i]; thread->far[i] = far[i]; }
#endif
    thread->flags |= TF_POP;
    thread->state = THREAD_TRAV;
#else
    if (thread->sp >= STACK_CAP || (!STACK_SPILL && thread->sp >= STACK_ENTRIES)) {  /* as a push */
        *status = PASS_STACK_OVERFLOW;
        return 1u;
    }
    if (thread->sp >= STACK_ENTRIES) spilled = spill_transfer(machine, unit, tid, thread->sp, thread->sp + 1u, 0, now);
    thread_stack(unit, tid)[thread->sp++] = exit_entry();
    for (int i = 0; i < 4; ++i) {
        thread->pre[i] = ray_prepare(instance_ray(inst, thread->ray[i]));
        thread->inst[i] = index + 1u;
    }
    thread->ref = inst->root;
    thread->state = FETCHED_REF(thread->ref) ? THREAD_TRAV : THREAD_GEOM;
#endif
    COUNT(unit, INSTANCE_PASSES)++;
    geom_done(unit, thread, now, at, 1u);
    thread->ready = MAX(thread->ready, spilled);
    return MAX(GEOM_CYCLES, k ? port_cycles(k) : 0u);
}

/* One geometry pass of thread `tid`: its leaf's k triangles for all 4 rays, or an instance.
 * The unit is pipelined: the k triangle tests issue back to back, each holding it GEOM_CYCLES
 * cycles (or 2 per active ray with GEOM_SKIP_MASKED, plus GEOM_INDEX_CYCLES when indexed), and
 * the thread's results are there a latency after the last. Every vertex of the leaf is asked
 * for at the pass's issue (the next triangles' fetches overlap the first's tests), and a test
 * issues only once all are there. Returns the cycles the unit is held: the tests, or after a
 * miss the issue of its requests; *status: a PASS_* code. */
ALWAYS_INLINE uint geom_pass(const Machine *machine, const Unit *unit, __local EngineState *state,
                             __global EngineThread *thread, int tid, ulong now, uint *status)
{
    *status = PASS_OK;
#if TREELETS && !CROSSING_DEFER
    if (REF_KIND(thread->ref) == REF_INSTANCE && state->pool_used + 4u > state->pool_cap) {
        *status = PASS_POOL_FULL;
        return 0u;
    }
#endif
    COUNT(unit, TC_GEOM_WAIT) += now - thread->ready;
    if (REF_KIND(thread->ref) == REF_INSTANCE) return instance_pass(machine, unit, state, thread, tid, now, status);
    uint first, count;
    accel_leaf(thread->ref, &first, &count);
    uint k = 0u;
    ulong at = now;  /* when the pass's last request is accepted */
    if (!(thread->flags & TF_FETCHED)) {
        uint addr[3 * MAX_LEAF_TRIANGLES];
#if GEOM_INDEX_FETCH
        if (!(thread->flags & TF_INDEXED)) {
            for (uint t = 0; t < count; ++t) addr[t] = geom_index_addr(machine->image, first + t);
            const ulong r = fetch_rows(machine, unit, thread, addr, count, now, &k);
            thread->flags |= TF_INDEXED;
            if (geom_miss(unit, thread, r, now, k)) {
                thread->flags &= ~TF_FETCHED;  /* the index records only: the vertices are still to fetch */
                return port_cycles(k);
            }
        }
#endif
        for (uint t = 0; t < count; ++t) geom_vertex_addrs(machine->image, first + t, addr + 3u * t);
        if (geom_miss(unit, thread, fetch_rows(machine, unit, thread, addr, 3u * count, now, &k), now, k)) return port_cycles(k);
        at = port_cycle(now, k - 1u);
    }
    thread->flags &= ~(TF_FETCHED | TF_MEMWAIT | TF_INDEXED);
    uint per = GEOM_CYCLES;
#if GEOM_SKIP_MASKED
    per = 0u;
    for (int i = 0; i < 4; ++i) per += thread->near[i] <= thread->far[i] ? GEOM_CYCLES_PER_RAY : 0u;
    per = MAX(per, 1u);
#endif
    per += GEOM_INDEX_FETCH * GEOM_INDEX_CYCLES;
    for (uint t = 0; t < count; ++t) {
        __global const float *vert[3];
        const int file_prim = tri_load(machine->image, first + t, vert);
        for (int i = 0; i < 4; ++i) {
            if (!(thread->near[i] <= thread->far[i])) continue;
            float th, u, v;
            COUNT(unit, TRIANGLE_TESTS)++;
            ray_cost(machine, thread->id[i], COST_TRIANGLE_TESTS, COST_SHARE);
            const uint base = thread->inst[i] ? image_instance(machine->image, thread->inst[i] - 1u)->prim_base : 0u;
            const int prim = (int)base + file_prim;
            if (triangle_test(thread->pre + i, vert[0], vert[1], vert[2], thread->tmin[i], MIN(thread->tmax[i], thread->best_t[i]), &th, &u, &v) &&
                hit_better(th, prim, thread->best_t[i], thread->hit[i].prim)) {
                thread->hit[i] = (Hit){th, prim, u, v};
                thread->best_t[i] = th;
                thread->far[i] = far_to_hit(thread->far[i], th);
            }
        }
    }
    geom_done(unit, thread, now, MAX(now + (ulong)(count - 1u) * per, at), count);
    int all_done = 1;
    for (int i = 0; i < 4; ++i) {
        /* An occlusion ray is done at its first hit. */
        const int done = (thread->rflags[i] & QUEUE_RAY_ANY_HIT) && thread->hit[i].prim >= 0;
        if (done) thread->best_t[i] = thread->far[i] = -INFINITY;
        all_done &= thread->lane_state[i] != LANE_ACTIVE || done;
    }
    thread->state = all_done ? THREAD_DONE : THREAD_TRAV;
    if (!all_done) thread->flags |= TF_POP;
    return MAX(count * per, k ? port_cycles(k) : 0u);
}

#endif
