/* The traversal step of the structure chosen at build time with -DACCEL=int(rtecl.layouts.Layout). */
#ifndef RTECL_ACCEL_H
#define RTECL_ACCEL_H
#if ACCEL == 1
#include "bkd.h"
#elif ACCEL == 2
#include "nbvh.h"
#elif ACCEL == 3
#include "cbvh.h"
#elif ACCEL == 4
#include "bkd16.h"
#elif ACCEL == 5
#include "bvh4.h"
#elif ACCEL == 6
#include "cwbvh.h"
#else
#error "ACCEL must be a rtecl.layouts.Layout value, 1 to 6"
#endif
#endif
