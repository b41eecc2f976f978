/* Child BVH traversal step (SPEC §2): test both children's boxes (12 plane tests) and descend
 * only into the children a ray hits, the nearer entry first. */
#ifndef RTECL_CBVH_H
#define RTECL_CBVH_H
#include "trav.h"

#define ACCEL_MAX_CHILDREN 2

typedef CbvhNode AccelNode;

/* Child boxes are tested below the root, so the root's own box (the scene's) is tested here. */
ALWAYS_INLINE uint accel_root(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET],
                       float near[PACKET], float far[PACKET])
{
    clip_to_scene(image, p, near, far);
    return MAKE_REF(REF_INNER, image_header(image)->root);
}

/* A child with count 0 and ref 0 would point at the root: it marks an empty child. */
ALWAYS_INLINE uint cbvh_child_ref(uint ref, uint count)
{
    return count == CBVH_INSTANCE ? MAKE_REF(REF_INSTANCE, ref)
         : count ? MAKE_LEAF_RANGE(ref, count) : MAKE_REF(REF_INNER, ref);
}

ALWAYS_INLINE int accel_step(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET], uint *ref,
                      float near[PACKET], float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    __global const CbvhNode *n = IMAGE_NODE(CbvhNode, image, *ref);
    const int empty1 = n->count1 == 0 && n->ref1 == 0;
#if PACKET > 1
    PacketLanes nr, fr, c0n, c0f, c1n, c1f;
    packet_load(near, far, &nr, &fr);
    c0n = c1n = nr;
    c0f = c1f = fr;
    packet_box_clip(p, n->lo0, n->hi0, &c0n, &c0f);
    packet_box_clip(p, n->lo1, n->hi1, &c1n, &c1f);
    if (empty1) { c1n.v = (packet_t)(INFINITY); c1f.v = (packet_t)(-INFINITY); }
    packet_keep_inactive(nr, fr, &c0n, &c0f);
    packet_keep_inactive(nr, fr, &c1n, &c1f);
    const int votes = packet_vote(c1n.v < c0n.v, (nr.v <= fr.v) & (c0n.v <= c0f.v) & (c1n.v <= c1f.v));
    float *n0 = c0n.s, *f0 = c0f.s, *n1 = c1n.s, *f1 = c1f.s;
#else
    float n0[PACKET], f0[PACKET], n1[PACKET], f1[PACKET];
    int votes = 0;
    for (int i = 0; i < PACKET; ++i) {
        n0[i] = n1[i] = near[i];
        f0[i] = f1[i] = far[i];
        if (near[i] <= far[i]) {
            box_clip_g(&p[i], n->lo0, n->hi0, &n0[i], &f0[i]);
            box_clip_g(&p[i], n->lo1, n->hi1, &n1[i], &f1[i]);
            if (empty1) { n1[i] = INFINITY; f1[i] = -INFINITY; }
            if (n0[i] <= f0[i] && n1[i] <= f1[i]) votes += VOTE(n1[i] < n0[i]);
        }
    }
#endif
    return step_children(cbvh_child_ref(n->ref0, n->count0), cbvh_child_ref(n->ref1, n->count1),
                         n0, f0, n1, f1, votes > 0, ref, near, far, pushed);
}

ALWAYS_INLINE void accel_leaf(uint ref, uint *first, uint *count)
{
    unpack_leaf_range(ref, first, count);
}

#endif
