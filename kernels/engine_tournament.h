/* A tournament (winner) tree: 2^levels leaves of 64-bit keys in node[2^levels ..], every inner
 * node the smallest key below it, so the root, node[1], is the least. It serves both of the
 * engine's trees: what each unit's threads wait for (engine_threads.h) and the treelet queues
 * the scheduler picks from (engine_queues.h); each orders its keys so that the least is the one
 * to pick. The trees live in global memory. */
#ifndef RTECL_ENGINE_TOURNAMENT_H
#define RTECL_ENGINE_TOURNAMENT_H
#include "ray.h"

typedef __global ulong *Tournament;
#define TOURNAMENT_EMPTY ((ulong)-1)  /* a leaf that holds nothing: never the least */
#define TOURNAMENT_ROOT 1u

/* Leaf i gets `key`; the path to the root is walked with the running minimum of the key and the
 * siblings met on the way up, so every load is a sibling's and none waits for a store. With
 * `stop_early` the walk ends at the first node that keeps its value (so do those above it):
 * the scheduler's queues change by one ray at a time and most changes stop low. Without, the
 * walk is branch-free, which measured faster for the threads' trees, whose keys jump. The
 * loop is unrolled by hand: PoCL unrolls none of its own accord. */
ALWAYS_INLINE void tournament_set(Tournament node, uint levels, uint i, ulong key, int stop_early)
{
    uint k = (1u << levels) + i;
    ulong m = key;
    node[k] = key;
#pragma unroll
    for (uint l = 0; l < levels; ++l, k >>= 1) {
        m = MIN(m, node[k ^ 1u]);
        if (stop_early && node[k >> 1] == m) break;
        node[k >> 1] = m;
    }
}

/* Every inner node from the leaves, bottom-up (a tree whose leaves were just written). */
ALWAYS_INLINE void tournament_build(Tournament node, uint levels)
{
    for (uint n = (1u << levels) - 1u; n >= TOURNAMENT_ROOT; --n) node[n] = MIN(node[2u * n], node[2u * n + 1u]);
}

/* The least key of every leaf but leaf 0's: the least of the siblings on leaf 0's path. */
ALWAYS_INLINE ulong tournament_least_but_first(Tournament node, uint levels)
{
    ulong best = TOURNAMENT_EMPTY;
    for (uint i = 1u << levels; i > TOURNAMENT_ROOT; i >>= 1) best = MIN(best, node[i ^ 1u]);
    return best;
}

#endif
