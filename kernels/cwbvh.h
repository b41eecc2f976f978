/* Compressed 8-wide BVH traversal step (rtecl.layouts.CWBVH_NODE; Ylitie, Karras and Laine
 * 2017): the children's 8-bit boxes decoded against the node's origin and power-of-two steps
 * (exactly as the builder checked them, so they contain the exact boxes), one float8 slab test
 * per ray, then the children entered, nearest first (wide.h). */
#ifndef RTECL_CWBVH_H
#define RTECL_CWBVH_H
#define ACCEL_MAX_CHILDREN 8
#include "wide.h"

/* Child slot c's ref: an inner node (child_base + the inner children below c), the leaf's
 * triangles or its instance (tri_base + the meta byte's offset). */
ALWAYS_INLINE uint cwbvh_child_ref(__global const CwbvhNode *n, int c)
{
    const uint imask = n->imask, meta = n->meta[c];
    if ((imask >> c) & 1u) return MAKE_REF(REF_INNER, n->child_base + popcount(imask & ((1u << c) - 1u)));
    const uint first = n->tri_base + (meta & 31u);
    return (meta >> 5) == 2u ? MAKE_REF(REF_INSTANCE, first) : MAKE_LEAF_RANGE(first, popcount(meta >> 5));
}

ALWAYS_INLINE int accel_step(__global const uchar *image, const RayPre p[PACKET], uint *ref,
                      float near[PACKET], float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    __global const CwbvhNode *n = IMAGE_NODE(CwbvhNode, image, *ref);
    uint valid = 0u;
    for (int c = 0; c < 8; ++c) valid |= (n->meta[c] != 0u) << c;
    Lanes cn[PACKET], cf[PACKET];
    for (int i = 0; i < PACKET; ++i) {
        float8 tn = (float8)(near[i]), tf = (float8)(INFINITY);
#pragma unroll
        for (int a = 0; a < 3; ++a) {
            /* The near plane is lo where the direction is positive (as in bvh4.h). */
            const int neg = p[i].invd[a] < 0.0f;
            const float8 org = (float8)(n->p[a]), step = (float8)(as_float((uint)n->e[a] << 23));
            /* Rows of 8 bytes at 8 B aligned offsets (nodes are 80 B): plain vector loads. */
            const uchar8 qn = *(__global const uchar8 *)(neg ? n->qhi[a] : n->qlo[a]);
            const uchar8 qf = *(__global const uchar8 *)(neg ? n->qlo[a] : n->qhi[a]);
            const float8 near_plane = org + convert_float8(qn) * step;
            const float8 far_plane = org + convert_float8(qf) * step;
            const float8 o = (float8)(p[i].org[a]), id = (float8)(p[i].invd[a]);
            tn = MAX(tn, (near_plane - o) * id);
            tf = MIN(tf, (far_plane - o) * id);
        }
        cn[i].v = tn;
        cf[i].v = MIN((float8)(far[i]), grow_far8(tf));
    }
    int slot[8];
    const int k = wide_order(cn, cf, valid, slot);
    uint refs[8];
    for (int j = 0; j < k; ++j) refs[j] = cwbvh_child_ref(n, slot[j]);
    return wide_emit(k, slot, refs, cn, cf, ref, near, far, pushed);
}

#endif
