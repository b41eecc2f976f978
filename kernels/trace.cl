/* Functional traversal: one work-item per packet of PACKET consecutive rays (default 1), closest
 * hit or (-DANY_HIT=1) any hit, on the structure chosen at build time with -DACCEL (accel.h)
 * and the vertex layout with -DVERTEX_LAYOUT (vertices.h). A packet shares one walk of the
 * tree, as a thread of the engine does; each ray keeps its own interval and hit, so results do
 * not depend on the packet size. */
#ifndef ANY_HIT
#define ANY_HIT 0
#endif
#if ANY_HIT
/* An occlusion ray stops at any hit: wide nodes need not sort their children (wide.h). On
 * Conference AO rays slot order even visits fewer nodes, and the kernel runs 18% fewer
 * instructions (callgrind). */
#define WIDE_ORDERED 0
#endif
/* 0: the image has no instances (a flat image), so the two-level paths are left out. */
#ifndef INSTANCES
#define INSTANCES 1
#endif
#include "trav.h"
#include "accel.h"
#include "vertices.h"
/* Any hit on a wide structure: the stack holds frames of nodes (wide.h WideFrame), STACK_SIZE of
 * them, rather than entries of children. */
#define WIDE_FRAMES (ANY_HIT && ACCEL_MAX_CHILDREN > 2)

#ifndef VEC_TYPE_HINT
#define VEC_TYPE_HINT 0
#endif
#if VEC_TYPE_HINT
/* Intel's CPU compiler vectorizes a kernel across work-items unless told the kernel's own vector
 * type. Work-items of this kernel walk the tree each its own way, so lanes of one vector diverge
 * at every node and the whole vector runs every path: with the hint (it vectorizes within a
 * work-item only) bvh4 closest hits went from 1.96 to 10.3 Mrays/s on Conference, cbvh AO rays
 * from 3.5 to 9.0, every output bit-identical (rtecl.trace.Tracer says where it is set). */
#define TRACE_ATTRIBUTES __attribute__((vec_type_hint(float4)))
#else
#define TRACE_ATTRIBUTES
#endif

/* status[packet]: 0 done, 1 the traversal stack overflowed (the packet's results are not valid). */
__kernel TRACE_ATTRIBUTES void trace(__global const uchar *image, __global const Ray *rays,
                    __global Hit *hits, __global TraversalCounts *counts,
                    __global uint *status, const uint n)
{
    const uint base = get_global_id(0) * PACKET;
    if (base >= n) return;
    RayPre p[PACKET];
    Hit best[PACKET];
    TraversalCounts c[PACKET];
    float best_t[PACKET], near[PACKET], far[PACKET], tmin[PACKET], tmax[PACKET];
#if INSTANCES
    Ray world[PACKET];
#endif
    uint prim_base = 0u;  /* inside a bottom tree: the instance's first file index */
    for (int i = 0; i < PACKET; ++i) {
        const int real = base + i < n;
        const Ray r = rays[real ? base + i : base];
#if INSTANCES
        world[i] = r;
#endif
        p[i] = ray_prepare(r);
        best[i] = (Hit){INFINITY, -1, 0.0f, 0.0f};
        c[i] = (TraversalCounts){0u, 0u};
        best_t[i] = INFINITY;
        tmin[i] = r.tmin;
        tmax[i] = r.tmax;
        /* Lanes past the end of the rays ride along inactive (near > far). */
        near[i] = real ? r.tmin : 1.0f;
        far[i] = real ? r.tmax : 0.0f;
    }
#if WIDE_FRAMES
    WideFrame frames[STACK_SIZE + 1];  /* the last: the node in test when the stack is full */
#else
    StackEntry stack[STACK_SIZE];
#endif
    int sp = 0;
    uint st = 0u;
    uint ref = accel_root(image, p, near, far);
    int live = packet_active(near, far);
    while (live) {
        int go = 0;  /* a child to go on with; else pop the stack */
        if (REF_KIND(ref) == REF_INNER) {
            for (int i = 0; i < PACKET; ++i) c[i].nodes += near[i] <= far[i];
#if WIDE_FRAMES
            /* The node's frame is written on top of the stack and kept there if, its first
             * child taken, it has children left. */
            WideFrame *fr = &frames[sp];
            fr->todo = wide_node(image, p, ref, near, far, fr->n, fr->f);
            if (fr->todo) {
                fr->node = ref;
                frame_next(image, fr, best_t, &ref, near, far);
                if (fr->todo && ++sp > STACK_SIZE) { st = 1u; break; }
                go = 1;
            }
#else
            StackEntry pushed[ACCEL_MAX_CHILDREN - 1];
            const int n_children = accel_step(image, p, &ref, near, far, pushed);
            if (sp + MAX(n_children - 1, 0) > STACK_SIZE) { st = 1u; break; }
            /* Field by field: a whole-struct copy reads 8 B words that were just written as
             * 4 B floats, a store-forwarding stall (perf: the hottest loads of the loop). */
            for (int k = 0; k < n_children - 1; ++k, ++sp)
                load_entry(pushed[k].ref, pushed[k].near, pushed[k].far,
                           &stack[sp].ref, stack[sp].near, stack[sp].far);
            go = n_children > 0;
#endif
#if INSTANCES
        } else if (REF_KIND(ref) == REF_INSTANCE) {
            /* Two-level: go on in the bottom tree with the rays in object space. */
            __global const Instance *inst = image_instance(image, REF_INDEX(ref));
            if (sp == STACK_SIZE) { st = 1u; break; }
#if WIDE_FRAMES
            frame_exit(&frames[sp++]);
#else
            stack[sp++] = exit_entry();
#endif
            for (int i = 0; i < PACKET; ++i) p[i] = ray_prepare(instance_ray(inst, world[i]));
            prim_base = inst->prim_base;
            ref = inst->root;
            go = 1;
        } else if (REF_KIND(ref) == REF_EXIT) {
            for (int i = 0; i < PACKET; ++i) p[i] = ray_prepare(world[i]);
            prim_base = 0u;
#endif
        } else {
            uint first, count;
            accel_leaf(ref, &first, &count);
            int done = 0;  /* any hit: every real ray of the packet has hit */
            for (uint k = 0; k < count && !done; ++k) {
                __global const float *vert[3];
                const int prim = (int)prim_base + tri_load(image, first + k, vert);
                for (int i = 0; i < PACKET; ++i) {
                    if (!(near[i] <= far[i])) continue;
                    float t, u, v;
                    c[i].tris++;
                    if (triangle_test(&p[i], vert[0], vert[1], vert[2], tmin[i], MIN(tmax[i], best_t[i]),
                                      &t, &u, &v) &&
                        hit_better(t, prim, best_t[i], best[i].prim)) {
                        best[i] = (Hit){t, prim, u, v};
                        /* An occlusion ray is done at its first hit: its interval empties, so
                         * it leaves the packet for good and tests no further triangle. */
                        best_t[i] = ANY_HIT ? -INFINITY : t;
                        far[i] = far_to_hit(far[i], best_t[i]);
                    }
                }
                if (ANY_HIT) {
                    done = 1;
                    for (int i = 0; i < PACKET; ++i) done &= best[i].prim >= 0 || base + i >= n;
                }
            }
            if (done) break;
        }
#if WIDE_FRAMES
        if (!go) live = frame_pop(image, frames, &sp, best_t, &ref, near, far);
#else
        if (!go) live = stack_pop(stack, &sp, best_t, &ref, near, far);
#endif
    }
    for (int i = 0; i < PACKET; ++i) {
        if (base + i >= n) break;
        hits[base + i] = best[i];
        counts[base + i] = c[i];
    }
    status[get_global_id(0)] = st;
}
