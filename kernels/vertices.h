/* A triangle's vertices in either vertex layout (rtecl.layouts.VertexLayout), chosen at build
 * time with -DVERTEX_LAYOUT (the image header's vertex_layout; default COPIES):
 *   COPIES   a 48 B Triangle record per triangle: its three vertices, one 16 B row each;
 *   INDEXED  a 16 B TriIndex record per triangle naming three shared 16 B Vertex records.
 * The geometry unit's fetches are byte addresses in the image: geom_index_addr (INDEXED only:
 * the index record, fetched first) and geom_vertex_addrs (the three 16 B vertex fetches, which
 * in INDEXED depend on the index record). tri_load gives the functional kernels the vertices. */
#ifndef RTECL_VERTICES_H
#define RTECL_VERTICES_H
#include "trav.h"

#ifndef VERTEX_LAYOUT
#define VERTEX_LAYOUT VERTEX_COPIES
#endif

/* 1 when the vertex fetches wait for an index record fetched before them. */
#define GEOM_INDEX_FETCH (VERTEX_LAYOUT == VERTEX_INDEXED)

#if VERTEX_LAYOUT == VERTEX_INDEXED
ALWAYS_INLINE __global const TriIndex *tri_index(__global const uchar *image, uint index)
{
    return (__global const TriIndex *)(image + image_header(image)->tri_offset) + index;
}

ALWAYS_INLINE __global const Vertex *image_vertices(__global const uchar *image)
{
    return (__global const Vertex *)(image + image_header(image)->vert_offset);
}

/* The byte address of triangle record `index`'s TriIndex record. */
ALWAYS_INLINE uint geom_index_addr(__global const uchar *image, uint index)
{
    return image_header(image)->tri_offset + index * (uint)sizeof(TriIndex);
}
#endif

/* The byte addresses of the three 16 B vertex fetches of triangle record `index`. */
ALWAYS_INLINE void geom_vertex_addrs(__global const uchar *image, uint index, uint addr[3])
{
    __global const ImageHeader *h = image_header(image);
#if VERTEX_LAYOUT == VERTEX_INDEXED
    __global const TriIndex *t = tri_index(image, index);
    for (int k = 0; k < 3; ++k) addr[k] = h->vert_offset + t->v[k] * (uint)sizeof(Vertex);
#else
    for (int k = 0; k < 3; ++k) addr[k] = h->tri_offset + index * (uint)sizeof(Triangle) + 16u * (uint)k;
#endif
}

/* Triangle record `index`: where its three vertices are (for triangle_test), and its file
 * index (before an instance's base). */
ALWAYS_INLINE int tri_load(__global const uchar *image, uint index, __global const float *vert[3])
{
#if VERTEX_LAYOUT == VERTEX_INDEXED
    __global const TriIndex *t = tri_index(image, index);
    __global const Vertex *v = image_vertices(image);
    for (int k = 0; k < 3; ++k) vert[k] = v[t->v[k]].p;
#else
    __global const Triangle *t = image_triangles(image) + index;
    vert[0] = t->v0;
    vert[1] = t->v1;
    vert[2] = t->v2;
#endif
    return t->prim;
}

#endif
