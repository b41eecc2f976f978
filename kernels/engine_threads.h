/* A unit's threads (SPEC §1.1): THREADS records of 4 rays (EngineThread), and what each waits
 * for: the traversal unit, the geometry unit, the IO unit to write its results (done), or rays
 * (idle). Each of those is a tournament tree (engine_tournament.h) over the unit's thread
 * slots: leaf i holds thread i's key, ready << THREAD_INDEX_BITS | i (idle: i), or
 * TOURNAMENT_EMPTY where the thread waits for something else, so the root is the thread that
 * has waited longest, ties to the lowest index. A thread that moves rewrites its leaf in the
 * tree it leaves and the one it joins, each followed by a branch-free walk to the root. (An
 * 8-ary tree, one 64 B line per node, measured slower on PoCL.) The trees are sized at launch. */
#ifndef RTECL_ENGINE_THREADS_H
#define RTECL_ENGINE_THREADS_H
#include "engine_machine.h"
#include "engine_tournament.h"

#define TREE_LEAVES (1u << THREAD_INDEX_BITS)
#define TREE_NODES (2u * TREE_LEAVES)
#define THREAD_MASK ((1ul << THREAD_INDEX_BITS) - 1ul)
enum { WAIT_TRAV, WAIT_GEOM, WAIT_DONE, WAIT_IDLE, WAIT_KINDS };

ALWAYS_INLINE ulong tree_top(Tournament node) { return node[TOURNAMENT_ROOT]; }
ALWAYS_INLINE ulong tree_next(Tournament node) { return node[TOURNAMENT_ROOT] == TOURNAMENT_EMPTY ? NEVER : node[TOURNAMENT_ROOT] >> THREAD_INDEX_BITS; }
ALWAYS_INLINE int tree_thread(ulong key) { return (int)(key & THREAD_MASK); }
ALWAYS_INLINE void tree_set(Tournament node, int i, ulong key) { tournament_set(node, THREAD_INDEX_BITS, (uint)i, key, 0); }

typedef struct {
    Tournament tree[WAIT_KINDS];
    uint n_idle;
    uint n_mem[2];  /* threads waiting for memory to go on in the traversal (WAIT_TRAV) or geometry unit */
} Waiting;

ALWAYS_INLINE uint wait_kind(uint state)
{
    return state == THREAD_TRAV ? WAIT_TRAV : state == THREAD_GEOM ? WAIT_GEOM
         : state == THREAD_DONE ? WAIT_DONE : WAIT_IDLE;
}

ALWAYS_INLINE ulong wait_key(__global const EngineThread *thread, int i)
{
    return thread->state == THREAD_IDLE ? (ulong)i : (thread->ready << THREAD_INDEX_BITS) | (ulong)i;
}

/* Thread i leaves tree `from` (the one it was taken from) and joins the tree of what it now
 * waits for. */
ALWAYS_INLINE void wait_for(Waiting *w, __global const EngineThread *thread, int i, uint from)
{
    const uint to = wait_kind(thread->state);
    if (to != from) {
        tree_set(w->tree[from], i, TOURNAMENT_EMPTY);
        w->n_idle += (to == WAIT_IDLE) - (from == WAIT_IDLE);
    }
    tree_set(w->tree[to], i, wait_key(thread, i));
}

/* The trees of a unit's threads, built bottom-up from the thread records (the records are the
 * state: a launch may resume any engine). */
ALWAYS_INLINE void build_trees(Waiting *w, __global const EngineThread *threads)
{
    w->n_idle = w->n_mem[WAIT_TRAV] = w->n_mem[WAIT_GEOM] = 0u;
    for (uint k = 0; k < WAIT_KINDS; ++k)
        for (uint i = 0; i < TREE_LEAVES; ++i) w->tree[k][TREE_LEAVES + i] = TOURNAMENT_EMPTY;
    for (int i = 0; i < THREADS; ++i) {
        w->tree[wait_kind(threads[i].state)][TREE_LEAVES + i] = wait_key(threads + i, i);
        w->n_idle += threads[i].state == THREAD_IDLE;
        if (threads[i].flags & TF_MEMWAIT) w->n_mem[wait_kind(threads[i].state)]++;
    }
    for (uint k = 0; k < WAIT_KINDS; ++k) tournament_build(w->tree[k], THREAD_INDEX_BITS);
}

/* Lane k of a thread being loaded, emptied: empty lanes ride along with near > far. */
ALWAYS_INLINE void empty_lane(__global EngineThread *thread, uint k)
{
    thread->id[k] = 0u; thread->rflags[k] = 0u; thread->spawn[k] = 0u; thread->lane_state[k] = LANE_EMPTY;
    thread->slot[k] = NO_SLOT; thread->lane_sp[k] = 0u; thread->inst[k] = 0u;
    thread->near[k] = 1.0f; thread->far[k] = 0.0f;
    thread->best_t[k] = INFINITY;
    thread->hit[k] = (Hit){INFINITY, -1, 0.0f, 0.0f};
}

/* A thread loaded with n rays for treelet `treelet`, ready at `ready`. */
ALWAYS_INLINE void thread_begin(__global EngineThread *thread, uint n, uint treelet, ulong ready)
{
    thread->sp = 0u;
    thread->flags = 0u;
    thread->nrays = n;
    thread->treelet = treelet;
    thread->ready = ready;
}

#endif
