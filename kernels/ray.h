/* Per-ray precomputation shared by every slab test and by the watertight triangle test. */
#ifndef RTECL_RAY_H
#define RTECL_RAY_H
#include "layouts.h"

/* No fused multiply-adds: results must be bit-identical to the numpy reference and across runs. */
#pragma OPENCL FP_CONTRACT OFF

/* The traversal and intersection functions are small and hot; PoCL left some of them as calls
 * (passing the rays' arrays through memory), which measured 10-15% slower. */
#define ALWAYS_INLINE inline __attribute__((always_inline))

/* PoCL calls fmin, fmax, fabs (for their NaN rules) and the integer min and max out of line:
 * a fifth of the traversal's time, measured with perf. No NaN reaches them here (rays are
 * validated, reciprocals are clamped finite), so plain selects give the same values. They
 * evaluate an argument twice: pass values, never calls. */
#define MIN(a, b) ((a) < (b) ? (a) : (b))
#define MAX(a, b) ((a) > (b) ? (a) : (b))
#define ABSF(a) ((a) < 0.0f ? -(a) : (a))

/* Far ends of slab intervals grow by 2*gamma(3) (pbrt's bound on the rounding of a slab t),
 * so a ray that truly crosses a box is never culled by one ulp. */
#define SLAB_FAR_GROW 1.00000036f

/* The address space of the RayPre arrays the traversal steps and the triangle test read: the
 * functional kernels keep them private; the engine reads them in place in its thread records
 * (engine_layouts.h), where copying them out for every node test cost 3% of its instructions. */
#ifndef RAY_PRE_SPACE
#define RAY_PRE_SPACE
#endif

typedef struct {
    float org[3];
    float invd[3];
    /* Watertight test (Woop, Benthin, Wald 2013): dominant axis kz, shear constants. */
    int kx, ky, kz;
    float sx, sy, sz;
} RayPre;

ALWAYS_INLINE RayPre ray_prepare(const Ray r)
{
    RayPre p;
    for (int a = 0; a < 3; ++a) {
        p.org[a] = r.org[a];
        /* A zero or denormal component would give 0 * inf = NaN at a slab plane; a huge
         * finite reciprocal keeps the test exact in sign without NaNs. */
        p.invd[a] = ABSF(r.dir[a]) > 1e-30f ? 1.0f / r.dir[a]
                  : as_float(as_uint(1e30f) | (as_uint(r.dir[a]) & 0x80000000u));  /* copysign, inline */
    }
    float ax = ABSF(r.dir[0]), ay = ABSF(r.dir[1]), az = ABSF(r.dir[2]);
    p.kz = (ax >= ay && ax >= az) ? 0 : (ay >= az ? 1 : 2);
    p.kx = p.kz == 2 ? 0 : p.kz + 1;  /* (kz + 1) % 3, without a division by 3 */
    p.ky = p.kx == 2 ? 0 : p.kx + 1;
    if (r.dir[p.kz] < 0.0f) { int t = p.kx; p.kx = p.ky; p.ky = t; }
    p.sx = r.dir[p.kx] / r.dir[p.kz];
    p.sy = r.dir[p.ky] / r.dir[p.kz];
    p.sz = 1.0f / r.dir[p.kz];
    return p;
}

/* A far end moved outward by the rounding bound. Multiplicative, so that infinities stay
 * infinite (an additive |t| * eps turns -inf into NaN, and a NaN far end silently keeps a ray
 * alive in the engine's packets). */
#define GROW_FAR(T, t) ((t) * ((t) > (T)(0.0f) ? (T)(SLAB_FAR_GROW) : (T)(1.0f / SLAB_FAR_GROW)))

ALWAYS_INLINE float grow_far(float t)
{
    return GROW_FAR(float, t);
}

/* grow_far of four and of eight far ends at once (the wide nodes' children), for intervals that
 * start at or after 0 (a ray's tmin is never negative): a negative far end then empties the
 * interval whatever it is multiplied by, so one factor serves every sign. */
ALWAYS_INLINE float4 grow_far4(float4 t) { return t * SLAB_FAR_GROW; }

ALWAYS_INLINE float8 grow_far8(float8 t) { return t * SLAB_FAR_GROW; }

/* (b - o) * invd, rounded once as written. Intel's CPU compiler evaluated the engine kernel's
 * (b - o) * invd as b * invd - o * invd: 2 ulps off in a node BVH's leaf interval, which dropped
 * a lane from 3 triangle tests that PoCL and the reference model make (the leaves-of-8 reference
 * case; CHANGELOG). No compiler distributes a fused multiply-add, and x * y + 0 rounds as x * y
 * (a -0 comes out +0, which no comparison tells apart). */
#define SLAB_T(b, o, invd, zero) fma((b) - (o), (invd), (zero))  /* zero: 0 of the operands' type */

/* Clip [near, far] (lvalues) by the slab [lo, hi] of a ray's origin o and reciprocal direction
 * id along one axis, all of type T: a float, or a vector of a packet's rays (trav.h PacketLanes),
 * the same operations on each. Operands are evaluated more than once: pass values. */
#define SLAB_CLIP(T, lo, hi, o, id, near, far) do { \
        const T t0_ = SLAB_T((T)(lo), (o), (id), (T)(0.0f)), t1_ = SLAB_T((T)(hi), (o), (id), (T)(0.0f)); \
        const T tn_ = MIN(t0_, t1_), tm_ = MAX(t0_, t1_); \
        const T tf_ = GROW_FAR(T, tm_); \
        (near) = MAX((near), tn_); \
        (far) = MIN((far), tf_); \
    } while (0)

/* Clip [*near, *far] by the slab [lo, hi] along axis a. */
ALWAYS_INLINE void slab_clip(RAY_PRE_SPACE const RayPre *p, int a, float lo, float hi, float *near, float *far)
{
    const float o = p->org[a], id = p->invd[a];
    SLAB_CLIP(float, lo, hi, o, id, *near, *far);
}

/* The far end of an interval once a hit at t is known. Grown like a slab's far end: a node's
 * computed near end may round past the t of a triangle inside it, and a triangle at the same
 * t must still be tested so that the tie goes to the smaller index whatever the visit order.
 * A finished occlusion ray has t = -inf and drops out of every interval. */
ALWAYS_INLINE float far_to_hit(float far, float t)
{
    return MIN(far, grow_far(t));
}

/* Clip [*near, *far] by an axis-aligned box in global memory. */
ALWAYS_INLINE void box_clip_g(RAY_PRE_SPACE const RayPre *p, __global const float *lo, __global const float *hi,
                       float *near, float *far)
{
    for (int a = 0; a < 3; ++a) slab_clip(p, a, lo[a], hi[a], near, far);
}

#endif
