/* Records of the cycle-level engine, mirrored by rtecl/layouts.py (ENGINE_* dtypes) and checked
 * by tests/test_layouts.py. Engine threads carry 4 rays (SPEC §1.1). */
#ifndef RTECL_ENGINE_LAYOUTS_H
#define RTECL_ENGINE_LAYOUTS_H
#ifndef PACKET
#define PACKET 4
#endif
#if PACKET != 4
#error "engine records are laid out for threads of 4 rays"
#endif
#include "trav.h"

typedef StackEntry EngineStackEntry;                                                  /* 36 B */

#define QUEUE_RAY_ANY_HIT 1u
typedef struct { Ray ray; uint id; uint flags; } QueueRay;                            /* 40 B */
typedef struct { Hit hit; uint id; uint pad; ulong cycle; } Result;                   /* 32 B */

#define CACHE_EMPTY 0xFFFFFFFFu
typedef struct { uint tag; uint pad; ulong stamp; ulong ready; } CacheWay;            /* 24 B */

#define THREAD_IDLE 0u
#define THREAD_TRAV 1u
#define THREAD_GEOM 2u
#define THREAD_DONE 3u
#define TF_FETCHED 1u   /* the data of the next pass has arrived: no cache lookup */
#define TF_MEMWAIT 2u   /* waiting for a cache fill */
#define TF_POP 4u       /* the next traversal pass starts with a stack pop */
#define TF_OVERFLOW 8u  /* no stack entry left for a bottom tree's exit entry */
typedef struct {
    ulong ready; ulong since; uint unit; uint flags; uint ref; uint sp;
    uint leaf_k; uint nrays;
    uint id[4]; uint rflags[4];
    float tmin[4]; float tmax[4]; float near[4]; float far[4]; float best_t[4]; Hit hit[4];
    RayPre pre[4]; Ray ray[4];
    uint treelet; uint psp[4]; uint inst[4]; uint pad;
} EngineThread;                                                                       /* 576 B */

#define ENGINE_STOP_LAUNCH 0u
#define ENGINE_STOP_IDLE 1u
#define ENGINE_STOP_REFILL 2u
#define ENGINE_STOP_RESULTS 3u
#define ENGINE_STOP_OVERFLOW 4u
#define ENGINE_STOP_RAY_STACK 5u
#define ENGINE_STOP_POOL 6u
typedef struct {
    ulong now; ulong trav_free; ulong geom_free; ulong io_free;
    uint q_head; uint q_tail; uint q_cap; uint res_count;
    uint res_cap; uint more_pending; uint stop; uint error_ray;
    uint active; uint pool_free; uint n_treelets; uint host_pending;
    uint pool_queued; uint pool_cap;
} EngineState;                                                                        /* 88 B */

typedef struct { uint ref; float near; float far; uint inst; } TreeletEntry;          /* 16 B */
#define LIST_END 0xFFFFFFFFu
typedef struct { Ray ray; uint id; uint flags; Hit hit; uint sp; uint next; } TreeletRay; /* 64 B */
typedef struct { uint head; uint tail; uint size; uint pad; } TreeletQueue;           /* 16 B */

#endif
