/* 4-wide BVH traversal step (rtecl.layouts.BVH4_NODE): one float4 slab test per ray over the
 * four children's boxes (slab_clip's arithmetic, lane by lane), then the children entered,
 * nearest first (wide.h). */
#ifndef RTECL_BVH4_H
#define RTECL_BVH4_H
#define ACCEL_MAX_CHILDREN 4
#include "wide.h"

typedef Bvh4Node AccelNode;

ALWAYS_INLINE int accel_step(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET], uint *ref,
                      float near[PACKET], float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    __global const Bvh4Node *n = IMAGE_NODE(Bvh4Node, image, *ref);
    /* Rows are 16 B aligned (112 B nodes in a 64 B aligned section): plain vector loads, which
     * PoCL inlines (it calls vload4 out of line). */
    __global const float4 *lo = (__global const float4 *)n->lo, *hi = (__global const float4 *)n->hi;
    Lanes cn[PACKET], cf[PACKET];
    for (int i = 0; i < PACKET; ++i) {
        float4 tn = (float4)(near[i]), tf = (float4)(INFINITY);
#pragma unroll
        for (int a = 0; a < 3; ++a) {
            const float4 o = (float4)(p[i].org[a]), id = (float4)(p[i].invd[a]);
            const float4 t0 = SLAB_T(lo[a], o, id, (float4)(0.0f)), t1 = SLAB_T(hi[a], o, id, (float4)(0.0f));
            tn = MAX(tn, MIN(t0, t1));
            tf = MIN(tf, MAX(t0, t1));
        }
        cn[i].v = tn;
        cf[i].v = MIN((float4)(far[i]), grow_far4(tf));
    }
    union { uint4 v; uint s[4]; } refs;
    refs.v = *(__global const uint4 *)n->child;
    /* An empty slot (ref 0: the root is no child) is masked out: its box +inf..+inf would give
     * a ray of infinite length the interval [+inf, +inf]. */
    return wide_children(cn, cf, wide_entered(cn, cf, refs.v != 0u), refs.s, ref, near, far, pushed);
}

#endif
