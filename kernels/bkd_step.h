/* B-KD tree traversal (SPEC §2), shared by the 32 B (bkd.h) and the 16 B (bkd16.h) node: clip
 * each ray to both children's intervals along the node's axis, visit the children some ray
 * enters, the nearer one along the ray first. The layouts differ only in how a node's axis,
 * intervals and child refs are read. */
#ifndef RTECL_BKD_STEP_H
#define RTECL_BKD_STEP_H
#include "trav.h"

#define ACCEL_MAX_CHILDREN 2

/* A B-KD node bounds only one axis, so rays start clipped to the scene box. */
ALWAYS_INLINE uint accel_root(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET],
                       float near[PACKET], float far[PACKET])
{
    clip_to_scene(image, p, near, far);
    return image_header(image)->root;
}

/* The step of a node along `axis` whose child c spans [b[2c], b[2c+1]] and is child[c]. A
 * packet's rays are clipped together (trav.h, PacketLanes); a single ray alone. */
ALWAYS_INLINE int bkd_step(RAY_PRE_SPACE const RayPre p[PACKET], int axis, const float b[4], const uint child[2],
                    uint *ref, float near[PACKET], float far[PACKET], StackEntry *pushed)
{
#if PACKET > 1
    PacketLanes nr, fr, n0, f0, n1, f1;
    packet_load(near, far, &nr, &fr);
    packet_t o, id;
    packet_axis(p, axis, &o, &id);
    const int votes = packet_vote(id < (packet_t)(0.0f), nr.v <= fr.v);
    n0 = n1 = nr;
    f0 = f1 = fr;
    SLAB_CLIP(packet_t, b[0], b[1], o, id, n0.v, f0.v);
    SLAB_CLIP(packet_t, b[2], b[3], o, id, n1.v, f1.v);
    packet_keep_inactive(nr, fr, &n0, &f0);
    packet_keep_inactive(nr, fr, &n1, &f1);
    return step_children(child[0], child[1], n0.s, f0.s, n1.s, f1.s, votes > 0, ref, near, far, pushed);
#else
    float n0[PACKET], f0[PACKET], n1[PACKET], f1[PACKET];
    int votes = 0;
    for (int i = 0; i < PACKET; ++i) {
        n0[i] = n1[i] = near[i];
        f0[i] = f1[i] = far[i];
        if (near[i] <= far[i]) {
            slab_clip(&p[i], axis, b[0], b[1], &n0[i], &f0[i]);
            slab_clip(&p[i], axis, b[2], b[3], &n1[i], &f1[i]);
            votes += VOTE(p[i].invd[axis] < 0.0f);
        }
    }
    return step_children(child[0], child[1], n0, f0, n1, f1, votes > 0, ref, near, far, pushed);
#endif
}

ALWAYS_INLINE void accel_leaf(uint ref, uint *first, uint *count)
{
    *first = REF_INDEX(ref);
    *count = 1;
}

#endif
