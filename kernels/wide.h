/* What the wide nodes' steps share (bvh4.h, cwbvh.h): each slab-tests all its children's boxes
 * at once, one vector of ACCEL_MAX_CHILDREN lanes per ray, into cn[i] .. cf[i] (lane c: the
 * interval of ray i in child c; empty: cn > cf); then wide_order sorts the children some ray
 * enters and wide_emit hands them over as trav.h's step interface wants them. */
#ifndef RTECL_WIDE_H
#define RTECL_WIDE_H
#include "trav.h"

/* 1: a node's children are entered nearest first (the step interface of trav.h); 0: in slot
 * order, for the functional any-hit kernel (trace.cl), where order only costs time. */
#ifndef WIDE_ORDERED
#define WIDE_ORDERED 1
#endif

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

/* A ray's intervals in all children: one vector, or its lanes (PoCL calls vload/vstore out of
 * line, so vectors are stored whole and read back lane by lane through this union). */
#if ACCEL_MAX_CHILDREN == 4
typedef float4 lanes_t;
typedef int4 lanes_mask_t;
#define LANE_BITS ((int4)(1, 2, 4, 8))
#else
typedef float8 lanes_t;
typedef int8 lanes_mask_t;
#define LANE_BITS ((int8)(1, 2, 4, 8, 16, 32, 64, 128))
#endif
typedef union { lanes_t v; float s[ACCEL_MAX_CHILDREN]; } Lanes;

/* A bit per lane where a vector comparison (-1: true) holds. */
ALWAYS_INLINE uint lane_bits(lanes_mask_t m)
{
    const lanes_mask_t b = m & LANE_BITS;
#if ACCEL_MAX_CHILDREN == 4
    return (uint)((b.s0 | b.s1) | (b.s2 | b.s3));
#else
    return (uint)(((b.s0 | b.s1) | (b.s2 | b.s3)) | ((b.s4 | b.s5) | (b.s6 | b.s7)));
#endif
}

/* The children in `valid` (a bit per slot) that some ray enters, farthest first: slot[0 .. n-1]
 * with n returned. A child's distance is the nearest entry among the rays that enter it; ties
 * keep slot order. Without WIDE_ORDERED: in slot order. */
ALWAYS_INLINE int wide_order(const Lanes cn[PACKET], const Lanes cf[PACKET], uint valid,
                      int slot[ACCEL_MAX_CHILDREN])
{
    uint entered = 0u;
    for (int i = 0; i < PACKET; ++i) entered |= lane_bits(cn[i].v <= cf[i].v);
    entered &= valid;
    float key[ACCEL_MAX_CHILDREN];
    int n = 0;
    for (; entered; entered &= entered - 1u) {
        const int c = __builtin_ctz(entered);  /* the lowest set bit (PoCL calls clz out of line) */
        int j = n++;
#if WIDE_ORDERED
        float k = INFINITY;
        for (int i = 0; i < PACKET; ++i) k = cn[i].s[c] <= cf[i].s[c] ? MIN(k, cn[i].s[c]) : k;
        for (; j > 0 && key[j - 1] < k; --j) {
            key[j] = key[j - 1];
            slot[j] = slot[j - 1];
        }
        key[j] = k;
#endif
        slot[j] = c;
    }
    return n;
}

/* The step's outputs from n ordered slots and their refs: the nearest becomes *ref, near, far;
 * the others go to pushed[0 .. n-2], farthest first, so the nearest but one is popped next. */
ALWAYS_INLINE int wide_emit(int n, const int slot[ACCEL_MAX_CHILDREN], const uint refs[ACCEL_MAX_CHILDREN],
                     const Lanes cn[PACKET], const Lanes cf[PACKET],
                     uint *ref, float near[PACKET], float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    for (int k = 0; k < n - 1; ++k) {
        pushed[k].ref = refs[k];
        for (int i = 0; i < PACKET; ++i) {
            pushed[k].near[i] = cn[i].s[slot[k]];
            pushed[k].far[i] = cf[i].s[slot[k]];
        }
    }
    if (n > 0) {
        *ref = refs[n - 1];
        for (int i = 0; i < PACKET; ++i) {
            near[i] = cn[i].s[slot[n - 1]];
            far[i] = cf[i].s[slot[n - 1]];
        }
    }
    return n;
}

#endif
