/* B-KD tree, 32 B nodes: the intervals as float32 (bkd_step.h). */
#ifndef RTECL_BKD_H
#define RTECL_BKD_H
#include "bkd_step.h"

typedef BkdNode AccelNode;

ALWAYS_INLINE int accel_step(__global const uchar *image, RAY_PRE_SPACE const RayPre p[PACKET], uint *ref,
                      float near[PACKET], float far[PACKET], StackEntry pushed[ACCEL_MAX_CHILDREN - 1])
{
    __global const BkdNode *n = IMAGE_NODE(BkdNode, image, *ref);
    const float b[4] = {n->bounds[0], n->bounds[1], n->bounds[2], n->bounds[3]};
    const uint child[2] = {n->child[0], n->child[1]};
    return bkd_step(p, n->axis, b, child, ref, near, far, pushed);
}

#endif
