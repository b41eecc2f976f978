/* What the wide nodes' steps share (bvh4.h, cwbvh.h): each slab-tests all its children's boxes
 * at once, one vector of ACCEL_MAX_CHILDREN lanes per ray, into cn[i] .. cf[i] (lane c: the
 * interval of ray i in child c; empty: cn > cf); then wide_children sorts the children some
 * ray enters and hands them over as trav.h's step interface wants them. */
#ifndef RTECL_WIDE_H
#define RTECL_WIDE_H
#include "trav.h"

/* 1: a node's children are entered nearest first (the step interface of trav.h); 0: in slot
 * order, for the functional any-hit kernel (trace.cl), where order only costs time. */
#ifndef WIDE_ORDERED
#define WIDE_ORDERED 1
#endif

/* Rays start with their own [tmin, tmax]: the root's children's boxes hold every triangle, so
 * clipping to the scene box first would only cost a box test per ray (a ray that misses the
 * scene leaves at the root's slab test). */
ALWAYS_INLINE uint accel_root(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET],
                       float near[PACKET], float far[PACKET])
{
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

/* Child c as the step's output: its ref and every ray's interval in it. */
ALWAYS_INLINE void wide_take(int c, const uint refs[ACCEL_MAX_CHILDREN], const Lanes cn[PACKET],
                      const Lanes cf[PACKET], uint *ref, float near[PACKET], float far[PACKET])
{
    *ref = refs[c];
    for (int i = 0; i < PACKET; ++i) {
        near[i] = cn[i].s[c];
        far[i] = cf[i].s[c];
    }
}

/* A child's distance: the nearest entry among the rays that enter it. */
ALWAYS_INLINE float wide_key(const Lanes cn[PACKET], const Lanes cf[PACKET], int c)
{
    float k = INFINITY;
    for (int i = 0; i < PACKET; ++i) k = cn[i].s[c] <= cf[i].s[c] ? MIN(k, cn[i].s[c]) : k;
    return k;
}

/* The step's outputs from the children's intervals and refs (by slot) and the children
 * `entered` (wide_entered): the nearest becomes *ref, near, far, the others go to
 * pushed[0 .. n-2] farthest first, so the nearest but one is popped next; returns n. Equal
 * distances keep slot order. Without WIDE_ORDERED the children go in slot order, the last one
 * entered. */
/* The children (a bit per slot) that some ray enters, of those in `valid` (a lane mask). */
ALWAYS_INLINE uint wide_entered(const Lanes cn[PACKET], const Lanes cf[PACKET], lanes_mask_t valid)
{
    lanes_mask_t in = cn[0].v <= cf[0].v;
    for (int i = 1; i < PACKET; ++i) in |= cn[i].v <= cf[i].v;
    return lane_bits(in & valid);
}

ALWAYS_INLINE int wide_children(const Lanes cn[PACKET], const Lanes cf[PACKET], uint entered,
                         const uint refs[ACCEL_MAX_CHILDREN], uint *ref, float near[PACKET],
                         float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    const int n = popcount(entered);
#if WIDE_ORDERED
    if (n == 2) {  /* the common case of several: one comparison */
        const int c0 = __builtin_ctz(entered), c1 = __builtin_ctz(entered & (entered - 1u));
        const int near_first = wide_key(cn, cf, c1) <= wide_key(cn, cf, c0);  /* ties: slot order */
        const int pushed_c = near_first ? c0 : c1;
        wide_take(pushed_c, refs, cn, cf, &pushed[0].ref, pushed[0].near, pushed[0].far);
        wide_take(c0 + c1 - pushed_c, refs, cn, cf, ref, near, far);
        return 2;
    }
    if (n > 2) {
        int slot[ACCEL_MAX_CHILDREN];
        float key[ACCEL_MAX_CHILDREN];
        int m = 0;
        for (; entered; entered &= entered - 1u) {
            const int c = __builtin_ctz(entered);  /* the lowest set bit (PoCL calls clz out of line) */
            const float k = wide_key(cn, cf, c);
            int j = m++;
            for (; j > 0 && key[j - 1] < k; --j) {
                key[j] = key[j - 1];
                slot[j] = slot[j - 1];
            }
            key[j] = k;
            slot[j] = c;
        }
        for (int j = 0; j < n - 1; ++j)
            wide_take(slot[j], refs, cn, cf, &pushed[j].ref, pushed[j].near, pushed[j].far);
        wide_take(slot[n - 1], refs, cn, cf, ref, near, far);
        return n;
    }
#else
    for (int j = 0; entered & (entered - 1u); entered &= entered - 1u, ++j)
        wide_take(__builtin_ctz(entered), refs, cn, cf, &pushed[j].ref, pushed[j].near, pushed[j].far);
#endif
    if (entered) wide_take(__builtin_ctz(entered), refs, cn, cf, ref, near, far);
    return n;
}

#endif
