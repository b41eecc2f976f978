/* What the wide nodes' steps share (bvh4.h, cwbvh.h): each slab-tests all its children's boxes
 * at once, one vector of ACCEL_MAX_CHILDREN lanes per ray, into cn[i] .. cf[i] (lane c: the
 * interval of ray i in child c; empty: cn > cf); then wide_children sorts the children some
 * ray enters and hands them over as trav.h's step interface wants them. */
#ifndef RTECL_WIDE_H
#define RTECL_WIDE_H
#include "trav.h"

/* 1: a node's children are entered nearest first (the step interface of trav.h, accel_step);
 * 0: in slot order through the frames below, for the functional any-hit kernel (trace.cl), where
 * order only costs time. */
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
#else
typedef float8 lanes_t;
typedef int8 lanes_mask_t;
#endif
typedef union { lanes_t v; float s[ACCEL_MAX_CHILDREN]; } Lanes;

/* A bit per lane where a vector comparison (-1: true) holds: the lanes as bytes (0 or 0xff, lane 0
 * lowest on a little-endian device), each masked to its own bit and summed into the top byte by
 * one multiply (no carries: the bits differ). Intel's compiler makes it a mask-to-bytes move, a
 * multiply and a shift, where OR-ing the lanes' bits together took a shuffle and an OR a halving
 * (the AO kernel 1.04x on bvh4, 1.08x on cwbvh, Conference, interleaved pairs). */
ALWAYS_INLINE uint lane_bits(lanes_mask_t m)
{
#if ACCEL_MAX_CHILDREN == 4
    return ((as_uint(convert_char4(m)) & 0x08040201u) * 0x01010101u) >> 24;
#else
    return (uint)(((as_ulong(convert_char8(m)) & 0x8040201008040201ul) * 0x0101010101010101ul) >> 56);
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

/* The children (a bit per slot) that some ray enters, of those in `valid` (a lane mask). */
ALWAYS_INLINE uint wide_entered(const Lanes cn[PACKET], const Lanes cf[PACKET], lanes_mask_t valid)
{
    lanes_mask_t in = cn[0].v <= cf[0].v;
    for (int i = 1; i < PACKET; ++i) in |= cn[i].v <= cf[i].v;
    return lane_bits(in & valid);
}

/* The step's outputs from the children's intervals and refs (by slot) and the children
 * `entered` (wide_entered): the nearest becomes *ref, near, far, the others go to
 * pushed[0 .. n-2] farthest first, so the nearest but one is popped next; returns n. Equal
 * distances keep slot order. */
ALWAYS_INLINE int wide_children(const Lanes cn[PACKET], const Lanes cf[PACKET], uint entered,
                         const uint refs[ACCEL_MAX_CHILDREN], uint *ref, float near[PACKET],
                         float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    const int n = popcount(entered);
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
    if (entered) wide_take(__builtin_ctz(entered), refs, cn, cf, ref, near, far);
    return n;
}

/* What each wide structure defines after including this header (bvh4.h, cwbvh.h): its node test,
 * inner node ref's children and every ray's interval in each (cn, cf), returning the children
 * some ray enters, a bit per slot; */
ALWAYS_INLINE uint wide_node(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET], uint ref,
                             const float near[PACKET], const float far[PACKET], Lanes cn[PACKET],
                             Lanes cf[PACKET]);
/* child slot c's ref (the any-hit walk reads only those it takes); */
ALWAYS_INLINE uint wide_child_ref(__global const uchar *image, uint ref, int c);
/* and refs[c] for every child c in `entered` (other slots may be left as they were). */
ALWAYS_INLINE void wide_refs(__global const uchar *image, uint ref, uint entered, uint refs[ACCEL_MAX_CHILDREN]);

/* trav.h's step: the node test, then its children handed over by wide_children. */
ALWAYS_INLINE int accel_step(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET], uint *ref,
                      float near[PACKET], float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    Lanes cn[PACKET], cf[PACKET];
    const uint entered = wide_node(image, p, *ref, near, far, cn, cf);
    uint refs[ACCEL_MAX_CHILDREN];
    wide_refs(image, *ref, entered, refs);
    return wide_children(cn, cf, entered, refs, ref, near, far, pushed);
}

#if !WIDE_ORDERED
/* The any-hit walk's stack (trace.cl): a frame per node whose children are not all taken yet,
 * holding the node's ref, the intervals its test left and the children still to visit (`todo`,
 * a bit per slot). Children are taken highest slot first, the order in which the walk took them
 * when it pushed an entry per child (its counts and hits are the same); but a node costs one
 * frame written whole, where it cost a stack entry copied out of the lanes per child pushed, and
 * only the refs of the children taken are read (AO kernel, Conference, interleaved pairs: bvh4
 * 1.05x, cwbvh 1.05-1.07x; 1.08x and 1.10x with the refs read as taken). */
typedef struct { Lanes n[PACKET]; Lanes f[PACKET]; uint node, todo; } WideFrame;

/* The next child of frame fr (the highest slot to visit) as *ref, near, far, its far ends
 * clipped to the rays' hits; returns whether some ray still enters it. */
ALWAYS_INLINE int frame_next(__global const uchar *image, WideFrame *fr, const float best_t[PACKET],
                             uint *ref, float near[PACKET], float far[PACKET])
{
    const int c = 31 - clz(fr->todo);
    fr->todo &= ~(1u << c);
#if INSTANCES
    *ref = REF_KIND(fr->node) == REF_INNER ? wide_child_ref(image, fr->node, c) : fr->node;  /* frame_exit */
#else
    *ref = wide_child_ref(image, fr->node, c);
#endif
    for (int i = 0; i < PACKET; ++i) {
        near[i] = fr->n[i].s[c];
        far[i] = far_to_hit(fr->f[i].s[c], best_t[i]);
    }
    return packet_active(near, far);
}

/* Take the next child some ray still enters from the frames on top of the stack (frames[*sp - 1]
 * down), popping those left with none: trav.h's stack_pop for frames. Returns 0 when the stack is
 * empty: the walk is done. */
ALWAYS_INLINE int frame_pop(__global const uchar *image, WideFrame *frames, int *sp, const float best_t[PACKET],
                            uint *ref, float near[PACKET], float far[PACKET])
{
    while (*sp > 0) {
        WideFrame *fr = &frames[*sp - 1];
        const int some = frame_next(image, fr, best_t, ref, near, far);
        *sp -= fr->todo == 0u;
        if (some) return 1;
    }
    return 0;
}

/* A frame of one child, trav.h's exit_entry (a bottom tree's end; always active). */
ALWAYS_INLINE void frame_exit(WideFrame *fr)
{
    const StackEntry e = exit_entry();
    fr->todo = 1u;
    fr->node = e.ref;
    for (int i = 0; i < PACKET; ++i) {
        fr->n[i].s[0] = e.near[i];
        fr->f[i].s[0] = e.far[i];
    }
}
#endif

#endif
