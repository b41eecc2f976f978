"""Every memory record rtecl puts in device memory, declared once as a numpy dtype.

Each dtype here is mirrored field for field by a C struct in ``kernels/layouts.h``; the test
``tests/test_layouts.py`` compiles that header on the OpenCL device and checks ``sizeof`` and every
``offsetof`` against these dtypes. The byte addresses that the cache model sees are offsets into
images built from these records, so sizes and alignment here decide hit rates and bandwidth.

Acceleration-structure image (one flat byte buffer per built structure)::

    offset 0            ImageHeader (128 B)
    header.node_offset  node records of the header's Layout (NODE_DTYPES), 64 B aligned
    header.tri_offset   per triangle, in leaf order: a TRIANGLE (48 B, vertex layout COPIES) or a
                        TRI_INDEX (16 B, INDEXED), 64 B aligned
    header.vert_offset  INDEXED only: the shared VERTEX records (16 B), 64 B aligned
    header.inst_offset  INSTANCE records (64 B) of a two-level image, 64 B aligned
"""

from __future__ import annotations

import enum

import numpy as np

F4 = "<f4"
U4 = "<u4"
I4 = "<i4"
U8 = "<u8"
U1 = "u1"

#: Alignment of each record section inside an image: one L2 line, so no record of one section
#: shares a line with another section.
SECTION_ALIGN = 64

IMAGE_MAGIC = 0x43455452  # "RTEC" little endian


class Layout(enum.IntEnum):
    """Name of a node layout; recorded in every image header (tinybvh style). The kernels'
    ``ACCEL`` define is its value."""

    BKD = 1  #: bounded kd-tree, 32 B nodes, one triangle per leaf (Woop, Marmitt, Slusallek 2006)
    NBVH = 2  #: node BVH, 32 B nodes that store their own box (pbrt's LinearBVHNode shape)
    CBVH = 3  #: child BVH, 64 B nodes that store both children's boxes
    BKD16 = 4  #: bounded kd-tree, 16 B nodes: intervals quantized to 8 bits, rounded outward
    BVH4 = 5  #: 4-wide BVH, 112 B nodes: four children's boxes as float SoA (Embree's BVH4 shape)
    CWBVH = 6  #: compressed 8-wide BVH, 80 B nodes (Ylitie, Karras, Laine, HPG 2017)


class VertexLayout(enum.IntEnum):
    """Where a triangle's vertices are; recorded in every image header. The kernels'
    ``VERTEX_LAYOUT`` define is its value."""

    COPIES = 0  #: each 48 B TRIANGLE record carries its own three vertices
    INDEXED = 1  #: a 16 B TRI_INDEX record names three shared 16 B VERTEX records


def record_dtype(fields, size: int) -> np.dtype:
    """A packed little-endian struct dtype whose itemsize must be ``size`` bytes."""
    dt = np.dtype(fields, align=False)
    if dt.itemsize != size:
        raise AssertionError(f"layout {fields} is {dt.itemsize} B, declared {size} B")
    return dt


#: A ray as the user and the queues hand it over: origin, tmin, direction, tmax (32 B).
#: The same column order as ``rtecl trace`` takes: ox, oy, oz, tmin, dx, dy, dz, tmax.
RAY = record_dtype([("org", F4, 3), ("tmin", F4), ("dir", F4, 3), ("tmax", F4)], 32)

#: A closest-hit or any-hit result (16 B). ``t`` is +inf and ``prim`` is -1 on a miss; ``prim`` is
#: the triangle's index in the input file (before degenerate triangles were dropped).
HIT = record_dtype([("t", F4), ("prim", I4), ("u", F4), ("v", F4)], 16)

#: Per-ray work counters of the functional kernels (8 B).
TRAVERSAL_COUNTS = record_dtype([("nodes", U4), ("tris", U4)], 8)

#: A triangle as the geometry unit fetches it: three 16 B vertices, one 128-bit memory access
#: each (48 B). The fourth word of the first vertex carries the file's triangle index.
TRIANGLE = record_dtype(
    [
        ("v0", F4, 3), ("prim", I4),
        ("v1", F4, 3), ("pad1", U4),
        ("v2", F4, 3), ("pad2", U4),
    ],
    48,
)

#: Vertex layout INDEXED: a triangle as three indices of VERTEX records and the file's triangle
#: index (16 B), one 128-bit fetch before the three dependent vertex fetches.
TRI_INDEX = record_dtype([("v", U4, 3), ("prim", I4)], 16)

#: A shared vertex (16 B, one 128-bit fetch); ``pad`` is zero.
VERTEX = record_dtype([("p", F4, 3), ("pad", U4)], 16)

#: Triangle records by vertex layout.
TRIANGLE_DTYPES = {VertexLayout.COPIES: TRIANGLE, VertexLayout.INDEXED: TRI_INDEX}

#: B-KD inner node (32 B). Along ``axis`` the node bounds child c by [bounds[2c], bounds[2c+1]];
#: ``child`` holds two NodeRef words (inner node or triangle leaf). ``pad`` keeps nodes 32 B so
#: that a node never straddles more than two 16 B lines.
BKD_NODE = record_dtype([("bounds", F4, 4), ("child", U4, 2), ("axis", U4), ("pad", U4)], 32)

#: Node BVH node (32 B): its own box; ``meta`` is an NbvhMeta word (triangle count << 2 | split
#: axis; count 0 means an inner node, and axis 3 with count 0 an instance leaf); ``index`` = first
#: child (the second is index + 1), first triangle of a leaf, or the INSTANCE of an instance leaf.
NBVH_NODE = record_dtype([("lo", F4, 3), ("meta", U4), ("hi", F4, 3), ("index", U4)], 32)

#: Child BVH node (64 B): the boxes of both children. For child c, ``count{c}`` = 0 makes
#: ``ref{c}`` a node index, CBVH_INSTANCE an INSTANCE index, otherwise ``ref{c}`` is the first of
#: ``count{c}`` triangles of a leaf.
CBVH_NODE = record_dtype(
    [
        ("lo0", F4, 3), ("ref0", U4), ("hi0", F4, 3), ("count0", U4),
        ("lo1", F4, 3), ("ref1", U4), ("hi1", F4, 3), ("count1", U4),
    ],
    64,
)

#: Compact B-KD inner node (16 B): ``frame`` is a Bkd16Frame word (the grid's base, the axis, the
#: grid step's exponent); child c spans [base + q[2c] * step, base + q[2c+1] * step] along the
#: axis, the grid points at or outside its exact interval; ``child`` are NodeRefs as in BKD_NODE.
BKD16_NODE = record_dtype([("frame", U4), ("q", U1, 4), ("child", U4, 2)], 16)

#: 4-wide BVH node (112 B): per axis a, the four children's boxes [lo[a][c], hi[a][c]] side by
#: side (one 16 B vector per axis and side); ``child`` are NodeRefs: an inner node, a leaf range
#: (MAKE_LEAF_RANGE), an instance, or, for an empty slot, inner node 0 (the root is no child) with
#: the box lo = hi = +inf.
BVH4_NODE = record_dtype([("lo", F4, (3, 4)), ("hi", F4, (3, 4)), ("child", U4, 4)], 112)

#: Compressed 8-wide BVH node (80 B, Ylitie, Karras and Laine 2017). Child c's box along axis a
#: is [p[a] + qlo[a][c] * 2^(e[a] - 127), p[a] + qhi[a][c] * 2^(e[a] - 127)], rounded outward.
#: ``imask`` bit c: child c is an inner node, at ``child_base`` + the number of inner children in
#: slots below c (a node's inner children are contiguous). ``meta[c]`` (CwbvhMeta): 0 empty;
#: inner 0b001 << 5 | (24 + c); a leaf of k = 1..3 triangles: k ones from bit 5 up (0b001, 0b011,
#: 0b111) | offset, its triangles at ``tri_base`` + offset; rtecl's extension, an instance:
#: 0b010 << 5 | offset, the INSTANCE at ``tri_base`` + offset (a node's leaves are all triangles
#: or all instances, so one base serves).
CWBVH_NODE = record_dtype(
    [
        ("p", F4, 3), ("e", U1, 3), ("imask", U1), ("child_base", U4), ("tri_base", U4),
        ("meta", U1, 8), ("qlo", U1, (3, 8)), ("qhi", U1, (3, 8)),
    ],
    80,
)

#: ``count{c}`` of a child BVH child that is an instance (two-level top trees).
CBVH_INSTANCE = 0xFFFFFFFF

NODE_DTYPES = {Layout.BKD: BKD_NODE, Layout.NBVH: NBVH_NODE, Layout.CBVH: CBVH_NODE,
               Layout.BKD16: BKD16_NODE, Layout.BVH4: BVH4_NODE, Layout.CWBVH: CWBVH_NODE}

#: Children of an inner node per layout (the kernels' ACCEL_MAX_CHILDREN).
MAX_CHILDREN = {Layout.BKD: 2, Layout.NBVH: 2, Layout.CBVH: 2, Layout.BKD16: 2, Layout.BVH4: 4,
                Layout.CWBVH: 8}

#: Header of an acceleration-structure image (128 B: two whole 64 B lines, so that the nodes
#: start on a line). ``root`` is a NodeRef for the B-KD trees and a node index for the BVHs.
#: ``lo``/``hi`` are the scene bounds (the B-KD trees clip rays to them). A two-level image has
#: ``inst_count`` INSTANCE records at ``inst_offset``. ``vertex_layout`` is a VertexLayout; an
#: INDEXED image has ``vert_count`` VERTEX records at ``vert_offset`` (COPIES: 0 at 0).
IMAGE_HEADER = record_dtype(
    [
        ("magic", U4), ("layout", U4), ("node_count", U4), ("tri_count", U4),
        ("node_offset", U4), ("tri_offset", U4), ("root", U4), ("max_depth", U4),
        ("lo", F4, 3), ("inst_offset", U4), ("hi", F4, 3), ("inst_count", U4),
        ("vertex_layout", U4), ("vert_offset", U4), ("vert_count", U4), ("pad", U4, 13),
    ],
    128,
)

#: A leaf of a two-level top tree that places a bottom tree (64 B): the world-to-object matrix
#: as three 16 B rows (the geometry unit fetches them like three vertices), the bottom tree's
#: root (a NodeRef), and the file index of the instance's first triangle (a hit's index is this
#: plus the bottom triangle's own).
INSTANCE = record_dtype([("rows", F4, (3, 4)), ("root", U4), ("prim_base", U4), ("pad", U4, 2)], 64)

#: Per-ray precomputation (48 B), kernels/ray.h ``RayPre``.
RAY_PRE = record_dtype([("org", F4, 3), ("invd", F4, 3), ("kx", I4), ("ky", I4), ("kz", I4),
                        ("sx", F4), ("sy", F4), ("sz", F4)], 48)

#: All records mirrored in kernels/layouts.h, by C struct name (the engine's are in
#: rtecl.engine.records).
C_STRUCTS = {
    "Ray": RAY,
    "Hit": HIT,
    "TraversalCounts": TRAVERSAL_COUNTS,
    "Triangle": TRIANGLE,
    "TriIndex": TRI_INDEX,
    "Vertex": VERTEX,
    "BkdNode": BKD_NODE,
    "NbvhNode": NBVH_NODE,
    "CbvhNode": CBVH_NODE,
    "Bkd16Node": BKD16_NODE,
    "Bvh4Node": BVH4_NODE,
    "CwbvhNode": CWBVH_NODE,
    "ImageHeader": IMAGE_HEADER,
    "Instance": INSTANCE,
    "RayPre": RAY_PRE,
}


class NodeRef:
    """A B-KD child word: bits 31..30 the kind, bits 29..0 an index (node or triangle)."""

    INNER = 0  #: index of a BKD_NODE
    TRIANGLE = 1  #: index of a TRIANGLE record (a leaf holds exactly one)
    INSTANCE = 2  #: index of an INSTANCE record (two-level top trees)
    KIND_SHIFT = 30
    INDEX_MASK = (1 << 30) - 1
    LEAF_COUNT_BITS = 4

    @classmethod
    def make(cls, kind, index):
        """Pack kind and index (scalars or arrays); refuses indices that do not fit 30 bits."""
        index = np.asarray(index, dtype=np.int64)
        if np.any(index < 0) or np.any(index > cls.INDEX_MASK):
            raise ValueError(f"NodeRef index out of range 0..{cls.INDEX_MASK}")
        kind = np.asarray(kind, dtype=np.int64)
        if np.any((kind < 0) | (kind > 2)):
            raise ValueError("NodeRef kind must be INNER, TRIANGLE or INSTANCE")
        return ((kind << cls.KIND_SHIFT) | index).astype(np.uint32)

    @classmethod
    def make_inner(cls, index):
        return cls.make(cls.INNER, index)

    @classmethod
    def make_leaf(cls, triangle):
        return cls.make(cls.TRIANGLE, triangle)

    @classmethod
    def make_leaf_range(cls, first, count):
        """A BVH leaf of ``count`` (1..16) triangles from ``first`` (below 2^26): the index packs
        first << 4 | count - 1 (kernels/trav.h MAKE_LEAF_RANGE)."""
        first, count = np.asarray(first, np.int64), np.asarray(count, np.int64)
        if np.any((count < 1) | (count > 1 << cls.LEAF_COUNT_BITS)):
            raise ValueError(f"leaf triangle count out of range 1..{1 << cls.LEAF_COUNT_BITS}")
        if np.any((first < 0) | (first >= 1 << (cls.KIND_SHIFT - cls.LEAF_COUNT_BITS))):
            raise ValueError(f"leaf first triangle out of range 0..{(1 << 26) - 1}")
        return cls.make(cls.TRIANGLE, first << cls.LEAF_COUNT_BITS | (count - 1))

    @classmethod
    def leaf_range(cls, ref):
        """(first, count) of leaf-range refs."""
        index = cls.index(ref).astype(np.int64)
        return index >> cls.LEAF_COUNT_BITS, (index & ((1 << cls.LEAF_COUNT_BITS) - 1)) + 1

    @classmethod
    def kind(cls, ref):
        return np.asarray(ref, dtype=np.uint32) >> cls.KIND_SHIFT

    @classmethod
    def index(cls, ref):
        return np.asarray(ref, dtype=np.uint32) & cls.INDEX_MASK


def align_up(n: int, a: int = SECTION_ALIGN) -> int:
    """Round ``n`` up to a multiple of ``a``."""
    return (n + a - 1) // a * a


def _check(name, value, lo, hi):
    value = np.asarray(value, np.int64)
    if np.any((value < lo) | (value > hi)):
        bad = value[(value < lo) | (value > hi)].reshape(-1)[0]
        raise ValueError(f"{name} {bad} out of range {lo}..{hi}")
    return value


class NbvhMeta:
    """The node BVH's ``meta`` word: bits 31..2 a leaf's triangle count (0: no triangles),
    bits 1..0 an inner node's split axis, or 3 in an instance leaf."""

    INSTANCE_AXIS = 3

    @staticmethod
    def make_inner(axis):
        return _check("split axis", axis, 0, 2).astype(np.uint32)

    @staticmethod
    def make_leaf(count):
        return (_check("leaf triangle count", count, 1, 1 << NodeRef.LEAF_COUNT_BITS) << 2).astype(np.uint32)

    @classmethod
    def make_instance(cls, n=()):
        return np.full(n, cls.INSTANCE_AXIS, np.uint32)

    @staticmethod
    def count(meta):
        return np.asarray(meta, np.uint32) >> 2

    @staticmethod
    def axis(meta):
        return np.asarray(meta, np.uint32) & 3

    @classmethod
    def is_inner(cls, meta):
        return (cls.count(meta) == 0) & (cls.axis(meta) != cls.INSTANCE_AXIS)


class Bkd16Frame:
    """The ``frame`` word of a BKD16_NODE: bits 31..10 the high bits of the float32 ``base`` of
    the node's grid (its low 10 bits zero), bits 9..8 the split axis, bits 7..0 the biased
    exponent ``e`` of the grid step 2^(e - 127) (1..254, a normal float)."""

    BASE_MASK = 0xFFFFFC00

    @classmethod
    def make(cls, base, axis, exponent):
        """Pack float32 ``base`` values (whose low 10 bits must be zero), axes and exponents."""
        bits = np.asarray(base, np.float32).view(np.uint32).astype(np.int64)
        if np.any(bits & ~cls.BASE_MASK & 0xFFFFFFFF):
            raise ValueError("B-KD16 grid base has bits below bit 10")
        axis = _check("split axis", axis, 0, 2)
        exponent = _check("grid exponent", exponent, 1, 254)
        return (bits | axis << 8 | exponent).astype(np.uint32)

    @classmethod
    def base(cls, frame):
        return (np.asarray(frame, np.uint32) & np.uint32(cls.BASE_MASK)).view(np.float32)

    @staticmethod
    def axis(frame):
        return (np.asarray(frame, np.uint32) >> 8) & 3

    @staticmethod
    def exponent(frame):
        return np.asarray(frame, np.uint32) & 0xFF


def grid_step(exponent):
    """The float32 power of two 2^(e - 127) of biased exponents ``e`` (1..254): the grid step of
    the quantized boxes of BKD16_NODE and CWBVH_NODE (the kernels build it by a shift, too)."""
    return (np.asarray(exponent, np.uint32) << 23).view(np.float32)


def grid_point(base, q, step):
    """The float32 value base + q * step, as the kernels compute it (q * step is exact)."""
    return np.asarray(base, np.float32) + np.asarray(q, np.float32) * np.asarray(step, np.float32)


class CwbvhMeta:
    """A child's ``meta`` byte of a CWBVH_NODE (see CWBVH_NODE): kind in bits 7..5, and in bits
    4..0 the slot + 24 of an inner child or the offset (0..23) of a leaf from ``tri_base``."""

    EMPTY, INNER, TRIANGLES, INSTANCE = range(4)
    _UNARY = {1: 0b001, 2: 0b011, 3: 0b111}
    MAX_LEAF = 3  #: triangles in a leaf: three unary bits
    MAX_OFFSET = 23  #: offsets 24..31 mark inner children

    @staticmethod
    def make_inner(slot):
        return (0b001 << 5 | (24 + _check("child slot", slot, 0, 7))).astype(np.uint8)

    @classmethod
    def make_leaf(cls, count, offset):
        count = _check("leaf triangle count", count, 1, cls.MAX_LEAF)
        unary = (1 << count) - 1  # 1, 3, 7: as many ones as triangles
        return (unary << 5 | _check("leaf offset", offset, 0, cls.MAX_OFFSET)).astype(np.uint8)

    @classmethod
    def make_instance(cls, offset):
        return (0b010 << 5 | _check("instance offset", offset, 0, cls.MAX_OFFSET)).astype(np.uint8)

    @classmethod
    def kind(cls, meta, imask_bit):
        """EMPTY, INNER, TRIANGLES or INSTANCE of meta bytes whose imask bit is ``imask_bit``."""
        meta = np.asarray(meta, np.uint8)
        top = meta >> 5
        return np.where(meta == 0, cls.EMPTY,
                        np.where(imask_bit, cls.INNER, np.where(top == 0b010, cls.INSTANCE, cls.TRIANGLES)))

    @staticmethod
    def count(meta):
        """Triangles of a leaf: the ones in bits 7..5."""
        top = np.asarray(meta, np.uint8) >> 5
        return (top & 1) + (top >> 1 & 1) + (top >> 2 & 1)

    @staticmethod
    def offset(meta):
        return np.asarray(meta, np.uint8) & 31
