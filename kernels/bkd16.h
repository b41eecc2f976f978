/* B-KD tree, 16 B nodes (rtecl.layouts.BKD16_NODE): the intervals are 8-bit points of a grid
 * base + q * 2^(e - 127), rounded outward at build time, decoded here exactly as the builder
 * checked them (q * step is exact, the addition rounds once), then traversed by bkd_step.h. */
#ifndef RTECL_BKD16_H
#define RTECL_BKD16_H
#include "bkd_step.h"

typedef Bkd16Node AccelNode;

ALWAYS_INLINE int accel_step(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET], uint *ref,
                      float near[PACKET], float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    __global const Bkd16Node *n = IMAGE_NODE(Bkd16Node, image, *ref);
    const uint frame = n->frame;
    const float base = as_float(frame & 0xFFFFFC00u);
    const float step = as_float((frame & 0xFFu) << 23);
    float b[4];
    for (int k = 0; k < 4; ++k) b[k] = base + (float)n->q[k] * step;
    const uint child[2] = {n->child[0], n->child[1]};
    return bkd_step(p, (frame >> 8) & 3u, b, child, ref, near, far, pushed);
}

#endif
