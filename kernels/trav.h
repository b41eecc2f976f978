/* Traversal state and the pieces of a traversal step that every structure shares.
 *
 * A traversal thread carries PACKET rays (1 in the functional kernels, 4 in the engine), each
 * with its own [near, far] interval; a ray is inactive where near > far. Each structure's header
 * (bkd.h, bkd16.h, nbvh.h, cbvh.h, bvh4.h, cwbvh.h; accel.h picks one by ACCEL) provides
 *   ACCEL_MAX_CHILDREN                                children of an inner node (2: binary),
 *   AccelNode                                         its node record (one fetch in the engine),
 *   uint accel_root(image, p[], near[], far[])        the root ref, rays clipped to the scene,
 *   int  accel_step(image, p[], &ref, near[], far[], pushed[])  one inner node: returns how
 *        many children some ray enters (0: pop the stack); *ref, near, far become the first to
 *        visit and pushed[0 .. n-2] the others, in the order they are pushed (farthest first,
 *        so that the nearest but one is popped next),
 *   void accel_leaf(ref, &first, &count)              the triangle range of a leaf ref,
 * and these same functions drive the functional kernels and the cycle-level engine. */
#ifndef RTECL_TRAV_H
#define RTECL_TRAV_H
#include "ray.h"
#include "triangle.h"

#ifndef PACKET
#define PACKET 1
#endif
#ifndef STACK_SIZE
#define STACK_SIZE 32
#endif
/* Where stacks live: private arrays in the functional kernels, global memory in the engine,
 * whose whole state persists between launches. */
#ifndef STACK_SPACE
#define STACK_SPACE __private
#endif

/* A packet's rays side by side in one vector (PACKET > 1: the engine's threads), so that a
 * step's slab tests (ray.h SLAB_CLIP) are one vector operation for all its rays, where a branch
 * on each ray's activity mispredicted as often as the rays differ: under PoCL (kernel_profile,
 * Conference 128x128x16 tail L2 on, one unit, B-KD tree) 14% fewer instructions and half the
 * mispredicted branches per ray (12,291 -> 10,540; 93.3 -> 46.8). The functional kernels'
 * single rays keep the scalar tests, 4% faster for them on Intel's runtime. */
#if PACKET > 1
#if PACKET == 2
typedef float2 packet_t;
typedef int2 packet_mask_t;
#elif PACKET == 4
typedef float4 packet_t;
typedef int4 packet_mask_t;
#elif PACKET == 8
typedef float8 packet_t;
typedef int8 packet_mask_t;
#else
typedef float16 packet_t;
typedef int16 packet_mask_t;
#endif
typedef union { packet_t v; float s[PACKET]; } PacketLanes;

/* The packet's intervals as vectors. */
ALWAYS_INLINE void packet_load(const float near[PACKET], const float far[PACKET], PacketLanes *n, PacketLanes *f)
{
    for (int i = 0; i < PACKET; ++i) { n->s[i] = near[i]; f->s[i] = far[i]; }
}

/* The rays' origins and reciprocal directions along axis a. */
ALWAYS_INLINE void packet_axis(RAY_PRE_SPACE const RayPre p[PACKET], int a, packet_t *o, packet_t *id)
{
    PacketLanes lo, li;
    for (int i = 0; i < PACKET; ++i) { lo.s[i] = p[i].org[a]; li.s[i] = p[i].invd[a]; }
    *o = lo.v;
    *id = li.v;
}

/* Clip [n, f] by the box [lo, hi] (every ray's lane, active or not: keep_inactive restores). */
ALWAYS_INLINE void packet_box_clip(RAY_PRE_SPACE const RayPre p[PACKET], __global const float *lo,
                                   __global const float *hi, PacketLanes *n, PacketLanes *f)
{
    for (int a = 0; a < 3; ++a) {
        packet_t o, id;
        packet_axis(p, a, &o, &id);
        SLAB_CLIP(packet_t, lo[a], hi[a], o, id, n->v, f->v);
    }
}

/* The packet's vote (VOTE) on a condition over its rays in `active` (lanes -1 where each holds),
 * without a branch: a lane gives 1 where `cond` holds, else -1, and 0 where it is not active. */
ALWAYS_INLINE int packet_vote(packet_mask_t cond, packet_mask_t active)
{
    union { packet_mask_t v; int s[PACKET]; } votes;
    votes.v = -(cond | (packet_mask_t)(1)) & active;
    int sum = 0;
    for (int i = 0; i < PACKET; ++i) sum += votes.s[i];
    return sum;
}

/* Lanes whose interval [n0, f0] was empty before a clip keep it as it was: the scalar tests
 * skip inactive rays, and their intervals must come out the same. */
ALWAYS_INLINE void packet_keep_inactive(PacketLanes n0, PacketLanes f0, PacketLanes *n, PacketLanes *f)
{
    const packet_mask_t active = n0.v <= f0.v;
    n->v = active ? n->v : n0.v;
    f->v = active ? f->v : f0.v;
}
#endif

/* A deferred subtree: 4 B ref plus near/far per ray (36 B for a 4-ray packet, SPEC §1.1). */
typedef struct { uint ref; float near[PACKET]; float far[PACKET]; } StackEntry;


/* Leaf refs of the BVHs pack the range: index = first << 4 | (count - 1), so leaves hold at
 * most 16 triangles and the first triangle must be below 2^26. */
#define LEAF_COUNT_BITS 4
#define MAKE_LEAF_RANGE(first, count) \
    MAKE_REF(REF_TRIANGLE, ((uint)(first) << LEAF_COUNT_BITS) | ((uint)(count) - 1u))

ALWAYS_INLINE void unpack_leaf_range(uint ref, uint *first, uint *count)
{
    *first = REF_INDEX(ref) >> LEAF_COUNT_BITS;
    *count = (REF_INDEX(ref) & ((1u << LEAF_COUNT_BITS) - 1u)) + 1u;
}

ALWAYS_INLINE int packet_active(const float near[PACKET], const float far[PACKET])
{
    int any = 0;
    for (int i = 0; i < PACKET; ++i) any |= near[i] <= far[i];
    return any;
}

ALWAYS_INLINE void load_entry(uint r, const float n[PACKET], const float f[PACKET],
                       uint *ref, float near[PACKET], float far[PACKET])
{
    *ref = r;
    for (int i = 0; i < PACKET; ++i) { near[i] = n[i]; far[i] = f[i]; }
}

/* The common decision of a two-child node: visit neither (0, pop), the one child some ray
 * enters (1), or both (2): the first as chosen by the caller (second_first), the other pushed. */
ALWAYS_INLINE int step_children(uint ref0, uint ref1,
                         const float n0[PACKET], const float f0[PACKET],
                         const float n1[PACKET], const float f1[PACKET], int second_first,
                         uint *ref, float near[PACKET], float far[PACKET], StackEntry *pushed)
{
    int h0 = packet_active(n0, f0), h1 = packet_active(n1, f1);
    if (h0 && h1) {
        if (second_first) {
            load_entry(ref1, n1, f1, ref, near, far);
            load_entry(ref0, n0, f0, &pushed->ref, pushed->near, pushed->far);
        } else {
            load_entry(ref0, n0, f0, ref, near, far);
            load_entry(ref1, n1, f1, &pushed->ref, pushed->near, pushed->far);
        }
        return 2;
    }
    if (h0) { load_entry(ref0, n0, f0, ref, near, far); return 1; }
    if (h1) { load_entry(ref1, n1, f1, ref, near, far); return 1; }
    return 0;
}

/* Pop entries until one still has an active ray after clipping to the hits found so far.
 * Returns 0 when the stack is empty: the thread's rays are finished. */
ALWAYS_INLINE int stack_pop(STACK_SPACE StackEntry *stack, int *sp, const float best_t[PACKET],
                     uint *ref, float near[PACKET], float far[PACKET])
{
    while (*sp > 0) {
        StackEntry e = stack[--*sp];
        for (int i = 0; i < PACKET; ++i) e.far[i] = far_to_hit(e.far[i], best_t[i]);
        if (packet_active(e.near, e.far)) {
            load_entry(e.ref, e.near, e.far, ref, near, far);
            return 1;
        }
    }
    return 0;
}

ALWAYS_INLINE __global const ImageHeader *image_header(__global const uchar *image)
{
    return (__global const ImageHeader *)image;
}

/* Rays clipped to the scene box: the first test of the structures whose root's own box is no
 * node's (B-KD trees, and the BVHs that store children's boxes). */
ALWAYS_INLINE void clip_to_scene(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET],
                          float near[PACKET], float far[PACKET])
{
    __global const ImageHeader *h = image_header(image);
    for (int i = 0; i < PACKET; ++i) box_clip_g(&p[i], h->lo, h->hi, &near[i], &far[i]);
}

/* The node record of type T that an inner ref points at. */
#define IMAGE_NODE(T, image, ref) \
    ((__global const T *)((image) + image_header(image)->node_offset) + REF_INDEX(ref))

ALWAYS_INLINE __global const Triangle *image_triangles(__global const uchar *image)
{
    return (__global const Triangle *)(image + image_header(image)->tri_offset);
}

ALWAYS_INLINE __global const Instance *image_instance(__global const uchar *image, uint index)
{
    return (__global const Instance *)(image + image_header(image)->inst_offset) + index;
}

/* A world ray in an instance's object space: o' = R [o 1], d' = R [d 0]. The direction is not
 * renormalised, so a hit's t is the same in both spaces and intervals carry over unchanged. */
ALWAYS_INLINE Ray instance_ray(__global const Instance *inst, const Ray w)
{
    Ray r = w;
    for (int a = 0; a < 3; ++a) {
        r.org[a] = ((inst->rows[a][0] * w.org[0] + inst->rows[a][1] * w.org[1])
                    + inst->rows[a][2] * w.org[2]) + inst->rows[a][3];
        r.dir[a] = (inst->rows[a][0] * w.dir[0] + inst->rows[a][1] * w.dir[1])
                   + inst->rows[a][2] * w.dir[2];
    }
    return r;
}

/* Pushed when a bottom tree is entered; popping it returns the rays to world space. Its
 * interval is always active, so a pop never skips it. */
ALWAYS_INLINE StackEntry exit_entry(void)
{
    StackEntry e;
    e.ref = MAKE_REF(REF_EXIT, 0u);
    for (int i = 0; i < PACKET; ++i) { e.near[i] = -INFINITY; e.far[i] = INFINITY; }
    return e;
}

/* Majority vote of the packet on which child comes first (one ray: that ray's order). */
#define VOTE(cond) ((cond) ? 1 : -1)

#endif
