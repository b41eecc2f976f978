/* 4-wide BVH traversal step (rtecl.layouts.BVH4_NODE): one float4 slab test per ray over the
 * four children's boxes (slab_clip's arithmetic, lane by lane), then the children entered,
 * nearest first (wide.h). */
#ifndef RTECL_BVH4_H
#define RTECL_BVH4_H
#define ACCEL_MAX_CHILDREN 4
#include "wide.h"

typedef Bvh4Node AccelNode;

ALWAYS_INLINE uint wide_node(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET], uint ref,
                             const float near[PACKET], const float far[PACKET], Lanes cn[PACKET],
                             Lanes cf[PACKET])
{
    __global const Bvh4Node *n = IMAGE_NODE(Bvh4Node, image, ref);
    /* Rows are 16 B aligned (112 B nodes in a 64 B aligned section): plain vector loads, which
     * PoCL inlines (it calls vload4 out of line). */
    __global const float4 *lo = (__global const float4 *)n->lo, *hi = (__global const float4 *)n->hi;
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
    /* An empty slot (ref 0: the root is no child) is masked out: its box +inf..+inf would give
     * a ray of infinite length the interval [+inf, +inf]. */
    return wide_entered(cn, cf, *(__global const uint4 *)n->child != 0u);
}

ALWAYS_INLINE void wide_refs(__global const uchar *image, uint ref, uint entered, uint refs[4])
{
    union { uint4 v; uint s[4]; } r;  /* one vector load for all four */
    r.v = *(__global const uint4 *)IMAGE_NODE(Bvh4Node, image, ref)->child;
    for (int c = 0; c < 4; ++c) refs[c] = r.s[c];
}

ALWAYS_INLINE uint wide_child_ref(__global const uchar *image, uint ref, int c)
{
    return IMAGE_NODE(Bvh4Node, image, ref)->child[c];
}

#endif
