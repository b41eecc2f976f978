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
#include "engine_crossing.h"

/* Three 16 B requests through the L1 vertex cache (vertices or an instance's matrix rows); the
 * cycle all three are there. */
ALWAYS_INLINE ulong fetch_rows(const Machine *machine, const Unit *unit, const uint addr[3], ulong now)
{
    ulong ready = now;
    for (uint k = 0; k < 3; ++k) {
        const ulong r = l1_request(machine, unit, L1_VERTEX, addr[k], now);  /* MAX evaluates twice */
        ready = MAX(ready, r);
    }
    COUNT(unit, L1_VERTEX_BYTES) += 3u * (uint)sizeof(Vertex);  /* a vertex and a matrix row are 16 B alike */
    return ready;
}

/* A geometry issue whose rows are not all there: the thread leaves the unit until `ready`,
 * having used only the issue cycle. 0 if they are there. */
ALWAYS_INLINE int geom_miss(const Unit *unit, __global EngineThread *thread, ulong ready, ulong now)
{
    if (ready <= now) return 0;
    thread->flags |= TF_FETCHED | TF_MEMWAIT;
    thread->ready = ready;
    COUNT(unit, TC_GEOM_MEM) += ready - now;
    COUNT(unit, GEOM_IDLE_MEM)++;
    return 1;
}

ALWAYS_INLINE uint geom_done(const Unit *unit, __global EngineThread *thread, ulong now, uint busy)
{
    COUNT(unit, GEOM_PASSES)++;
    COUNT(unit, GEOM_BUSY_CYCLES) += busy;
    thread->ready = now + GEOM_LAT;
    COUNT(unit, TC_GEOM_PIPE) += GEOM_LAT;
    return busy;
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
    if (!(thread->flags & TF_FETCHED) && geom_miss(unit, thread, fetch_rows(machine, unit, rows, now), now)) return 1u;
    thread->flags &= ~(TF_FETCHED | TF_MEMWAIT);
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
    if (thread->sp >= STACK_ENTRIES) COUNT(unit, STACK_SPILL_BYTES) += sizeof(StackEntry);
    thread_stack(unit, tid)[thread->sp++] = exit_entry();
    for (int i = 0; i < 4; ++i) {
        thread->pre[i] = ray_prepare(instance_ray(inst, thread->ray[i]));
        thread->inst[i] = index + 1u;
    }
    thread->ref = inst->root;
    thread->state = REF_KIND(thread->ref) == REF_INNER ? THREAD_TRAV : THREAD_GEOM;
#endif
    COUNT(unit, INSTANCE_PASSES)++;
    return geom_done(unit, thread, now, GEOM_CYCLES);
}

/* One geometry pass of thread `tid`: one triangle of its leaf for all 4 rays, or an instance.
 * Returns the cycles the unit is occupied: GEOM_CYCLES (or 2 per active ray with
 * GEOM_SKIP_MASKED), 1 after a miss (the issue cycle); *status: a PASS_* code. */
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
    const uint index = first + thread->leaf_k;
    if (!(thread->flags & TF_FETCHED)) {
#if GEOM_INDEX_FETCH
        if (!(thread->flags & TF_INDEXED)) {
            const ulong r = l1_request(machine, unit, L1_VERTEX, geom_index_addr(machine->image, index), now);
            COUNT(unit, L1_VERTEX_BYTES) += sizeof(TriIndex);
            thread->flags |= TF_INDEXED;
            if (geom_miss(unit, thread, r, now)) {
                thread->flags &= ~TF_FETCHED;  /* the index record only: the vertices are still to fetch */
                return 1u;
            }
        }
#endif
        uint addr[3];
        geom_vertex_addrs(machine->image, index, addr);
        if (geom_miss(unit, thread, fetch_rows(machine, unit, addr, now), now)) return 1u;
    }
    thread->flags &= ~(TF_FETCHED | TF_MEMWAIT | TF_INDEXED);
    uint busy = GEOM_CYCLES;
#if GEOM_SKIP_MASKED
    busy = 0u;
    for (int i = 0; i < 4; ++i) busy += thread->near[i] <= thread->far[i] ? GEOM_CYCLES_PER_RAY : 0u;
    busy = MAX(busy, 1u);
#endif
    busy += GEOM_INDEX_FETCH * GEOM_INDEX_CYCLES;
    __global const float *vert[3];
    const int file_prim = tri_load(machine->image, index, vert);
    for (int i = 0; i < 4; ++i) {
        if (!(thread->near[i] <= thread->far[i])) continue;
        float t, u, v;
        COUNT(unit, TRIANGLE_TESTS)++;
        const uint base = thread->inst[i] ? image_instance(machine->image, thread->inst[i] - 1u)->prim_base : 0u;
        const int prim = (int)base + file_prim;
        if (triangle_test(thread->pre + i, vert[0], vert[1], vert[2], thread->tmin[i], MIN(thread->tmax[i], thread->best_t[i]), &t, &u, &v) &&
            hit_better(t, prim, thread->best_t[i], thread->hit[i].prim)) {
            thread->hit[i] = (Hit){t, prim, u, v};
            thread->best_t[i] = t;
            thread->far[i] = far_to_hit(thread->far[i], t);
        }
    }
    geom_done(unit, thread, now, busy);
    if (++thread->leaf_k < count) return busy;  /* the leaf's next triangle */
    thread->leaf_k = 0;
    int all_done = 1;
    for (int i = 0; i < 4; ++i) {
        /* An occlusion ray is done at its first hit. */
        const int done = (thread->rflags[i] & QUEUE_RAY_ANY_HIT) && thread->hit[i].prim >= 0;
        if (done) thread->best_t[i] = thread->far[i] = -INFINITY;
        all_done &= thread->lane_state[i] != LANE_ACTIVE || done;
    }
    thread->state = all_done ? THREAD_DONE : THREAD_TRAV;
    if (!all_done) thread->flags |= TF_POP;
    return busy;
}

#endif
