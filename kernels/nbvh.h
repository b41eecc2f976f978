/* Node BVH traversal step (SPEC §2): test the node's own box; on a hit go on to both children
 * without testing them, the first chosen by the node's split axis and the ray direction, or to
 * the leaf's triangles, or (two-level) to the leaf's instance. */
#ifndef RTECL_NBVH_H
#define RTECL_NBVH_H
#include "trav.h"

#define ACCEL_MAX_CHILDREN 2

typedef NbvhNode AccelNode;

/* The root node tests its own box, so rays start with their own [tmin, tmax]. */
ALWAYS_INLINE uint accel_root(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET],
                       float near[PACKET], float far[PACKET])
{
    return MAKE_REF(REF_INNER, image_header(image)->root);
}

ALWAYS_INLINE int accel_step(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET], uint *ref,
                      float near[PACKET], float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    __global const NbvhNode *n = IMAGE_NODE(NbvhNode, image, *ref);
    const uint count = n->meta >> 2, instance = !count && (n->meta & 3u) == 3u;
    const uint axis = count || instance ? 0u : n->meta & 3u;  /* a leaf's votes are unused */
#if PACKET > 1
    PacketLanes n0, f0, n1, f1;
    packet_load(near, far, &n0, &f0);
    packet_t o, id;
    packet_axis(p, axis, &o, &id);
    const int votes = packet_vote(id < (packet_t)(0.0f), n0.v <= f0.v);
    n1 = n0;
    f1 = f0;
    packet_box_clip(p, n->lo, n->hi, &n1, &f1);
    packet_keep_inactive(n0, f0, &n1, &f1);
    for (int i = 0; i < PACKET; ++i) { near[i] = n1.s[i]; far[i] = f1.s[i]; }
#else
    int votes = 0;
    for (int i = 0; i < PACKET; ++i) {
        if (near[i] <= far[i]) {
            box_clip_g(&p[i], n->lo, n->hi, &near[i], &far[i]);
            votes += VOTE(p[i].invd[axis] < 0.0f);
        }
    }
#endif
    if (!packet_active(near, far)) return 0;
    if (count || instance) {
        *ref = instance ? MAKE_REF(REF_INSTANCE, n->index) : MAKE_LEAF_RANGE(n->index, count);
        return 1;
    }
    const uint first = n->index + (votes > 0);
    load_entry(MAKE_REF(REF_INNER, n->index + (votes <= 0)), near, far,
               &pushed->ref, pushed->near, pushed->far);
    *ref = MAKE_REF(REF_INNER, first);
    return 2;
}

ALWAYS_INLINE void accel_leaf(uint ref, uint *first, uint *count)
{
    unpack_leaf_range(ref, first, count);
}

#endif
