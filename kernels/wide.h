/* What the wide nodes' steps share (bvh4.h, cwbvh.h): each slab-tests all its children's boxes
 * at once, one vector of ACCEL_MAX_CHILDREN lanes per ray, into cn[i][c] .. cf[i][c] (the
 * interval of ray i in child c; empty: cn > cf); then wide_order sorts the children some ray
 * enters and wide_emit hands them over as trav.h's step interface wants them. */
#ifndef RTECL_WIDE_H
#define RTECL_WIDE_H
#include "trav.h"

/* Rays start clipped to the scene box: a wide node stores its children's boxes, not its own. */
ALWAYS_INLINE uint accel_root(__global const uchar *image, const RayPre p[PACKET],
                       float near[PACKET], float far[PACKET])
{
    clip_to_scene(image, p, near, far);
    return MAKE_REF(REF_INNER, image_header(image)->root);
}

ALWAYS_INLINE void accel_leaf(uint ref, uint *first, uint *count)
{
    unpack_leaf_range(ref, first, count);
}

/* The children in `valid` (a bit per slot) that some ray enters, farthest first: slot[0 .. n-1]
 * with n returned. A child's distance is the nearest entry among the rays that enter it; ties
 * keep slot order. */
ALWAYS_INLINE int wide_order(const float cn[PACKET][ACCEL_MAX_CHILDREN],
                      const float cf[PACKET][ACCEL_MAX_CHILDREN], uint valid,
                      int slot[ACCEL_MAX_CHILDREN])
{
    float key[ACCEL_MAX_CHILDREN];
    int n = 0;
    for (int c = 0; c < ACCEL_MAX_CHILDREN; ++c) {
        float k = INFINITY;
        int entered = 0;
        for (int i = 0; i < PACKET; ++i) {
            const int in = cn[i][c] <= cf[i][c];
            entered |= in;
            k = in ? MIN(k, cn[i][c]) : k;
        }
        if (!entered || !((valid >> c) & 1u)) continue;
        int j = n++;
        for (; j > 0 && key[j - 1] < k; --j) {
            key[j] = key[j - 1];
            slot[j] = slot[j - 1];
        }
        key[j] = k;
        slot[j] = c;
    }
    return n;
}

/* The step's outputs from n ordered slots and their refs: the nearest becomes *ref, near, far;
 * the others go to pushed[0 .. n-2], farthest first, so the nearest but one is popped next. */
ALWAYS_INLINE int wide_emit(int n, const int slot[ACCEL_MAX_CHILDREN], const uint refs[ACCEL_MAX_CHILDREN],
                     const float cn[PACKET][ACCEL_MAX_CHILDREN], const float cf[PACKET][ACCEL_MAX_CHILDREN],
                     uint *ref, float near[PACKET], float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    for (int k = 0; k < n - 1; ++k) {
        pushed[k].ref = refs[k];
        for (int i = 0; i < PACKET; ++i) {
            pushed[k].near[i] = cn[i][slot[k]];
            pushed[k].far[i] = cf[i][slot[k]];
        }
    }
    if (n > 0) {
        *ref = refs[n - 1];
        for (int i = 0; i < PACKET; ++i) {
            near[i] = cn[i][slot[n - 1]];
            far[i] = cf[i][slot[n - 1]];
        }
    }
    return n;
}

#endif
