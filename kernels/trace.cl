/* Functional traversal: one work-item per ray, closest hit or any hit, on the structure chosen
 * at build time with -DACCEL=1 (B-KD), 2 (node BVH) or 3 (child BVH). */
#include "trav.h"
#if ACCEL == 1
#include "bkd.h"
#elif ACCEL == 2
#include "nbvh.h"
#elif ACCEL == 3
#include "cbvh.h"
#else
#error "ACCEL must be 1, 2 or 3"
#endif

/* status[i]: 0 done, 1 the traversal stack overflowed (the ray's result is not valid). */
__kernel void trace(__global const uchar *image, __global const Ray *rays,
                    __global Hit *hits, __global TraversalCounts *counts,
                    __global uint *status, const uint n, const int any_hit)
{
    const uint gid = get_global_id(0);
    if (gid >= n) return;
    const Ray r = rays[gid];
    RayPre p[1];
    p[0] = ray_prepare(r);
    __global const Triangle *tris = image_triangles(image);
    Hit best = {INFINITY, -1, 0.0f, 0.0f};
    float best_t[1] = {INFINITY};
    float near[1] = {r.tmin}, far[1] = {r.tmax};
    TraversalCounts c = {0u, 0u};
    StackEntry stack[STACK_SIZE];
    int sp = 0;
    uint st = 0u;
    uint ref = accel_root(image, p, near, far);
    int live = packet_active(near, far);
    while (live) {
        int action = STEP_POP;
        if (REF_KIND(ref) == REF_INNER) {
            StackEntry pushed;
            c.nodes++;
            action = accel_step(image, p, &ref, near, far, &pushed);
            if (action == STEP_PUSH) {
                if (sp == STACK_SIZE) { st = 1u; break; }
                stack[sp++] = pushed;
            }
        } else {
            uint first, count;
            accel_leaf(ref, &first, &count);
            for (uint k = 0; k < count; ++k) {
                __global const Triangle *tri = tris + first + k;
                float t, u, v;
                c.tris++;
                if (triangle_intersect(&p[0], tri, r.tmin, fmin(r.tmax, best.t), &t, &u, &v) &&
                    hit_better(t, tri->prim, best.t, best.prim)) {
                    best.t = t; best.prim = tri->prim; best.u = u; best.v = v;
                    best_t[0] = t;
                    far[0] = fmin(far[0], t);
                }
            }
            if (any_hit && best.prim >= 0) break;
        }
        if (action == STEP_POP) live = stack_pop(stack, &sp, best_t, &ref, near, far);
    }
    hits[gid] = best;
    counts[gid] = c;
    status[gid] = st;
}
