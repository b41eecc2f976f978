/* A unit's traversal unit (SPEC §1.2): pipelined, TRAV_LAT cycles, one thread issued per cycle. A
 * pass pops the thread's stack when a pop is due, fetches the node through the L1 node cache
 * and runs the structure's traversal step (the functional kernels' accel_step); a node test holds
 * the issue slot NODE_CYCLES cycles (1, SPEC §1.2; more in the area-aware variant). */
#ifndef RTECL_ENGINE_TRAVERSAL_H
#define RTECL_ENGINE_TRAVERSAL_H
#include "engine_cache.h"
#include "engine_costs.h"
#include "engine_crossing.h"

/* Fetch a node (or, with LEAF_FETCH, a leaf record) through the L1 node cache, every line it
 * spans: the cycle all are there; *k: the line requests made. */
ALWAYS_INLINE ulong fetch_node(const Machine *machine, const Unit *unit, uint ref, ulong now, uint *k)
{
    const uint base = REF_KIND(ref) == REF_INNER ? image_header(machine->image)->node_offset : (uint)LEAF_BASE;
    const uint addr = base + REF_INDEX(ref) * (uint)sizeof(AccelNode);
    ulong ready = now;
    *k = 0u;
    for (uint line = addr >> L1N_SHIFT; line <= (addr + (uint)sizeof(AccelNode) - 1u) >> L1N_SHIFT; ++line) {
        const ulong r = l1_request(machine, unit, L1_NODE, line << L1N_SHIFT, now, (*k)++);  /* MAX evaluates twice */
        ready = MAX(ready, r);
    }
    COUNT(unit, NODE_FETCHES)++;
    COUNT(unit, L1_NODE_BYTES) += sizeof(AccelNode);
    return ready;
}

ALWAYS_INLINE void save_interval(__global EngineThread *thread, uint ref, int sp, const float near[4],
                                 const float far[4])
{
    thread->ref = ref;
    thread->sp = (uint)sp;
    for (int i = 0; i < 4; ++i) { thread->near[i] = near[i]; thread->far[i] = far[i]; }
}

/* One traversal pass of thread `tid` at `now`; *busy: the cycles it holds the issue slot.
 * Returns PASS_OK, or why the launch must stop (the thread is then as it was, except for an
 * overflow, which ends the simulation). A node fetched in the pass is tested once the L1 has
 * accepted its last line request (L1_PORTS a cycle), and the pass holds the issue slot until
 * then. Stack entries beyond STACK_ENTRIES live in main memory (STACK_SPILL): popping them
 * sends the thread away until they are read, pushing them holds its result until written. */
ALWAYS_INLINE uint trav_pass(const Machine *machine, const Unit *unit, __local EngineState *state,
                             __global EngineThread *thread, int tid, ulong now, uint *busy)
{
#if TREELETS && !CROSSING_DEFER
    if (state->pool_used + 4u > state->pool_cap) return PASS_POOL_FULL;  /* a pass stores at most 4 rays */
#endif
    __global StackEntry *stack = thread_stack(unit, tid);
    *busy = 1u;  /* a pop, a leaf handed on, or a miss takes the issue cycle only */
    COUNT(unit, TC_TRAV_WAIT) += now - thread->ready;
    COUNT(unit, TRAV_PASSES)++;
    float near[4], far[4], best_t[4];
    for (int i = 0; i < 4; ++i) { near[i] = thread->near[i]; far[i] = thread->far[i]; best_t[i] = thread->best_t[i]; }
    uint ref = thread->ref;
    int sp = (int)thread->sp;
    if (!(thread->flags & TF_FETCHED)) thread->flags &= ~TF_MEMWAIT;  /* back from reading spilled entries */
    ulong tested = now;  /* when the node test can start */
    uint lines = 0u;
    if (!(thread->flags & TF_FETCHED)) {
        if (thread->flags & TF_POP) {
            const int sp0 = sp;
            for (;;) {
                const int more = stack_pop(stack, &sp, best_t, &ref, near, far);
                if (!more) {  /* empty stack: the rays are finished, the IO unit writes them now */
                    thread->sp = 0;
                    thread->state = THREAD_DONE;
                    thread->ready = sp0 > STACK_ENTRIES ? spill_transfer(machine, unit, tid, STACK_ENTRIES, (uint)sp0, 1, now) : now;
                    return PASS_OK;
                }
#if TREELETS && !CROSSING_DEFER
                if (!outside_treelet(machine, thread->treelet, ref)) break;
                /* The popped node is in another treelet: its rays stop there. */
                if (stop_lanes(machine, unit, state, thread, tid, (uint)sp, ref, near, far, LANE_SPACE, now)) return PASS_RAY_STACK_OVERFLOW;
#else
                break;
#endif
            }
            thread->flags &= ~TF_POP;
            if (sp0 > MAX(sp, STACK_ENTRIES)) {  /* the popped entries were spilled: read them first */
                const ulong r = spill_transfer(machine, unit, tid, (uint)MAX(sp, STACK_ENTRIES), (uint)sp0, 1, now);
                thread->flags |= TF_MEMWAIT;
                thread->ready = r;
                COUNT(unit, TC_TRAV_MEM) += r - now;
                save_interval(thread, ref, sp, near, far);
                return PASS_OK;
            }
        }
        if (REF_KIND(ref) == REF_EXIT) {  /* out of a bottom tree: the rays in world space */
            for (int i = 0; i < 4; ++i) { thread->pre[i] = ray_prepare(thread->ray[i]); thread->inst[i] = 0u; }
            thread->flags |= TF_POP;
            thread->state = THREAD_TRAV;
        } else if (!FETCHED_REF(ref)) {  /* a leaf or an instance: on to geometry */
            thread->state = THREAD_GEOM;
        } else {
            const CostMark mark = cost_mark(unit);
            const ulong r = fetch_node(machine, unit, ref, now, &lines);
            share_fetch(machine, unit, thread, near, far, mark, COST_NODE_BYTES, (uint)sizeof(AccelNode));
            tested = port_cycle(now, lines - 1u);
            *busy = port_cycles(lines);
            if (r > tested) {  /* a miss: leave the pipeline, come back when the lines are in */
                thread->flags |= TF_FETCHED | TF_MEMWAIT;
                thread->ready = r;
                COUNT(unit, TC_TRAV_MEM) += r - now;
            }
        }
        if (!FETCHED_REF(ref) || (thread->flags & TF_MEMWAIT)) {
            if (!(thread->flags & TF_MEMWAIT)) {
                thread->ready = now + TRAV_LAT;
                COUNT(unit, TC_TRAV_PIPE) += TRAV_LAT;
            }
            save_interval(thread, ref, sp, near, far);
            return PASS_OK;
        }
    }
    thread->flags &= ~(TF_FETCHED | TF_MEMWAIT);
#if LEAF_FETCH
    if (REF_KIND(ref) == REF_TRIANGLE) {  /* the leaf's record is here: no node test, on to geometry */
        *busy = lines ? port_cycles(lines) : 1u;
        thread->state = THREAD_GEOM;
        thread->ready = tested + TRAV_LAT;
        COUNT(unit, TC_TRAV_PIPE) += thread->ready - now;
        save_interval(thread, ref, sp, near, far);
        return PASS_OK;
    }
#endif
    *busy = MAX(NODE_CYCLES, lines ? port_cycles(lines) : 0u);
    StackEntry pushed[ACCEL_MAX_CHILDREN - 1];
    const int n_children = accel_step(machine->image, thread->pre, &ref, near, far, pushed);
    int n_push = MAX(n_children - 1, 0), go = n_children > 0;
#if TREELETS && CROSSING_DEFER
    /* A child in another treelet is not entered: every ray it concerns keeps it on its own
     * stack and resumes it from that treelet's queue. Farther children are kept first (the
     * pushed ones come farthest first), so that nearer ones are resumed first. */
    const uint t = thread->treelet;
    uint space[4];
    for (int i = 0; i < 4; ++i) space[i] = thread->inst[i];
#if ACCEL == 2
    /* Node-BVH siblings stay together (a treelet is entered at a pair): one entry for the pair,
     * its first node; both children carry the parent's interval. */
    if (n_push && outside_treelet(machine, t, pushed[0].ref)) {
        if (defer(unit, thread, tid, MIN(ref, pushed[0].ref), near, far, space)) return PASS_RAY_STACK_OVERFLOW;
        n_push = go = 0;
    }
#endif
    int kept = 0;  /* the pushed children of this treelet, in order */
    for (int k = 0; k < n_push; ++k) {
        if (!outside_treelet(machine, t, pushed[k].ref)) {
            pushed[kept++] = pushed[k];
        } else if (defer(unit, thread, tid, pushed[k].ref, pushed[k].near, pushed[k].far, space)) {
            return PASS_RAY_STACK_OVERFLOW;
        }
    }
    n_push = kept;
    if (go && outside_treelet(machine, t, ref)) {
        if (defer(unit, thread, tid, ref, near, far, space)) return PASS_RAY_STACK_OVERFLOW;
        go = 0;
    }
#endif
    const int sp_pushed = sp;
    for (int k = 0; k < n_push; ++k) {
        if (sp >= STACK_CAP || (!STACK_SPILL && sp >= STACK_ENTRIES)) {
            save_interval(thread, ref, sp, near, far);
            return PASS_STACK_OVERFLOW;
        }
        stack[sp++] = pushed[k];
        COUNT(unit, MAX_STACK_DEPTH) = MAX(COUNT(unit, MAX_STACK_DEPTH), (ulong)sp);
    }
    const ulong spilled = sp > MAX(sp_pushed, STACK_ENTRIES)
        ? spill_transfer(machine, unit, tid, (uint)MAX(sp_pushed, STACK_ENTRIES), (uint)sp, 0, now) : now;
#if TREELETS && !CROSSING_DEFER
    if (go && outside_treelet(machine, thread->treelet, ref)) {  /* the next node is in another treelet */
        if (stop_lanes(machine, unit, state, thread, tid, (uint)sp, ref, near, far, LANE_SPACE, now)) return PASS_RAY_STACK_OVERFLOW;
        go = 0;
    }
#endif
    if (!go) thread->flags |= TF_POP;
    thread->state = (go && !FETCHED_REF(ref)) ? THREAD_GEOM : THREAD_TRAV;
    thread->ready = MAX(tested + TRAV_LAT, spilled);
    COUNT(unit, TC_TRAV_PIPE) += thread->ready - now;
    save_interval(thread, ref, sp, near, far);
    return PASS_OK;
}

#endif
