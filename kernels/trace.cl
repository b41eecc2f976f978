/* Functional traversal: one work-item per packet of PACKET consecutive rays (default 1), closest
 * hit or any hit, on the structure chosen at build time with -DACCEL (accel.h) and the vertex
 * layout with -DVERTEX_LAYOUT (vertices.h). A packet shares one walk of the tree, as a thread of
 * the engine does; each ray keeps its own interval and hit, so results do not depend on the
 * packet size. */
#include "trav.h"
#include "accel.h"
#include "vertices.h"

/* status[packet]: 0 done, 1 the traversal stack overflowed (the packet's results are not valid). */
__kernel void trace(__global const uchar *image, __global const Ray *rays,
                    __global Hit *hits, __global TraversalCounts *counts,
                    __global uint *status, const uint n, const int any_hit)
{
    const uint base = get_global_id(0) * PACKET;
    if (base >= n) return;
    RayPre p[PACKET];
    Hit best[PACKET];
    TraversalCounts c[PACKET];
    float best_t[PACKET], near[PACKET], far[PACKET], tmin[PACKET], tmax[PACKET];
    Ray world[PACKET];
    uint prim_base = 0u;  /* inside a bottom tree: the instance's first file index */
    for (int i = 0; i < PACKET; ++i) {
        const int real = base + i < n;
        const Ray r = rays[real ? base + i : base];
        world[i] = r;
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
    StackEntry stack[STACK_SIZE];
    int sp = 0;
    uint st = 0u;
    uint ref = accel_root(image, p, near, far);
    int live = packet_active(near, far);
    while (live) {
        int go = 0;  /* a child to go on with; else pop the stack */
        if (REF_KIND(ref) == REF_INNER) {
            StackEntry pushed[ACCEL_MAX_CHILDREN - 1];
            for (int i = 0; i < PACKET; ++i) c[i].nodes += near[i] <= far[i];
            const int n_children = accel_step(image, p, &ref, near, far, pushed);
            if (sp + MAX(n_children - 1, 0) > STACK_SIZE) { st = 1u; break; }
            for (int k = 0; k < n_children - 1; ++k) stack[sp++] = pushed[k];
            go = n_children > 0;
        } else if (REF_KIND(ref) == REF_INSTANCE) {
            /* Two-level: go on in the bottom tree with the rays in object space. */
            __global const Instance *inst = image_instance(image, REF_INDEX(ref));
            if (sp == STACK_SIZE) { st = 1u; break; }
            stack[sp++] = exit_entry();
            for (int i = 0; i < PACKET; ++i) p[i] = ray_prepare(instance_ray(inst, world[i]));
            prim_base = inst->prim_base;
            ref = inst->root;
            go = 1;
        } else if (REF_KIND(ref) == REF_EXIT) {
            for (int i = 0; i < PACKET; ++i) p[i] = ray_prepare(world[i]);
            prim_base = 0u;
        } else {
            uint first, count;
            accel_leaf(ref, &first, &count);
            for (uint k = 0; k < count; ++k) {
                float vert[3][3];
                const int prim = (int)prim_base + tri_load(image, first + k, vert);
                for (int i = 0; i < PACKET; ++i) {
                    if (!(near[i] <= far[i])) continue;
                    float t, u, v;
                    c[i].tris++;
                    if (triangle_test(&p[i], vert, tmin[i], MIN(tmax[i], best_t[i]), &t, &u, &v) &&
                        hit_better(t, prim, best_t[i], best[i].prim)) {
                        best[i] = (Hit){t, prim, u, v};
                        best_t[i] = t;
                        far[i] = far_to_hit(far[i], t);
                    }
                }
            }
            if (any_hit) {
                /* An occlusion ray is done at its first hit: it leaves the packet for good. */
                int all_done = 1;
                for (int i = 0; i < PACKET; ++i) {
                    if (best[i].prim >= 0) best_t[i] = far[i] = -INFINITY;
                    all_done &= best[i].prim >= 0 || base + i >= n;
                }
                if (all_done) break;
            }
        }
        if (!go) live = stack_pop(stack, &sp, best_t, &ref, near, far);
    }
    for (int i = 0; i < PACKET; ++i) {
        if (base + i >= n) break;
        hits[base + i] = best[i];
        counts[base + i] = c[i];
    }
    status[get_global_id(0)] = st;
}
