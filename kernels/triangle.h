/* Watertight ray/triangle test (Woop, Benthin, Wald, JCGT 2013): edge functions in a sheared
 * ray space, so a ray through a shared edge or vertex hits at least one of its triangles. */
#ifndef RTECL_TRIANGLE_H
#define RTECL_TRIANGLE_H
#include "ray.h"

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

/* 1 if the ray hits the triangle of vertices vert[0..2] within [tmin, tmax]; then *t, *u
 * (weight of vert[1]), *v (weight of vert[2]). */
ALWAYS_INLINE int triangle_test(const RayPre *p, const float vert[3][3],
                         float tmin, float tmax, float *t, float *u, float *v)
{
    float A[3], B[3], C[3];
    for (int a = 0; a < 3; ++a) {
        A[a] = vert[0][a] - p->org[a];
        B[a] = vert[1][a] - p->org[a];
        C[a] = vert[2][a] - p->org[a];
    }
    const int kx = p->kx, ky = p->ky, kz = p->kz;
    float ax = A[kx] - p->sx * A[kz], ay = A[ky] - p->sy * A[kz];
    float bx = B[kx] - p->sx * B[kz], by = B[ky] - p->sy * B[kz];
    float cx = C[kx] - p->sx * C[kz], cy = C[ky] - p->sy * C[kz];
    float U = cx * by - cy * bx;
    float V = ax * cy - ay * cx;
    float W = bx * ay - by * ax;
#ifdef cl_khr_fp64
    /* An edge function of exactly zero is where float rounding could open a crack. */
    if (U == 0.0f || V == 0.0f || W == 0.0f) {
        U = (float)((double)cx * (double)by - (double)cy * (double)bx);
        V = (float)((double)ax * (double)cy - (double)ay * (double)cx);
        W = (float)((double)bx * (double)ay - (double)by * (double)ax);
    }
#endif
    if ((U < 0.0f || V < 0.0f || W < 0.0f) && (U > 0.0f || V > 0.0f || W > 0.0f)) return 0;
    float det = U + V + W;
    if (det == 0.0f) return 0;
    float T = U * (p->sz * A[kz]) + V * (p->sz * B[kz]) + W * (p->sz * C[kz]);
    float rcp = 1.0f / det;
    float th = T * rcp;
    if (!(th >= tmin && th <= tmax)) return 0;
    *t = th;
    *u = V * rcp;
    *v = W * rcp;
    return 1;
}

/* The vertices of a TRIANGLE record (vertex layout COPIES). */
ALWAYS_INLINE void triangle_vertices(__global const Triangle *tri, float vert[3][3])
{
    for (int a = 0; a < 3; ++a) {
        vert[0][a] = tri->v0[a];
        vert[1][a] = tri->v1[a];
        vert[2][a] = tri->v2[a];
    }
}

/* triangle_test of a TRIANGLE record, as the engine fetches it. */
ALWAYS_INLINE int triangle_intersect(const RayPre *p, __global const Triangle *tri,
                              float tmin, float tmax, float *t, float *u, float *v)
{
    float vert[3][3];
    triangle_vertices(tri, vert);
    return triangle_test(p, vert, tmin, tmax, t, u, v);
}

/* Closest-hit order: nearer first, equal distances broken by the smaller file index, so that the
 * result does not depend on the order in which a traversal meets the triangles. */
ALWAYS_INLINE int hit_better(float t, int prim, float best_t, int best_prim)
{
    return t < best_t || (t == best_t && (uint)prim < (uint)best_prim);
}

#endif
