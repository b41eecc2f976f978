/* 4-wide BVH traversal step (rtecl.layouts.BVH4_NODE): one float4 slab test per ray over the
 * four children's boxes, then the children entered, nearest first (wide.h). */
#ifndef RTECL_BVH4_H
#define RTECL_BVH4_H
#define ACCEL_MAX_CHILDREN 4
#include "wide.h"

ALWAYS_INLINE int accel_step(__global const uchar *image, const RayPre p[PACKET], uint *ref,
                      float near[PACKET], float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    __global const Bvh4Node *n = IMAGE_NODE(Bvh4Node, image, *ref);
    float cn[PACKET][4], cf[PACKET][4];
    for (int i = 0; i < PACKET; ++i) {
        /* The slab's near plane is lo where the direction is positive: no min/max per axis,
         * and an empty slot's box (+inf .. -inf) gives near +inf, far -inf for every ray. */
        float4 tn = (float4)(near[i]), tf = (float4)(INFINITY);
        for (int a = 0; a < 3; ++a) {
            const int neg = p[i].invd[a] < 0.0f;
            const float4 o = (float4)(p[i].org[a]), id = (float4)(p[i].invd[a]);
            const float4 t0 = (vload4(0, neg ? n->hi[a] : n->lo[a]) - o) * id;
            const float4 t1 = (vload4(0, neg ? n->lo[a] : n->hi[a]) - o) * id;
            tn = MAX(tn, t0);
            tf = MIN(tf, t1);
        }
        vstore4(tn, 0, cn[i]);
        vstore4(MIN((float4)(far[i]), grow_far4(tf)), 0, cf[i]);
    }
    int slot[4];
    const int k = wide_order(cn, cf, 0xFu, slot);
    uint refs[4];
    for (int j = 0; j < k; ++j) refs[j] = n->child[slot[j]];
    return wide_emit(k, slot, refs, cn, cf, ref, near, far, pushed);
}

#endif
