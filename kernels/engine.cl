/* The ray traversal engine, cycle by cycle (SPEC §1): THREADS threads of 4 rays, a traversal
 * unit (one thread issued per cycle, TRAV_LAT cycles), a geometry unit (a thread every
 * GEOM_CYCLES cycles, GEOM_LAT cycles), per-thread stacks, L1 node and vertex caches, an
 * optional shared L2, main memory, and an IO unit between the ray queue and idle threads.
 *
 * One work-item runs the whole machine: the engine is one sequential state machine, and its
 * state (threads, stacks, caches, queue registers, counters) lives in global buffers, so a launch
 * simply resumes where the last one stopped. Time advances from event to event: in the cycles
 * skipped nothing can issue, and they are classified (idle by cause) in one step.
 *
 * The traversal step, stack pop and triangle test are the functions of trav.h, the structure's
 * header and triangle.h: the very code of the functional kernels, with PACKET = 4.
 *
 * Build-time parameters (-D, from rtecl.engine.config): ACCEL, THREADS, STACK_ENTRIES,
 * STACK_CAP (entries per thread in the stack buffer), STACK_SPILL, TRAV_LAT, GEOM_LAT,
 * GEOM_CYCLES, GEOM_CYCLES_PER_RAY, GEOM_SKIP_MASKED, IO_LAT, MEM_LAT, L1N_SETS/WAYS/SHIFT, L1V_SETS/WAYS/SHIFT, L2, L2_SETS/WAYS/SHIFT,
 * L2_LAT, TRACE, and the counter indices C_* of rtecl.engine.counters. */
#define PACKET 4
#define STACK_SPACE __global
#include "engine_layouts.h"
#if ACCEL == 1
#include "bkd.h"
typedef BkdNode Node;
#elif ACCEL == 2
#include "nbvh.h"
typedef NbvhNode Node;
#elif ACCEL == 3
#include "cbvh.h"
typedef CbvhNode Node;
#else
#error "ACCEL must be 1, 2 or 3"
#endif

#define NEVER ((ulong)-1)
#define OUT_HIT 0
#define OUT_MERGED 1
#define OUT_MISS 2

typedef struct {
    __global const uchar *image;
    __global CacheWay *l1n, *l1v, *l2;
    __global ulong *cnt;
    __global uint2 *trace;
    __global uint *trace_count;
    uint trace_cap;
} Machine;

inline void record(const Machine *m, uint cache, uint addr)
{
#if TRACE
    uint k = *m->trace_count;
    if (k < m->trace_cap) { m->trace[k] = (uint2)(cache, addr); *m->trace_count = k + 1; }
#endif
}

/* LRU lookup of line number `line`; a miss allocates the least recently used way at once, so
 * that later requests for the line see it in flight (ready > now) and merge with it. */
inline __global CacheWay *cache_find(__global CacheWay *c, uint sets, uint ways, uint line,
                                     ulong stamp, ulong now, int *outcome)
{
    __global CacheWay *set = c + (line & (sets - 1u)) * ways;
    __global CacheWay *victim = set;
    for (uint w = 0; w < ways; ++w) {
        if (set[w].tag == line) {
            set[w].stamp = stamp;
            *outcome = set[w].ready <= now ? OUT_HIT : OUT_MERGED;
            return set + w;
        }
        if (set[w].stamp < victim->stamp) victim = set + w;
    }
    victim->tag = line;
    victim->stamp = stamp;
    *outcome = OUT_MISS;
    return victim;
}

/* One request of an L1 (0: node, 1: vertex) for the line holding byte `addr`; returns the
 * cycle the line is there (now on a hit). Counters C_L1_*_ACCESS, _HIT, _MERGED, _MISS are
 * consecutive, as are the L2 ones. */
inline ulong mem_request(const Machine *m, int vertex, uint addr, ulong now)
{
    __global ulong *cnt = m->cnt;
    const uint base = vertex ? C_L1_VERTEX_ACCESS : C_L1_NODE_ACCESS;
    const ulong stamp = ++cnt[base];
    record(m, (uint)vertex, addr);
    int out;
    __global CacheWay *w = vertex
        ? cache_find(m->l1v, L1V_SETS, L1V_WAYS, addr >> L1V_SHIFT, stamp, now, &out)
        : cache_find(m->l1n, L1N_SETS, L1N_WAYS, addr >> L1N_SHIFT, stamp, now, &out);
    if (out == OUT_HIT) { cnt[base + 1]++; return now; }
    if (out == OUT_MERGED) { cnt[base + 2]++; return w->ready; }
    cnt[base + 3]++;
    ulong ready;
#if L2
    const uint b2 = vertex ? C_L2_VERTEX_ACCESS : C_L2_NODE_ACCESS;
    cnt[b2]++;
    record(m, 2u, addr);
    int o2;
    __global CacheWay *w2 = cache_find(m->l2, L2_SETS, L2_WAYS, addr >> L2_SHIFT,
                                       cnt[C_L2_NODE_ACCESS] + cnt[C_L2_VERTEX_ACCESS], now, &o2);
    if (o2 == OUT_HIT) {
        cnt[b2 + 1]++;
        ready = now + L2_LAT;
    } else if (o2 == OUT_MERGED) {
        cnt[b2 + 2]++;
        ready = max(w2->ready, now + L2_LAT);
    } else {
        cnt[b2 + 3]++;
        ready = now + L2_LAT + MEM_LAT;
        w2->ready = ready;
        cnt[C_MEM_LINES]++;
        cnt[C_MEM_LINE_BYTES] += 1u << L2_SHIFT;
    }
#else
    ready = now + MEM_LAT;
    cnt[C_MEM_LINES]++;
    cnt[C_MEM_LINE_BYTES] += 1u << (vertex ? L1V_SHIFT : L1N_SHIFT);
#endif
    w->ready = ready;
    return ready;
}

/* Fetch a node through the L1 node cache: every line it spans; returns when all are there. */
inline ulong fetch_node(const Machine *m, uint ref, ulong now)
{
    const uint addr = image_header(m->image)->node_offset + REF_INDEX(ref) * (uint)sizeof(Node);
    ulong ready = now;
    for (uint line = addr >> L1N_SHIFT; line <= (addr + (uint)sizeof(Node) - 1u) >> L1N_SHIFT; ++line)
        ready = max(ready, mem_request(m, 0, line << L1N_SHIFT, now));
    m->cnt[C_NODE_FETCHES]++;
    m->cnt[C_L1_NODE_BYTES] += sizeof(Node);
    return ready;
}

/* Fetch a triangle's three 16 B vertices through the L1 vertex cache (SPEC §1.3). */
inline ulong fetch_triangle(const Machine *m, uint index, ulong now)
{
    const uint addr = image_header(m->image)->tri_offset + index * (uint)sizeof(Triangle);
    ulong ready = now;
    for (uint k = 0; k < 3; ++k) ready = max(ready, mem_request(m, 1, addr + 16u * k, now));
    m->cnt[C_L1_VERTEX_BYTES] += sizeof(Triangle);
    return ready;
}

/* Returns 0, or 1 when a push overflowed the stack (the launch stops with the error). */
inline int trav_pass(const Machine *m, __global EngineThread *th, __global StackEntry *stack,
                     ulong now)
{
    __global ulong *cnt = m->cnt;
    cnt[C_TC_TRAV_WAIT] += now - th->ready;
    cnt[C_TRAV_PASSES]++;
    RayPre p[4];
    float near[4], far[4], best_t[4];
    for (int i = 0; i < 4; ++i) {
        p[i] = th->pre[i]; near[i] = th->near[i]; far[i] = th->far[i]; best_t[i] = th->best_t[i];
    }
    uint ref = th->ref;
    int sp = (int)th->sp;
    int overflow = 0;
    if (!(th->flags & TF_FETCHED)) {
        if (th->flags & TF_POP) {
            const int sp0 = sp;
            const int more = stack_pop(stack, &sp, best_t, &ref, near, far);
            cnt[C_STACK_SPILL_BYTES] += (ulong)max(0, sp0 - max(sp, STACK_ENTRIES)) * sizeof(StackEntry);
            th->flags &= ~TF_POP;
            if (!more) {  /* empty stack: the rays are finished, the IO unit writes them now */
                th->sp = 0;
                th->unit = THREAD_DONE;
                th->ready = now;
                return 0;
            }
        }
        if (REF_KIND(ref) != REF_INNER) {  /* a popped leaf goes straight on to geometry */
            th->unit = THREAD_GEOM;
            th->ready = now + TRAV_LAT;
            cnt[C_TC_TRAV_PIPE] += TRAV_LAT;
        } else {
            const ulong r = fetch_node(m, ref, now);
            if (r > now) {  /* a miss: leave the pipeline, come back when the lines are in */
                th->flags |= TF_FETCHED | TF_MEMWAIT;
                th->ready = r;
                cnt[C_TC_TRAV_MEM] += r - now;
            }
        }
        if (REF_KIND(ref) != REF_INNER || (th->flags & TF_MEMWAIT)) {
            th->ref = ref;
            th->sp = (uint)sp;
            for (int i = 0; i < 4; ++i) { th->near[i] = near[i]; th->far[i] = far[i]; }
            return 0;
        }
    }
    th->flags &= ~(TF_FETCHED | TF_MEMWAIT);
    StackEntry pushed;
    const int action = accel_step(m->image, p, &ref, near, far, &pushed);
    if (action == STEP_PUSH) {
        if (sp >= STACK_CAP || (!STACK_SPILL && sp >= STACK_ENTRIES)) {
            overflow = 1;
        } else {
            if (sp >= STACK_ENTRIES) cnt[C_STACK_SPILL_BYTES] += sizeof(StackEntry);
            stack[sp++] = pushed;
            cnt[C_MAX_STACK_DEPTH] = max(cnt[C_MAX_STACK_DEPTH], (ulong)sp);
        }
    }
    if (action == STEP_POP) th->flags |= TF_POP;
    th->unit = (action != STEP_POP && REF_KIND(ref) != REF_INNER) ? THREAD_GEOM : THREAD_TRAV;
    th->ready = now + TRAV_LAT;
    cnt[C_TC_TRAV_PIPE] += TRAV_LAT;
    th->ref = ref;
    th->sp = (uint)sp;
    for (int i = 0; i < 4; ++i) { th->near[i] = near[i]; th->far[i] = far[i]; }
    return overflow;
}

/* One triangle of the thread's leaf for all 4 rays. Returns the cycles the unit is occupied:
 * GEOM_CYCLES (or 2 per active ray with GEOM_SKIP_MASKED), 1 after a miss (the issue cycle). */
inline uint geom_pass(const Machine *m, __global EngineThread *th, ulong now)
{
    __global ulong *cnt = m->cnt;
    cnt[C_TC_GEOM_WAIT] += now - th->ready;
    uint first, count;
    accel_leaf(th->ref, &first, &count);
    const uint index = first + th->leaf_k;
    if (!(th->flags & TF_FETCHED)) {
        const ulong r = fetch_triangle(m, index, now);
        if (r > now) {
            th->flags |= TF_FETCHED | TF_MEMWAIT;
            th->ready = r;
            cnt[C_TC_GEOM_MEM] += r - now;
            cnt[C_GEOM_IDLE_MEM]++;
            return 1u;
        }
    }
    th->flags &= ~(TF_FETCHED | TF_MEMWAIT);
    cnt[C_GEOM_PASSES]++;
    uint busy = GEOM_CYCLES;
#if GEOM_SKIP_MASKED
    busy = 0u;
    for (int i = 0; i < 4; ++i) busy += th->near[i] <= th->far[i] ? GEOM_CYCLES_PER_RAY : 0u;
    busy = max(busy, 1u);
#endif
    cnt[C_GEOM_BUSY_CYCLES] += busy;
    __global const Triangle *tri = image_triangles(m->image) + index;
    for (int i = 0; i < 4; ++i) {
        if (!(th->near[i] <= th->far[i])) continue;
        RayPre p = th->pre[i];
        float t, u, v;
        cnt[C_TRIANGLE_TESTS]++;
        if (triangle_intersect(&p, tri, th->tmin[i], fmin(th->tmax[i], th->best_t[i]), &t, &u, &v) &&
            hit_better(t, tri->prim, th->best_t[i], th->hit[i].prim)) {
            th->hit[i] = (Hit){t, tri->prim, u, v};
            th->best_t[i] = t;
            th->far[i] = far_to_hit(th->far[i], t);
        }
    }
    th->ready = now + GEOM_LAT;
    cnt[C_TC_GEOM_PIPE] += GEOM_LAT;
    if (++th->leaf_k < count) return busy;  /* the leaf's next triangle */
    th->leaf_k = 0;
    int all_done = 1;
    for (int i = 0; i < 4; ++i) {
        /* An occlusion ray is done at its first hit. */
        if ((th->rflags[i] & QUEUE_RAY_ANY_HIT) && th->hit[i].prim >= 0)
            th->best_t[i] = th->far[i] = -INFINITY;
        all_done &= (uint)i >= th->nrays || ((th->rflags[i] & QUEUE_RAY_ANY_HIT) && th->hit[i].prim >= 0);
    }
    if (all_done) {
        th->unit = THREAD_DONE;
    } else {
        th->unit = THREAD_TRAV;
        th->flags |= TF_POP;
    }
    return busy;
}

/* The IO unit loads up to 4 rays from the head of the queue into an idle thread. */
inline void load_thread(const Machine *m, __global EngineThread *th, __global const QueueRay *queue,
                        EngineState *S, ulong now)
{
    __global ulong *cnt = m->cnt;
    cnt[C_TC_IDLE] += now - th->since;
    const uint n = min(4u, S->q_tail - S->q_head);
    RayPre p[4];
    float near[4], far[4];
    for (uint i = 0; i < 4; ++i) {
        const int real = i < n;
        const QueueRay q = queue[(S->q_head + (real ? i : 0u)) % S->q_cap];
        p[i] = ray_prepare(q.ray);
        th->id[i] = real ? q.id : 0u;
        th->rflags[i] = real ? q.flags : 0u;
        th->tmin[i] = q.ray.tmin;
        th->tmax[i] = q.ray.tmax;
        near[i] = real ? q.ray.tmin : 1.0f;  /* unused lanes ride along with near > far */
        far[i] = real ? q.ray.tmax : 0.0f;
        th->best_t[i] = INFINITY;
        th->hit[i] = (Hit){INFINITY, -1, 0.0f, 0.0f};
    }
    S->q_head += n;
    cnt[C_RAYS_LOADED] += n;
    cnt[C_THREADS_LOADED]++;
    cnt[C_RAY_BYTES_READ] += n * sizeof(QueueRay);
    const uint ref = accel_root(m->image, p, near, far);
    for (int i = 0; i < 4; ++i) { th->pre[i] = p[i]; th->near[i] = near[i]; th->far[i] = far[i]; }
    th->ref = ref;
    th->sp = 0u;
    th->leaf_k = 0u;
    th->flags = 0u;
    th->nrays = n;
    th->ready = now + IO_LAT;
    th->unit = !packet_active(near, far) ? THREAD_DONE
             : REF_KIND(ref) == REF_INNER ? THREAD_TRAV : THREAD_GEOM;
}

#define TMASK ((1ul << TBITS) - 1ul)

inline void heap_push(ulong *h, int *n, ulong key)
{
    int i = (*n)++;
    while (i > 0) {
        const int parent = (i - 1) >> 1;
        if (h[parent] <= key) break;
        h[i] = h[parent];
        i = parent;
    }
    h[i] = key;
}

inline ulong heap_pop(ulong *h, int *n)
{
    const ulong top = h[0], last = h[--*n];
    int i = 0;
    for (;;) {
        int c = 2 * i + 1;
        if (c >= *n) break;
        if (c + 1 < *n && h[c + 1] < h[c]) ++c;
        if (h[c] >= last) break;
        h[i] = h[c];
        i = c;
    }
    h[i] = last;
    return top;
}

/* Put thread i in the scheduler heap of the unit it now waits for. */
inline void requeue(__global const EngineThread *th, int i, ulong *h_trav, int *n_trav,
                    ulong *h_geom, int *n_geom, ulong *h_done, int *n_done, ulong *h_idle, int *n_idle)
{
    const ulong key = (th->ready << TBITS) | (ulong)i;
    if (th->unit == THREAD_TRAV) heap_push(h_trav, n_trav, key);
    else if (th->unit == THREAD_GEOM) heap_push(h_geom, n_geom, key);
    else if (th->unit == THREAD_DONE) heap_push(h_done, n_done, key);
    else heap_push(h_idle, n_idle, (ulong)i);
}

__kernel void engine_run(__global const uchar *image, __global const QueueRay *queue,
                         __global Result *results, __global EngineThread *threads,
                         __global StackEntry *stacks, __global CacheWay *l1n,
                         __global CacheWay *l1v, __global CacheWay *l2,
                         __global EngineState *state, __global ulong *cnt,
                         __global uint2 *trace, __global uint *trace_count, const uint trace_cap,
                         const ulong max_cycle)
{
    const Machine m = {image, l1n, l1v, l2, cnt, trace, trace_count, trace_cap};
    EngineState S = *state;
    ulong now = S.now;
    uint stop;
    /* The scheduler's view: a min-heap per unit of keys ready << TBITS | thread, so that each
     * unit takes the thread that has waited longest (ties to the lowest index), and a heap of
     * idle threads. Rebuilt from the thread records at each launch; the records are the state. */
    ulong h_trav[THREADS], h_geom[THREADS], h_done[THREADS], h_idle[THREADS];
    int n_trav = 0, n_geom = 0, n_done = 0, n_idle = 0;
    uint n_mem = 0;  /* threads with a cache fill outstanding */
    for (int i = 0; i < THREADS; ++i) {
        requeue(threads + i, i, h_trav, &n_trav, h_geom, &n_geom, h_done, &n_done, h_idle, &n_idle);
        n_mem += (threads[i].flags & TF_MEMWAIT) != 0;
    }
#define REQUEUE(i) requeue(threads + (i), (i), h_trav, &n_trav, h_geom, &n_geom, h_done, &n_done, h_idle, &n_idle)
    for (;;) {
        const ulong t_trav = n_trav ? h_trav[0] >> TBITS : NEVER;
        const ulong t_geom = n_geom ? h_geom[0] >> TBITS : NEVER;
        const ulong t_done = n_done ? h_done[0] >> TBITS : NEVER;
        const int queue_empty = S.q_head == S.q_tail;
        /* A thread idles for want of rays: let the host refill the ring, or shade the results
         * waiting, so that new rays reach the engine within a cycle, not a launch. */
        if (n_idle && queue_empty && (S.more_pending || S.res_count)) { stop = ENGINE_STOP_REFILL; break; }
        const ulong tt = t_trav == NEVER ? NEVER : max(t_trav, S.trav_free);
        const ulong tg = t_geom == NEVER ? NEVER : max(t_geom, S.geom_free);
        const ulong tf = (n_idle && !queue_empty) ? max(now, S.io_free) : NEVER;
        const ulong next = min(min(tt, tg), min(t_done, tf));
        if (next == NEVER) { stop = ENGINE_STOP_IDLE; break; }
        const ulong until = min(next, max_cycle);
        /* Cycles [now, until) in which a unit issues nothing, by cause: some thread waiting for
         * a cache fill first, else idle threads that find no ray, else other (pipeline latency). */
        const int cause = n_mem ? 0 : (n_idle && queue_empty) ? 1 : 2;
        const ulong trav_idle = until > max(now, S.trav_free) ? until - max(now, S.trav_free) : 0;
        const ulong geom_idle = until > max(now, S.geom_free) ? until - max(now, S.geom_free) : 0;
        cnt[C_TRAV_IDLE_MEM + cause] += trav_idle;
        cnt[C_GEOM_IDLE_MEM + cause] += geom_idle;
        S.trav_free = max(S.trav_free, until);
        S.geom_free = max(S.geom_free, until);
        now = until;
        if (next >= max_cycle) { stop = ENGINE_STOP_LAUNCH; break; }

        int full = 0;
        while (n_done && (h_done[0] >> TBITS) <= now) {
            const int i = (int)(h_done[0] & TMASK);
            __global EngineThread *th = threads + i;
            if (S.res_count + th->nrays > S.res_cap) { full = 1; break; }
            heap_pop(h_done, &n_done);
            for (uint k = 0; k < th->nrays; ++k)
                results[S.res_count++] = (Result){th->hit[k], th->id[k], 0u, now};
            cnt[C_RAYS_FINISHED] += th->nrays;
            cnt[C_RESULT_BYTES_WRITTEN] += th->nrays * sizeof(Result);
            th->unit = THREAD_IDLE;
            th->since = now;
            REQUEUE(i);
        }
        if (full) { stop = ENGINE_STOP_RESULTS; break; }
        if (n_idle && S.q_head != S.q_tail && S.io_free <= now) {
            const int i = (int)heap_pop(h_idle, &n_idle);
            load_thread(&m, threads + i, queue, &S, now);
            REQUEUE(i);
            S.io_free = now + 1;
        }
        if (tt <= now) {
            const int i = (int)(heap_pop(h_trav, &n_trav) & TMASK);
            const uint was = threads[i].flags & TF_MEMWAIT;
            const int overflow = trav_pass(&m, threads + i, stacks + i * STACK_CAP, now);
            S.trav_free = now + 1;
            if (overflow) {
                S.error_ray = threads[i].id[0];
                stop = ENGINE_STOP_OVERFLOW;
                break;
            }
            n_mem += (threads[i].flags & TF_MEMWAIT) ? !was : -(int)(was != 0);
            REQUEUE(i);
        }
        if (tg <= now) {
            const int i = (int)(heap_pop(h_geom, &n_geom) & TMASK);
            const uint was = threads[i].flags & TF_MEMWAIT;
            S.geom_free = now + geom_pass(&m, threads + i, now);
            n_mem += (threads[i].flags & TF_MEMWAIT) ? !was : -(int)(was != 0);
            REQUEUE(i);
        }
    }
#undef REQUEUE
    S.now = now;
    S.stop = stop;
    *state = S;
}
