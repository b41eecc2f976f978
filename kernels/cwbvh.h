/* Compressed 8-wide BVH traversal step (rtecl.layouts.CWBVH_NODE; Ylitie, Karras and Laine
 * 2017): the children's 8-bit boxes decoded against the node's origin and power-of-two steps
 * (exactly as the builder checked them, so they contain the exact boxes), one float8 slab test
 * per ray (slab_clip's arithmetic, lane by lane), then the children entered, nearest first
 * (wide.h). Empty slots (meta 0) are masked out. */
#ifndef RTECL_CWBVH_H
#define RTECL_CWBVH_H
#define ACCEL_MAX_CHILDREN 8
#include "wide.h"

typedef CwbvhNode AccelNode;

/* Child slot c's ref: an inner node (child_base + the inner children below c), the leaf's
 * triangles or its instance (tri_base + the meta byte's offset). */
ALWAYS_INLINE uint cwbvh_child_ref(__global const CwbvhNode *n, int c)
{
    const uint imask = n->imask, meta = n->meta[c];
    if ((imask >> c) & 1u) return MAKE_REF(REF_INNER, n->child_base + popcount(imask & ((1u << c) - 1u)));
    const uint first = n->tri_base + (meta & 31u);
    return (meta >> 5) == 2u ? MAKE_REF(REF_INSTANCE, first) : MAKE_LEAF_RANGE(first, popcount(meta >> 5));
}

ALWAYS_INLINE uint wide_node(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET], uint ref,
                             const float near[PACKET], const float far[PACKET], Lanes cn[PACKET],
                             Lanes cf[PACKET])
{
    __global const CwbvhNode *n = IMAGE_NODE(CwbvhNode, image, ref);
    for (int i = 0; i < PACKET; ++i) {
        float8 tn = (float8)(near[i]), tf = (float8)(INFINITY);
#pragma unroll
        for (int a = 0; a < 3; ++a) {
            /* Rows of 8 bytes at 8 B aligned offsets (80 B nodes): plain vector loads. */
            const float8 org = (float8)(n->p[a]), step = (float8)(as_float((uint)n->e[a] << 23));
            const float8 lo = org + convert_float8(*(__global const uchar8 *)n->qlo[a]) * step;
            const float8 hi = org + convert_float8(*(__global const uchar8 *)n->qhi[a]) * step;
            const float8 o = (float8)(p[i].org[a]), id = (float8)(p[i].invd[a]);
            const float8 t0 = SLAB_T(lo, o, id, (float8)(0.0f)), t1 = SLAB_T(hi, o, id, (float8)(0.0f));
            tn = MAX(tn, MIN(t0, t1));
            tf = MIN(tf, MAX(t0, t1));
        }
        cn[i].v = tn;
        cf[i].v = MIN((float8)(far[i]), grow_far8(tf));
    }
    /* Empty slots (meta 0) are masked out. */
    return wide_entered(cn, cf, convert_int8(*(__global const uchar8 *)n->meta) != 0);
}

ALWAYS_INLINE uint wide_child_ref(__global const uchar *image, uint ref, int c)
{
    return cwbvh_child_ref(IMAGE_NODE(CwbvhNode, image, ref), c);
}

/* Refs of the entered children only (no other is read). */
ALWAYS_INLINE void wide_refs(__global const uchar *image, uint ref, uint entered, uint refs[8])
{
    __global const CwbvhNode *n = IMAGE_NODE(CwbvhNode, image, ref);
    for (; entered; entered &= entered - 1u) refs[__builtin_ctz(entered)] = cwbvh_child_ref(n, __builtin_ctz(entered));
}

#endif
