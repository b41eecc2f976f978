/* Records of the cycle-level engine, mirrored by rtecl/engine/records.py field for field and
 * checked by tests/test_layouts.py. Engine threads carry 4 rays (SPEC §1.1). The enumerations
 * shared with the host (ENGINE_STOP_*, THREAD_*, LANE_*, EVENT_*) come from records.py as
 * build-time macros. */
#ifndef RTECL_ENGINE_LAYOUTS_H
#define RTECL_ENGINE_LAYOUTS_H
#ifndef PACKET
#error "PACKET (rays per engine thread) comes from rtecl/engine/config.py (Engine._defines)"
#endif
#if PACKET != 4
#error "engine records are laid out for threads of 4 rays"
#endif
#define RAY_PRE_SPACE __global  /* see ray.h */
#include "trav.h"

typedef StackEntry EngineStackEntry;                                                  /* 36 B */

#define QUEUE_RAY_ANY_HIT 1u
/* SpawnWord (rtecl/queues.py): rays the shader stores for a result, if it hit, if it
 * missed, and whether these are only bounds. */
#define SPAWN_ON_HIT(w) ((w) & 0x7FFFu)
#define SPAWN_ON_MISS(w) (((w) >> 15) & 0x7FFFu)
#define SPAWN_IS_BOUND(w) (((w) >> 30) & 1u)
#define SPAWN_STORED 0x80000000u  /* in a Result: the engine stored the rays, prepared ahead */
typedef struct { Ray ray; uint id; uint flags; uint spawn; uint pad; ulong cycle; } QueueRay; /* 56 B */
typedef struct { Hit hit; uint id; uint spawn; ulong cycle; } Result;                 /* 32 B */

#define CACHE_EMPTY 0xFFFFFFFFu
/* The tag first: cache_find4 (engine_cache.h) reads a 4-way set as one uint8, its ways' tags the
 * even lanes and their ages the odd ones. */
typedef struct { uint tag; uint age; } CacheWay;                                      /* 8 B */
typedef struct { ulong ready; } CacheFill;                                            /* 8 B */

/* Thread flags. */
#define TF_FETCHED 1u   /* the data of the next pass has arrived: no cache lookup */
#define TF_MEMWAIT 2u   /* waiting for a cache fill */
#define TF_POP 4u       /* the next traversal pass starts with a stack pop */
#define TF_OVERFLOW 8u  /* no stack entry left for a bottom tree's exit entry */
#define TF_INDEXED 16u  /* vertex layout INDEXED: the triangle's index record has arrived */
typedef struct {
    ulong ready; uint state; uint flags; uint ref; uint sp; uint treelet; uint nrays;
    float near[4]; float far[4];
    float best_t[4]; RayPre pre[4];
    uint inst[4]; float tmax[4];
    float tmin[4]; uint rflags[4]; uint lane_state[4]; uint id[4];
    Hit hit[4];
    uint spawn[4]; uint slot[4]; uint lane_sp[4]; Ray ray[4];
    ulong since; uint pad_end[6];
} EngineThread;                                                                       /* 640 B */

typedef struct {
    ulong now; ulong ring_head; ulong ring_stored; ulong ring_tail; ulong res_written;
    uint ring_slots; uint capacity; uint res_count; uint res_cap;
    uint host_waiting; uint spawn_exact; uint spawn_bound; uint stop;
    uint error_ray; uint shade_cause; uint active; uint n_treelets;
    uint pool_free; uint pool_used; uint pool_cap; uint queued;
    uint prepared_ids; uint resume_unit; uint chunk_free; uint pool_fresh;
    uint pool_rest; uint resume_phase;
} EngineState;                                                                        /* 128 B */

typedef struct { ulong trav_free; ulong geom_free; ulong io_free; uint active; uint pad; } UnitState; /* 32 B */
typedef struct { ulong start[CALENDAR_SLOTS + 1]; ulong end[CALENDAR_SLOTS + 1]; uint used; uint pad; } Calendar; /* 280 B */
typedef struct { Calendar calendar; ulong bytes; uint open_row; uint pad; } MemoryChannel;                       /* 296 B */

typedef struct { uint ref; float near; float far; uint inst; } TreeletEntry;          /* 16 B */
#define LIST_END 0xFFFFFFFFu
typedef struct { Ray ray; uint id; uint flags; Hit hit; uint sp; uint next; uint spawn; } TreeletRay; /* 68 B */
typedef struct { uint head; uint tail; uint size; uint pad; } TreeletQueue;           /* 16 B */
#define CHUNK_SLOTS 15u
typedef struct { uint slot[CHUNK_SLOTS]; uint next; } QueueChunk;                     /* 64 B */

#endif
