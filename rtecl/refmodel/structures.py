"""The functional side of the reference model: every acceleration structure of an rtecl image,
traversed by a packet of 4 rays in plain Python, bit for bit as the kernels traverse it.

Written from the documented layouts (``rtecl.layouts``: the node, triangle, vertex, instance and
header dtypes and the packed words), with the kernels' operation order (``kernels/ray.h``,
``trav.h``, ``bkd_step.h``, ``bkd.h``, ``bkd16.h``, ``nbvh.h``, ``cbvh.h``, ``wide.h``,
``bvh4.h``, ``cwbvh.h``, ``triangle.h``, ``vertices.h``). The kernels are built without FMA
contraction and with correctly rounded division, so numpy float32 scalar arithmetic done in the
same order gives the same bits. Their MIN/MAX are selects, ``a < b ? a : b`` and
``a > b ? a : b`` (not fmin/fmax): ``_min``/``_max`` here are the same selects.

Conventions (what the timing model calls):

* a **ref** is a NodeRef word (int): kind in bits 31..30 (``kind``: 'inner', 'leaf', 'instance',
  'exit'), index in bits 29..0; BVH leaves pack ``first << 4 | count - 1``.
* a packet's intervals are lists of 4 float32 ``near`` and ``far``; a ray is active where
  ``near <= far``. Empty lanes ride along with near 1, far 0 (the engine gives them the first
  ray's ``Prepared``).
* a **stack entry** is a tuple ``(ref, near4, far4)``; a stack is a Python list, top at the end.
* ``step`` returns ``(n_children, ref, near, far, pushed)``: ``pushed`` are the entries to push,
  in push order (farthest first); when ``n_children`` is 0 nothing is entered (pop next) and
  ``ref``/``near``/``far`` are meaningless. A step may return a leaf or instance ref as the
  child to go on with (the engine then goes to its geometry unit without another pass).
* ``pop(stack, best_t)`` returns ``(found, ref, near, far, depth)``: ``depth`` is the stack's
  length after the pop (the engine's spill count needs the depth before and after).

Semantic rules worth knowing (from the kernels):

* ``root``: the B-KD trees and the child BVH clip the rays to the scene box first; the node BVH
  and the wide BVHs start with the rays' own [tmin, tmax].
* node BVH: a step tests the node's own box; a leaf or instance node is *entered* by the step
  (n_children 1, the leaf's ref); an inner node always gives 2 (both children with the clipped
  interval), the first chosen by the packet's vote on the split axis's direction. Votes count
  every ray active before the box test, also those the box empties.
* B-KD: votes ``invd[axis] < 0`` of the rays active before the node; child BVH: votes
  ``near1 < near0`` of the rays that enter both children; majority > 0 means child 1 first.
* wide BVHs: a child's key is the nearest entry among the rays that enter it; the nearest child
  is entered, the others pushed farthest first; on equal keys the higher slot is entered first.
  The functional any-hit kernel instead enters children in slot order: ``Structure(ordered=False)``
  pushes the entered children lowest slot first and enters the highest.
* slab far ends grow by 1.00000036 (times 1/1.00000036 when <= 0) in the binary structures and
  in ``far_to_hit``; the wide steps multiply every far end by 1.00000036 whatever its sign.
* two-level: at an instance the engine pushes ``exit_entry()`` (near -inf, far +inf, always
  active), re-prepares the 4 rays in object space (``instance_ray``) and goes on at the instance's
  bottom root *without* a root clip, keeping the intervals; popping the exit entry re-prepares the
  world rays and pops again. A hit's prim is ``prim_base + prim(i)`` inside an instance.
* any-hit: the functional kernel stops a ray at its first hit (best_t = far = -inf at once); the
  engine keeps testing the leaf's remaining triangles closest-hit style and only at the end of the
  leaf sets best_t = far = -inf for every any-hit ray that has a hit (and the thread is done when
  every real lane is).
"""

from __future__ import annotations

import numpy as np

from rtecl import layouts as L

F32 = np.float32
INF = F32(np.inf)
NEG_INF = F32(-np.inf)
#: kernels/ray.h SLAB_FAR_GROW, and its reciprocal as the compiler folds it (float32 division).
GROW = F32(1.00000036)
SHRINK = F32(1.0) / GROW

REF_INNER, REF_TRIANGLE, REF_INSTANCE, REF_EXIT = 0, 1, 2, 3
KIND_NAMES = ("inner", "leaf", "instance", "exit")
INDEX_MASK = (1 << 30) - 1
LEAF_COUNT_BITS = 4
PACKET = 4


def make_ref(kind: int, index: int) -> int:
    return (kind << 30) | (index & INDEX_MASK)


def ref_kind(ref: int) -> int:
    return ref >> 30


def ref_index(ref: int) -> int:
    return ref & INDEX_MASK


def leaf_range_ref(first: int, count: int) -> int:
    """A BVH leaf ref of ``count`` triangles from ``first`` (trav.h MAKE_LEAF_RANGE)."""
    return make_ref(REF_TRIANGLE, (first << LEAF_COUNT_BITS) | (count - 1))


def _min(a, b):
    """OpenCL ``MIN`` of ray.h: a select, ``a < b ? a : b``."""
    return a if a < b else b


def _max(a, b):
    """OpenCL ``MAX`` of ray.h: ``a > b ? a : b``."""
    return a if a > b else b


def _bits_to_float(bits: int) -> F32:
    return np.array([bits & 0xFFFFFFFF], np.uint32).view(np.float32)[0]


def _float_bits(x) -> int:
    return int(np.array([x], np.float32).view(np.uint32)[0])


def grow_far(t):
    """ray.h grow_far: a far end moved outward by the rounding bound."""
    return t * (GROW if t > 0 else SHRINK)


def far_to_hit(far, t):
    """ray.h far_to_hit: the far end of an interval once a hit at t is known."""
    return _min(far, grow_far(t))


def hit_better(t, prim, best_t, best_prim) -> bool:
    """triangle.h hit_better: nearer first, equal t broken by the smaller file index (unsigned,
    so a miss's -1 loses to every index)."""
    return bool(t < best_t or (t == best_t and (prim & 0xFFFFFFFF) < (best_prim & 0xFFFFFFFF)))


def active(near, far) -> bool:
    """trav.h packet_active: some ray's interval is not empty."""
    return any(n <= f for n, f in zip(near, far))


class Prepared:
    """ray.h RayPre of one ray: origin, clamped reciprocal direction, and the watertight test's
    axes (kx, ky, kz) and shear constants (sx, sy, sz)."""

    __slots__ = ("org", "invd", "kx", "ky", "kz", "sx", "sy", "sz")

    def __init__(self, org, dir):
        self.org = [F32(x) for x in org]
        d = [F32(x) for x in dir]
        self.invd = [F32(1.0) / x if abs(x) > F32(1e-30) else F32(np.copysign(F32(1e30), x)) for x in d]
        ax, ay, az = (abs(x) for x in d)
        kz = 0 if (ax >= ay and ax >= az) else (1 if ay >= az else 2)
        kx = (kz + 1) % 3
        ky = (kx + 1) % 3
        if d[kz] < 0:
            kx, ky = ky, kx
        self.kx, self.ky, self.kz = kx, ky, kz
        self.sx = d[kx] / d[kz]
        self.sy = d[ky] / d[kz]
        self.sz = F32(1.0) / d[kz]


def ray_fields(ray):
    """(org[3], tmin, dir[3], tmax) as float32 from a RAY record or a float32 array of 8."""
    if isinstance(ray, np.void) or (isinstance(ray, np.ndarray) and ray.dtype.names):
        org, dr = np.asarray(ray["org"], F32), np.asarray(ray["dir"], F32)
        return list(org), F32(ray["tmin"]), list(dr), F32(ray["tmax"])
    r = np.asarray(ray, F32).reshape(8)
    return list(r[0:3]), r[3], list(r[4:7]), r[7]


def slab_clip(p: Prepared, a: int, lo, hi, near, far):
    """ray.h slab_clip: [near, far] clipped by the slab [lo, hi] along axis a."""
    t0 = (lo - p.org[a]) * p.invd[a]
    t1 = (hi - p.org[a]) * p.invd[a]
    tn, tf = _min(t0, t1), grow_far(_max(t0, t1))
    return _max(near, tn), _min(far, tf)


def box_clip(p: Prepared, lo, hi, near, far):
    """ray.h box_clip_g: clipped by the three slabs of a box, x, y, z in turn."""
    for a in range(3):
        near, far = slab_clip(p, a, lo[a], hi[a], near, far)
    return near, far


def vote(cond: bool) -> int:
    return 1 if cond else -1


def step_children(ref0, ref1, n0, f0, n1, f1, second_first):
    """trav.h step_children: (n, ref, near, far, pushed) of a two-child node."""
    h0, h1 = active(n0, f0), active(n1, f1)
    if h0 and h1:
        if second_first:
            return 2, ref1, n1, f1, [(ref0, n0, f0)]
        return 2, ref0, n0, f0, [(ref1, n1, f1)]
    if h0:
        return 1, ref0, n0, f0, []
    if h1:
        return 1, ref1, n1, f1, []
    return 0, None, None, None, []


def _quiet(method):
    """Run a float32 method with numpy's overflow/invalid warnings off (inf arithmetic is expected)."""
    def wrapped(*args, **kw):
        with np.errstate(all="ignore"):
            return method(*args, **kw)
    wrapped.__name__, wrapped.__doc__ = method.__name__, method.__doc__
    return wrapped


class Structure:
    """One built image (``rtecl.accel.AccelImage``): root, steps, pops, leaves, triangles and (two
    levels) instances, as the kernels compute them. ``ordered=False``: wide nodes enter children
    in slot order, as the functional any-hit kernel does (WIDE_ORDERED 0)."""

    def __init__(self, image, ordered: bool = True):
        self.image = image
        self.layout = L.Layout(int(image.layout))
        self.header = image.header
        self.nodes = image.nodes
        self.node_bytes = L.NODE_DTYPES[self.layout].itemsize
        self.node_offset = int(image.header["node_offset"])
        self.tri_offset = int(image.header["tri_offset"])
        self.vert_offset = int(image.header["vert_offset"])
        self.inst_offset = int(image.header["inst_offset"])
        self.indexed = int(image.header["vertex_layout"]) == int(L.VertexLayout.INDEXED)
        self.two_level = len(image.instances) > 0
        self.max_children = L.MAX_CHILDREN[self.layout]
        self.ordered = ordered
        self.scene_lo = [F32(x) for x in image.header["lo"]]
        self.scene_hi = [F32(x) for x in image.header["hi"]]
        self._step = {L.Layout.BKD: self._step_bkd, L.Layout.BKD16: self._step_bkd16,
                      L.Layout.NBVH: self._step_nbvh, L.Layout.CBVH: self._step_cbvh,
                      L.Layout.BVH4: self._step_bvh4, L.Layout.CWBVH: self._step_cwbvh}[self.layout]
        self._decode_triangles(image)
        self.instances = [(np.asarray(inst["rows"], F32), int(inst["root"]), int(inst["prim_base"]))
                          for inst in image.instances]

    # -- memory -------------------------------------------------------------------------------

    def _decode_triangles(self, image):
        """Each triangle record's three vertices (float32 lists) and file index, and the byte
        addresses of its fetches."""
        tris = image.triangles
        if self.indexed:
            verts = np.asarray(image.vertices["p"], F32)
            self._tri_vidx = [tuple(int(k) for k in r) for r in tris["v"]]
            self._tri_verts = [[list(verts[k]) for k in v] for v in self._tri_vidx]
        else:
            self._tri_verts = [[list(np.asarray(t[f], F32)) for f in ("v0", "v1", "v2")] for t in tris]
        self._tri_prim = [int(p) for p in tris["prim"]]

    def node_addr(self, ref: int) -> int:
        """Byte address of inner node ``ref`` in the image (what fetch_node requests from)."""
        return self.node_offset + ref_index(ref) * self.node_bytes

    def index_addr(self, i: int) -> int:
        """Vertex layout INDEXED: byte address of triangle record i's 16 B TriIndex record."""
        return self.tri_offset + i * L.TRI_INDEX.itemsize

    def vertex_addrs(self, i: int) -> tuple[int, int, int]:
        """The three 16 B vertex fetch addresses of triangle record i (vertices.h)."""
        if self.indexed:
            return tuple(self.vert_offset + k * L.VERTEX.itemsize for k in self._tri_vidx[i])
        base = self.tri_offset + i * L.TRIANGLE.itemsize
        return base, base + 16, base + 32

    def instance_addrs(self, index: int) -> tuple[int, int, int]:
        """The three 16 B matrix-row fetches of INSTANCE ``index``."""
        base = self.inst_offset + index * L.INSTANCE.itemsize
        return base, base + 16, base + 32

    # -- refs and rays ------------------------------------------------------------------------

    @staticmethod
    def kind(ref: int) -> str:
        """'inner', 'leaf', 'instance' or 'exit' (REF_KIND)."""
        return KIND_NAMES[ref_kind(ref)]

    @_quiet
    def prepare(self, ray) -> Prepared:
        """ray_prepare of a ray (a RAY record or a float32 array of 8)."""
        org, _, dr, _ = ray_fields(ray)
        return Prepared(org, dr)

    @_quiet
    def root(self, pre, near, far):
        """accel_root: (root ref, near, far) with the rays clipped to the scene box where the
        structure does (B-KD trees, child BVH)."""
        near, far = [F32(x) for x in near], [F32(x) for x in far]
        root = int(self.header["root"])
        if self.layout in (L.Layout.BKD, L.Layout.BKD16, L.Layout.CBVH):
            for i, p in enumerate(pre):
                near[i], far[i] = box_clip(p, self.scene_lo, self.scene_hi, near[i], far[i])
        if self.layout in (L.Layout.BKD, L.Layout.BKD16):
            return root, near, far  # the header holds a NodeRef
        return make_ref(REF_INNER, root), near, far

    def leaf(self, ref: int) -> tuple[int, int]:
        """accel_leaf: (first triangle record, count)."""
        if self.layout in (L.Layout.BKD, L.Layout.BKD16):
            return ref_index(ref), 1
        index = ref_index(ref)
        return index >> LEAF_COUNT_BITS, (index & ((1 << LEAF_COUNT_BITS) - 1)) + 1

    def prim(self, i: int) -> int:
        """tri_load: the file triangle index of triangle record i (before an instance's base)."""
        return self._tri_prim[i]

    # -- traversal ----------------------------------------------------------------------------

    @_quiet
    def step(self, pre, ref, near, far):
        """accel_step at inner node ``ref``: (n_children, next ref, near, far, pushed)."""
        return self._step(pre, self.nodes[ref_index(ref)], [F32(x) for x in near], [F32(x) for x in far])

    @_quiet
    def pop(self, stack: list, best_t):
        """trav.h stack_pop: pops entries, each far end clipped to the ray's best hit, until one
        has an active ray. Returns (found, ref, near, far, depth), depth = len(stack) after."""
        while stack:
            ref, n, f = stack.pop()
            f = [far_to_hit(f[i], best_t[i]) for i in range(len(f))]
            if active(n, f):
                return True, ref, list(n), f, len(stack)
        return False, None, None, None, 0

    @staticmethod
    def exit_entry(packet: int = PACKET):
        """trav.h exit_entry: marks where a bottom tree's traversal ends (always active)."""
        return make_ref(REF_EXIT, 0), [NEG_INF] * packet, [INF] * packet

    def instance(self, ref: int):
        """An instance ref: (row addresses[3], bottom root ref, prim_base, instance index)."""
        index = ref_index(ref)
        _, root, base = self.instances[index]
        return self.instance_addrs(index), root, base, index

    @_quiet
    def instance_ray(self, index: int, ray):
        """trav.h instance_ray: the world ray in instance ``index``'s object space, as a float32
        array of 8 (origin, tmin, direction, tmax; t carries over unchanged)."""
        rows = self.instances[index][0]
        org, tmin, dr, tmax = ray_fields(ray)
        out = np.zeros(8, F32)
        for a in range(3):
            r = rows[a]
            out[a] = ((r[0] * org[0] + r[1] * org[1]) + r[2] * org[2]) + r[3]
            out[4 + a] = (r[0] * dr[0] + r[1] * dr[1]) + r[2] * dr[2]
        out[3], out[7] = tmin, tmax
        return out

    @_quiet
    def triangle(self, p: Prepared, i: int, tmin, tmax):
        """triangle.h triangle_test of one prepared ray against triangle record i within
        [tmin, tmax]: (hit, t, u, v)."""
        v0, v1, v2 = self._tri_verts[i]
        kx, ky, kz = p.kx, p.ky, p.kz
        ox, oy, oz = p.org[kx], p.org[ky], p.org[kz]
        Az, Bz, Cz = v0[kz] - oz, v1[kz] - oz, v2[kz] - oz
        ax, ay = (v0[kx] - ox) - p.sx * Az, (v0[ky] - oy) - p.sy * Az
        bx, by = (v1[kx] - ox) - p.sx * Bz, (v1[ky] - oy) - p.sy * Bz
        cx, cy = (v2[kx] - ox) - p.sx * Cz, (v2[ky] - oy) - p.sy * Cz
        U = cx * by - cy * bx
        V = ax * cy - ay * cx
        W = bx * ay - by * ax
        if U == 0 or V == 0 or W == 0:  # where float rounding could open a crack: in double
            U = F32(float(cx) * float(by) - float(cy) * float(bx))
            V = F32(float(ax) * float(cy) - float(ay) * float(cx))
            W = F32(float(bx) * float(ay) - float(by) * float(ax))
        if (U < 0 or V < 0 or W < 0) and (U > 0 or V > 0 or W > 0):
            return False, None, None, None
        det = (U + V) + W
        if det == 0:
            return False, None, None, None
        T = (U * (p.sz * Az) + V * (p.sz * Bz)) + W * (p.sz * Cz)
        rcp = F32(1.0) / det
        th = T * rcp
        if not (th >= tmin and th <= tmax):
            return False, None, None, None
        return True, th, V * rcp, W * rcp

    # -- the steps of each layout -------------------------------------------------------------

    def _bkd_step(self, pre, axis, b, child, near, far):
        """bkd_step.h: both children's intervals along ``axis``, the nearer child first."""
        n0, f0, n1, f1 = list(near), list(far), list(near), list(far)
        votes = 0
        for i, p in enumerate(pre):
            if near[i] <= far[i]:
                n0[i], f0[i] = slab_clip(p, axis, b[0], b[1], near[i], far[i])
                n1[i], f1[i] = slab_clip(p, axis, b[2], b[3], near[i], far[i])
                votes += vote(p.invd[axis] < 0)
        return step_children(child[0], child[1], n0, f0, n1, f1, votes > 0)

    def _step_bkd(self, pre, node, near, far):
        b = [F32(x) for x in node["bounds"]]
        return self._bkd_step(pre, int(node["axis"]), b, [int(c) for c in node["child"]], near, far)

    def _step_bkd16(self, pre, node, near, far):
        frame = int(node["frame"])
        base = _bits_to_float(frame & L.Bkd16Frame.BASE_MASK)
        step = _bits_to_float((frame & 0xFF) << 23)
        b = [base + F32(int(q)) * step for q in node["q"]]
        return self._bkd_step(pre, (frame >> 8) & 3, b, [int(c) for c in node["child"]], near, far)

    def _step_nbvh(self, pre, node, near, far):
        """nbvh.h: the node's own box; a leaf or instance is entered, an inner node gives both
        children (siblings index, index + 1) with the clipped interval."""
        meta, index = int(node["meta"]), int(node["index"])
        count = meta >> 2
        instance = count == 0 and (meta & 3) == L.NbvhMeta.INSTANCE_AXIS
        axis = 0 if (count or instance) else meta & 3
        lo, hi = [F32(x) for x in node["lo"]], [F32(x) for x in node["hi"]]
        votes = 0
        for i, p in enumerate(pre):
            if near[i] <= far[i]:
                near[i], far[i] = box_clip(p, lo, hi, near[i], far[i])
                votes += vote(p.invd[axis] < 0)
        if not active(near, far):
            return 0, None, None, None, []
        if count or instance:
            leaf = make_ref(REF_INSTANCE, index) if instance else leaf_range_ref(index, count)
            return 1, leaf, near, far, []
        first = index + (votes > 0)
        second = index + (votes <= 0)
        return 2, make_ref(REF_INNER, first), near, far, [(make_ref(REF_INNER, second), list(near), list(far))]

    @staticmethod
    def _cbvh_child_ref(ref, count):
        if count == L.CBVH_INSTANCE:
            return make_ref(REF_INSTANCE, ref)
        return leaf_range_ref(ref, count) if count else make_ref(REF_INNER, ref)

    def _step_cbvh(self, pre, node, near, far):
        """cbvh.h: both children's boxes; votes of the rays entering both: child 1 nearer."""
        empty1 = int(node["count1"]) == 0 and int(node["ref1"]) == 0
        boxes = [([F32(x) for x in node[f"lo{c}"]], [F32(x) for x in node[f"hi{c}"]]) for c in (0, 1)]
        n0, f0, n1, f1 = list(near), list(far), list(near), list(far)
        votes = 0
        for i, p in enumerate(pre):
            if near[i] <= far[i]:
                n0[i], f0[i] = box_clip(p, boxes[0][0], boxes[0][1], near[i], far[i])
                n1[i], f1[i] = box_clip(p, boxes[1][0], boxes[1][1], near[i], far[i])
                if empty1:
                    n1[i], f1[i] = INF, NEG_INF
                if n0[i] <= f0[i] and n1[i] <= f1[i]:
                    votes += vote(n1[i] < n0[i])
        ref0 = self._cbvh_child_ref(int(node["ref0"]), int(node["count0"]))
        ref1 = self._cbvh_child_ref(int(node["ref1"]), int(node["count1"]))
        return step_children(ref0, ref1, n0, f0, n1, f1, votes > 0)

    def _wide_intervals(self, pre, lo, hi, near, far):
        """Each ray's interval in each child box (lo[a][c], hi[a][c]): the wide nodes' vector slab
        test, lane by lane. Computed for every ray, active or not."""
        m = len(lo[0])
        cn, cf = [], []
        for i, p in enumerate(pre):
            tn, tf = [near[i]] * m, [INF] * m
            for a in range(3):
                o, d = p.org[a], p.invd[a]
                for c in range(m):
                    t0 = (lo[a][c] - o) * d
                    t1 = (hi[a][c] - o) * d
                    tn[c] = _max(tn[c], _min(t0, t1))
                    tf[c] = _min(tf[c], _max(t0, t1))
            cn.append(tn)
            cf.append([_min(far[i], tf[c] * GROW) for c in range(m)])
        return cn, cf

    @staticmethod
    def _wide_entered(cn, cf, valid):
        """The slots (ascending) that some ray enters, among the valid ones."""
        return [c for c in range(len(valid)) if valid[c] and any(n[c] <= f[c] for n, f in zip(cn, cf))]

    @staticmethod
    def _wide_key(cn, cf, c):
        """wide.h wide_key: the nearest entry among the rays that enter child c."""
        k = INF
        for n, f in zip(cn, cf):
            if n[c] <= f[c]:
                k = _min(k, n[c])
        return k

    def _wide_order(self, cn, cf, entered):
        """wide.h wide_children's visiting order of the entered slots: the pushed ones in push
        order, then the one entered. WIDE_ORDERED (closest hit, the engine): by descending key,
        an equal key after the lower slots, so the nearest is entered and, of equal keys, the
        highest slot. The kernel's shortcut for two children (enter c1 if key(c1) <= key(c0))
        gives the same order; keys are never NaN. Slot order (the functional any-hit kernel,
        ``ordered=False``): the lower slots pushed lowest first, the highest entered."""
        if not self.ordered:
            return list(entered)
        order, keys = [], []
        for c in entered:  # insertion sort, as the kernel does it
            k = self._wide_key(cn, cf, c)
            j = len(order)
            while j > 0 and keys[j - 1] < k:
                j -= 1
            order.insert(j, c)
            keys.insert(j, k)
        return order

    def _wide_children(self, cn, cf, entered, refs):
        """wide.h wide_children: (n, ref, near, far, pushed) of the entered slots, the last of
        ``_wide_order`` entered, the others pushed in order."""
        order = self._wide_order(cn, cf, entered)
        if not order:
            return 0, None, None, None, []

        def take(c):
            return refs[c], [n[c] for n in cn], [f[c] for f in cf]

        ref, near, far = take(order[-1])
        return len(order), ref, near, far, [take(c) for c in order[:-1]]

    def _step_bvh4(self, pre, node, near, far):
        """bvh4.h: four float boxes; an empty slot (ref 0) is masked out."""
        lo = [[F32(x) for x in row] for row in node["lo"]]
        hi = [[F32(x) for x in row] for row in node["hi"]]
        refs = [int(r) for r in node["child"]]
        cn, cf = self._wide_intervals(pre, lo, hi, near, far)
        return self._wide_children(cn, cf, self._wide_entered(cn, cf, [r != 0 for r in refs]), refs)

    def _step_cwbvh(self, pre, node, near, far):
        """cwbvh.h: 8-bit boxes decoded against the node's origin and power-of-two steps; an
        empty slot (meta 0) is masked out."""
        lo, hi = [], []
        for a in range(3):
            org = F32(node["p"][a])
            step = _bits_to_float(int(node["e"][a]) << 23)
            lo.append([org + F32(int(q)) * step for q in node["qlo"][a]])
            hi.append([org + F32(int(q)) * step for q in node["qhi"][a]])
        meta = [int(m) for m in node["meta"]]
        cn, cf = self._wide_intervals(pre, lo, hi, near, far)
        entered = self._wide_entered(cn, cf, [m != 0 for m in meta])
        imask, child_base, tri_base = int(node["imask"]), int(node["child_base"]), int(node["tri_base"])
        refs = [0] * 8
        for c in entered:
            if (imask >> c) & 1:
                refs[c] = make_ref(REF_INNER, child_base + bin(imask & ((1 << c) - 1)).count("1"))
            elif meta[c] >> 5 == 0b010:
                refs[c] = make_ref(REF_INSTANCE, tri_base + (meta[c] & 31))
            else:
                refs[c] = leaf_range_ref(tri_base + (meta[c] & 31), bin(meta[c] >> 5).count("1"))
        return self._wide_children(cn, cf, entered, refs)
