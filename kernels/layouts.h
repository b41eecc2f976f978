/* Memory records shared by host and device. Mirrors rtecl/layouts.py field for field;
 * tests/test_layouts.py checks sizeof and every offsetof on the device. All fields are 4 B,
 * so the structs have no implicit padding. */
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

/* B-KD inner node: child c spans [bounds[2c], bounds[2c+1]] along axis; child[] are NodeRefs. */
typedef struct { float bounds[4]; uint child[2]; uint axis; uint pad; } BkdNode;      /* 32 B */

/* Node BVH: own box; meta = count << 2 | axis (count 0: inner, children at index, index+1). */
typedef struct { float lo[3]; uint meta; float hi[3]; uint index; } NbvhNode;         /* 32 B */

/* Child BVH: both children's boxes; count_c 0: ref_c is a node, else the first of count_c tris. */
typedef struct {
    float lo0[3]; uint ref0; float hi0[3]; uint count0;
    float lo1[3]; uint ref1; float hi1[3]; uint count1;
} CbvhNode;                                                                            /* 64 B */

typedef struct {
    uint magic; uint layout; uint node_count; uint tri_count;
    uint node_offset; uint tri_offset; uint root; uint max_depth;
    float lo[3]; uint inst_offset; float hi[3]; uint inst_count;
} ImageHeader;                                                                         /* 64 B */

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
