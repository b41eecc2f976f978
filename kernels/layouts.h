/* Memory records shared by host and device. Mirrors rtecl/layouts.py field for field;
 * tests/test_layouts.py checks sizeof and every offsetof on the device. Fields are 4 B, or byte
 * arrays that fill whole 4 B words, so the structs have no implicit padding. */
#ifndef RTECL_LAYOUTS_H
#define RTECL_LAYOUTS_H

typedef struct { float org[3]; float tmin; float dir[3]; float tmax; } Ray;          /* 32 B */
typedef struct { float t; int prim; float u; float v; } Hit;                           /* 16 B */
typedef struct { uint nodes; uint tris; } TraversalCounts;                             /*  8 B */

/* Three 16 B vertices, one 128-bit fetch each; v0's fourth word is the file's triangle index. */
typedef struct {
    float v0[3]; int prim;
    float v1[3]; uint pad1;
    float v2[3]; uint pad2;
} Triangle;                                                                            /* 48 B */

/* Vertex layout INDEXED: three VERTEX indices and the file's triangle index. */
typedef struct { uint v[3]; int prim; } TriIndex;                                      /* 16 B */
typedef struct { float p[3]; uint pad; } Vertex;                                       /* 16 B */

/* B-KD inner node: child c spans [bounds[2c], bounds[2c+1]] along axis; child[] are NodeRefs. */
typedef struct { float bounds[4]; uint child[2]; uint axis; uint pad; } BkdNode;      /* 32 B */

/* Node BVH: own box; meta = count << 2 | axis (count 0: inner, children at index, index+1;
 * count 0 and axis 3: an instance leaf, index the INSTANCE). */
typedef struct { float lo[3]; uint meta; float hi[3]; uint index; } NbvhNode;         /* 32 B */

/* Child BVH: both children's boxes; count_c 0: ref_c is a node, CBVH_INSTANCE: an instance,
 * else the first of count_c tris. */
#define CBVH_INSTANCE 0xFFFFFFFFu
typedef struct {
    float lo0[3]; uint ref0; float hi0[3]; uint count0;
    float lo1[3]; uint ref1; float hi1[3]; uint count1;
} CbvhNode;                                                                            /* 64 B */

/* Compact B-KD node: frame = base bits 31..10 | axis << 8 | grid exponent; child c spans
 * [base + q[2c] * step, base + q[2c+1] * step], step = 2^(exponent - 127), rounded outward. */
typedef struct { uint frame; uchar q[4]; uint child[2]; } Bkd16Node;                 /* 16 B */

/* 4-wide BVH: per axis the four children's lo and hi side by side; child[] are NodeRefs (an
 * empty slot: inner 0 with the box +inf..+inf). */
typedef struct { float lo[3][4]; float hi[3][4]; uint child[4]; } Bvh4Node;         /* 112 B */

/* Compressed 8-wide BVH (Ylitie et al. 2017): child c's box along a is
 * p[a] + q{lo,hi}[a][c] * 2^(e[a] - 127); imask bit c: an inner child at child_base + the inner
 * children below slot c; meta[c]: 0 empty, 0b001 << 5 | 24 + c inner, unary count << 5 | offset
 * a leaf of triangles at tri_base + offset, 0b010 << 5 | offset the instance tri_base + offset. */
typedef struct {
    float p[3]; uchar e[3]; uchar imask; uint child_base; uint tri_base;
    uchar meta[8]; uchar qlo[3][8]; uchar qhi[3][8];
} CwbvhNode;                                                                           /* 80 B */

/* Vertex layouts (rtecl.layouts.VertexLayout). */
#define VERTEX_COPIES 0
#define VERTEX_INDEXED 1

typedef struct {
    uint magic; uint layout; uint node_count; uint tri_count;
    uint node_offset; uint tri_offset; uint root; uint max_depth;
    float lo[3]; uint inst_offset; float hi[3]; uint inst_count;
    uint vertex_layout; uint vert_offset; uint vert_count; uint pad[13];
} ImageHeader;                                                                        /* 128 B */

/* Two-level top-tree leaf: world-to-object rows, bottom root NodeRef, first file index. */
typedef struct { float rows[3][4]; uint root; uint prim_base; uint pad[2]; } Instance;  /* 64 B */

/* NodeRef: bits 31..30 kind, bits 29..0 index. REF_EXIT only marks, on a traversal stack, where
 * a bottom tree's traversal ends and the world-space rays return. */
#define REF_INNER    0u
#define REF_TRIANGLE 1u
#define REF_INSTANCE 2u
#define REF_EXIT     3u
#define REF_KIND(r)  ((r) >> 30)
#define REF_INDEX(r) ((r) & 0x3FFFFFFFu)
#define MAKE_REF(kind, index) (((uint)(kind) << 30) | (uint)(index))

#endif
