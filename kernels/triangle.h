/* Watertight ray/triangle test (Woop, Benthin, Wald, JCGT 2013): edge functions in a sheared
 * ray space, so a ray through a shared edge or vertex hits at least one of its triangles. */
#ifndef RTECL_TRIANGLE_H
#define RTECL_TRIANGLE_H
#include "ray.h"

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

/* 1 if the ray hits the triangle of vertices v[0..2] within [tmin, tmax]; then *t, *u (weight
 * of v[1]), *v (weight of v[2]). The vertices are read in place, component kx, ky, kz of each:
 * the same operations as on copied vectors, without storing them to index them. */
ALWAYS_INLINE int triangle_test(RAY_PRE_SPACE const RayPre *p, __global const float *v0, __global const float *v1,
                         __global const float *v2, float tmin, float tmax, float *t, float *u, float *v)
{
    const int kx = p->kx, ky = p->ky, kz = p->kz;
    const float ox = p->org[kx], oy = p->org[ky], oz = p->org[kz];
    const float Az = v0[kz] - oz, Bz = v1[kz] - oz, Cz = v2[kz] - oz;
    float ax = (v0[kx] - ox) - p->sx * Az, ay = (v0[ky] - oy) - p->sy * Az;
    float bx = (v1[kx] - ox) - p->sx * Bz, by = (v1[ky] - oy) - p->sy * Bz;
    float cx = (v2[kx] - ox) - p->sx * Cz, cy = (v2[ky] - oy) - p->sy * Cz;
    float U = cx * by - cy * bx;
    float V = ax * cy - ay * cx;
    float W = bx * ay - by * ax;
#ifdef cl_khr_fp64
    /* An edge function of exactly zero is where float rounding could open a crack. */
    if ((U == 0.0f) | (V == 0.0f) | (W == 0.0f)) {
        U = (float)((double)cx * (double)by - (double)cy * (double)bx);
        V = (float)((double)ax * (double)cy - (double)ay * (double)cx);
        W = (float)((double)bx * (double)ay - (double)by * (double)ax);
    }
#endif
    /* The comparisons joined bitwise, one branch each test: with || and && Intel's compiler
     * branched on every comparison, and which edge functions are negative is as random as the
     * rays (the AO kernel 1.07x on bvh4 and cwbvh, Conference, interleaved pairs). */
    if (((U < 0.0f) | (V < 0.0f) | (W < 0.0f)) & ((U > 0.0f) | (V > 0.0f) | (W > 0.0f))) return 0;
    float det = U + V + W;
    if (det == 0.0f) return 0;
    float T = U * (p->sz * Az) + V * (p->sz * Bz) + W * (p->sz * Cz);
    float rcp = 1.0f / det;
    float th = T * rcp;
    if (!((th >= tmin) & (th <= tmax))) return 0;
    *t = th;
    *u = V * rcp;
    *v = W * rcp;
    return 1;
}

/* Closest-hit order: nearer first, equal distances broken by the smaller file index, so that the
 * result does not depend on the order in which a traversal meets the triangles. */
ALWAYS_INLINE int hit_better(float t, int prim, float best_t, int best_prim)
{
    return t < best_t || (t == best_t && (uint)prim < (uint)best_prim);
}

#endif
