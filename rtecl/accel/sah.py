"""Level-synchronous binned-SAH partitioning shared by the B-KD tree and both BVH builders.

All nodes of one tree level are split at once with whole-array numpy operations: triangles are
binned by centroid per (node, bin) for each axis, the boxes of the non-empty bins are reduced
with ``np.maximum.at`` over order-preserving integer keys and swept with segmented running
minima, and every node's triangles are partitioned stably inside its range of the permutation
``order``, so that the leaves end up in depth-first left-to-right order. Python loops run once
per level, never per node or triangle.

Nodes of one level split independently, so a large build cuts a level into contiguous parts of
about equal triangle counts and grows each part's subtrees in a forked process of its own
(``RTECL_BUILD_PROCESSES``); the parts' levels are concatenated back, the same tree as in one
process.

The builders differ only in their ``CostModel``: which box a child is charged with (its own box
for a BVH; for the B-KD tree the parent's effective box clipped along the split axis, because
its traversal clips rays along that one axis only) and how large a leaf may be.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rtecl.accel import forked
from rtecl.accel.sah_parts import FORK_MIN_TRIANGLES, build_processes, grow
from rtecl.errors import InputError
from rtecl.hostmem import keep_host_memory


@dataclasses.dataclass(frozen=True)
class CostModel:
    """How the partitioner charges a split and when it stops.

    ``effective_boxes``: charge a child with the parent's effective box whose split axis is
    clamped to the child's interval (B-KD) instead of the child's own box (BVH).
    ``max_leaf_size``: nodes with more triangles are always split; smaller ones become leaves when
    the SAH says splitting does not pay (pbrt's rule). The root is split whenever it holds two or
    more triangles, so that a child BVH always has an inner root node.
    """

    effective_boxes: bool
    max_leaf_size: int
    traversal_cost: float
    intersection_cost: float
    #: which candidate a node takes (BuildParams.split): the cheapest, or the one nearest the
    #: middle of its centroid bounds along their longest axis; ``best`` is its SAH cost either way
    split: str = "sah"

    def charged(self, axis, parent_lo, parent_hi, lo, hi):
        """The boxes (lo, hi) that the SAH charges children with own boxes (lo, hi) split along
        ``axis`` (one per child)."""
        if not self.effective_boxes:
            return lo, hi
        rows = np.arange(len(lo))
        clo, chi = parent_lo.copy(), parent_hi.copy()
        clo[rows, axis] = np.maximum(lo[rows, axis], parent_lo[rows, axis])
        chi[rows, axis] = np.minimum(hi[rows, axis], parent_hi[rows, axis])
        return clo, chi


@dataclasses.dataclass(frozen=True)
class Tree:
    """A binary tree over a triangle permutation; nodes are numbered level by level (root 0).

    Per node: ``left``/``right`` child ids (-1 for a leaf; siblings have adjacent ids), the range
    ``first``..``first+count`` of ``order`` holding its triangles, its own exact float32 box
    ``lo``/``hi``, the box ``elo``/``ehi`` the cost model charged it with, its split ``axis``
    (0 for leaves) and ``depth`` (root 0). ``order`` lists scene triangle rows in leaf order.
    Level d holds the nodes ``level_start[d]`` .. ``level_start[d+1]``.
    """

    order: np.ndarray
    left: np.ndarray
    right: np.ndarray
    first: np.ndarray
    count: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    elo: np.ndarray
    ehi: np.ndarray
    axis: np.ndarray
    depth: np.ndarray
    level_start: np.ndarray

    @property
    def is_leaf(self) -> np.ndarray:
        return self.left < 0

    @property
    def levels(self) -> int:
        """Tree levels, the leaf level included: 1 + the deepest leaf's depth."""
        return len(self.level_start) - 1

    def _level_inner(self, d: int) -> np.ndarray:
        ids = np.arange(self.level_start[d], self.level_start[d + 1])
        return ids[self.left[ids] >= 0]

    def subtree_sizes(self, counted: np.ndarray) -> np.ndarray:
        """Per node, how many ``counted`` nodes its subtree holds (itself included)."""
        size = counted.astype(np.int64)
        for d in range(self.levels - 1, -1, -1):
            p = self._level_inner(d)
            size[p] += size[self.left[p]] + size[self.right[p]]
        return size

    def preorder(self, counted: np.ndarray) -> np.ndarray:
        """Depth-first preorder index of each ``counted`` node among the counted ones (else -1).

        The counted nodes must be closed under parents (inner nodes, or all nodes).
        """
        size = self.subtree_sizes(counted)
        idx = np.zeros(len(size), np.int64)
        for d in range(self.levels - 1):
            p = self._level_inner(d)
            idx[self.left[p]] = idx[p] + 1
            idx[self.right[p]] = idx[p] + 1 + size[self.left[p]]
        return np.where(counted, idx, -1)

    def pair_preorder(self) -> np.ndarray:
        """Preorder index of every node where both children of a node are placed together.

        Visiting a node allocates its two children side by side, so the node BVH finds its second
        child at first child + 1 and a root-to-leaf path still runs forward through memory.
        """
        size = self.subtree_sizes(np.ones(len(self.left), bool))
        idx = np.zeros(len(size), np.int64)
        base = np.ones(len(size), np.int64)  # where a node's pair of children goes
        for d in range(self.levels - 1):
            p = self._level_inner(d)
            lc, rc = self.left[p], self.right[p]
            idx[lc] = base[p]
            idx[rc] = base[p] + 1
            base[lc] = base[p] + 2
            base[rc] = base[lc] + size[lc] - 1
        return idx

    def sah_cost(self, model: CostModel) -> float:
        """Standard SAH of the tree with charged boxes, relative to the root's area."""
        area = surface_area(self.elo, self.ehi)
        weight = np.where(
            self.is_leaf, model.intersection_cost * self.count, model.traversal_cost
        )
        return float(np.sum(weight * area) / area[0]) if area[0] > 0 else float(np.sum(weight))


def surface_area(lo, hi) -> np.ndarray:
    """Surface areas of boxes (float64; empty boxes give inf or nan, the callers mask them)."""
    d = np.asarray(hi, np.float64) - lo
    return _area(d[:, 0], d[:, 1], d[:, 2])


def build_tree(triangles: np.ndarray, model: CostModel, bins: int, on_level=None,
               processes: int | None = None) -> Tree:
    """Partition float32 triangles (T, 3, 3) into a binned-SAH tree under ``model``.

    ``on_level(n)`` is called after each level with the number of triangles that reached a leaf
    in it. Terminates on any input: a node whose centroids all coincide is split at the middle of
    its range, so every split leaves both children non-empty.

    ``processes`` (default ``build_processes()``): once a level's nodes can be cut into that
    many contiguous parts of about equal triangle counts, each part's subtrees are grown in a
    forked process of its own (nodes of a level split independently); the tree is the same
    for any number of processes.
    """
    n_tris = len(triangles)
    if n_tris == 0:
        raise InputError("scene has no triangles to build an acceleration structure over")
    prims = _Prims.of(triangles)
    order = np.arange(n_tris, dtype=np.int64)
    lo0, hi0 = prims.lo.min(axis=0, keepdims=True), prims.hi.max(axis=0, keepdims=True)
    front = _Front(dict(first=np.zeros(1, np.int64), count=np.array([n_tris]), lo=lo0, hi=hi0,
                        elo=lo0, ehi=hi0), 0, np.arange(n_tris) if n_tris >= 2 else np.zeros(0, np.int64))
    # Each level makes and drops arrays of a few MB: kept for reuse, not faulted in anew.
    keep_host_memory()
    processes = processes or build_processes()
    if n_tris < FORK_MIN_TRIANGLES or not forked.available():
        processes = 1
    return _tree(order, grow(_split_level, prims, model, bins, front, order, on_level, processes))


@dataclasses.dataclass(frozen=True)
class _Prims:
    """Per-triangle inputs of the partitioner, each lane contiguous so that a level gathers it
    with one ``np.take``: own box, the box as [lo, -hi] rows (one minimum reduction gives a
    box), its ``_min_keys`` lanes (6, T) and the box centroids' lanes (3, T)."""

    lo: np.ndarray
    hi: np.ndarray
    packed: np.ndarray
    keys: np.ndarray
    cent: np.ndarray

    @staticmethod
    def of(triangles: np.ndarray) -> "_Prims":
        # The corners' reduction written out: the same operations in the same order as
        # min(axis=1), which runs 3-element inner loops and takes 4x as long.
        v0, v1, v2 = triangles[:, 0], triangles[:, 1], triangles[:, 2]
        lo, hi = np.minimum(np.minimum(v0, v1), v2), np.maximum(np.maximum(v0, v1), v2)
        packed = np.concatenate([lo, -hi], axis=1)
        keys = np.ascontiguousarray(_min_keys(packed).T)
        cent = np.ascontiguousarray(((lo + hi) * np.float32(0.5)).T)
        return _Prims(lo, hi, packed, keys, cent)


@dataclasses.dataclass(frozen=True)
class _Front:
    """The nodes of one level before they are split: per node ``first``, ``count``, ``lo``,
    ``hi``, ``elo``, ``ehi`` (``Tree``'s fields), the level's depth, and ``tri``: the triangles of
    its nodes of two or more triangles, node by node in their ``order`` order."""

    nodes: dict
    depth: int
    tri: np.ndarray


def _split_level(prims: _Prims, model: CostModel, bins: int, front: _Front, order: np.ndarray):
    """Split the nodes of ``front``: (the level's finished nodes, the next level's front or
    None). Writes the triangles of the level's leaves into ``order``.

    A finished level's ``left``/``right`` number children within the next level (2k, 2k + 1 for
    its k-th split node); ``_tree`` makes them node ids.
    """
    nodes, tri = front.nodes, front.tri
    first, count = nodes["first"], nodes["count"]
    m = len(count)
    lvl = {**nodes, "depth": np.full(m, front.depth), "axis": np.zeros(m, np.int8),
           "left": np.full(m, -1, np.int64), "right": np.full(m, -1, np.int64)}
    open_ = np.flatnonzero(count >= 2)
    if open_.size == 0:
        return lvl, None
    cnt = count[open_]
    seg = np.repeat(np.arange(open_.size), cnt)
    seg_start = _excl_cumsum(cnt)
    elo, ehi = nodes["elo"][open_], nodes["ehi"][open_]
    best, axis, best_key, tri_keys = _best_splits(tri, seg_start, cnt, elo, ehi, prims, model, bins)
    valid = np.isfinite(best)
    area = surface_area(elo, ehi)
    make_leaf = (
        (cnt <= model.max_leaf_size) & (front.depth > 0)
        & (~valid | (model.intersection_cost * cnt * area
                     <= model.traversal_cost * area + model.intersection_cost * best))
    )
    # No SAH split exists only when all centroids coincide: any axis is as good, take the
    # longest side of the node's box.
    extent = nodes["hi"][open_] - nodes["lo"][open_]
    axis = np.where(valid, axis, np.argmax(extent, axis=1))
    lvl["axis"][open_] = axis
    split = ~make_leaf
    # Leaf nodes keep the order their parent's partition left their triangles in.
    if make_leaf.any():
        done = np.repeat(make_leaf, cnt)
        order[(np.repeat(first[open_] - seg_start, cnt) + np.arange(tri.size))[done]] = tri[done]
    if not split.any():
        return lvl, None

    # Partition the triangles of split nodes inside their ranges, stably: left child first.
    side = np.take(tri_keys, axis[seg] * tri.size + np.arange(tri.size))
    goes_left = side <= best_key[seg]
    if not valid.all():  # the coinciding-centroid nodes split at the middle of their range
        median = ~valid[seg]
        rank = np.arange(tri.size) - seg_start[seg]
        goes_left[median] = (rank < cnt[seg] // 2)[median]
    ks = np.flatnonzero(split)
    if ks.size < open_.size:
        keep = split[seg]
        tri, goes_left = tri[keep], goes_left[keep]
    half = 2 * np.repeat(np.arange(ks.size), cnt[ks]) + ~goes_left
    tri = tri[np.argsort(half, kind="stable")]
    c_count = np.bincount(half, minlength=2 * ks.size)
    node_first = first[open_[ks]]
    c_first = np.stack([node_first, node_first + c_count[0::2]], axis=1).reshape(-1)

    # Children of the k-th split node are the next level's nodes 2k (left) and 2k + 1 (right).
    parents = open_[ks]
    lvl["left"][parents] = 2 * np.arange(ks.size)
    lvl["right"][parents] = lvl["left"][parents] + 1
    box = np.minimum.reduceat(np.take(prims.packed, tri, axis=0), _excl_cumsum(c_count), axis=0)
    c_lo, c_hi = box[:, :3], -box[:, 3:]
    c_elo, c_ehi = model.charged(np.repeat(axis[ks], 2), np.repeat(nodes["elo"][parents], 2, axis=0),
                                 np.repeat(nodes["ehi"][parents], 2, axis=0), c_lo, c_hi)
    single = c_count == 1
    if single.any():
        alone = np.repeat(single, c_count)
        order[c_first[single]] = tri[alone]
        tri = tri[~alone]
    children = dict(first=c_first, count=c_count, lo=c_lo, hi=c_hi, elo=c_elo, ehi=c_ehi)
    return lvl, _Front(children, front.depth + 1, tri)


def _tree(order: np.ndarray, levels: list[list[dict]]) -> Tree:
    """The Tree of finished levels (``_grow``): child numbers become node ids."""
    sizes = [sum(len(p["count"]) for p in lv) for lv in levels]
    level_start = _excl_cumsum(np.array(sizes), total=True)
    pieces = [p for lv in levels for p in lv]
    cat = {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}
    for side in ("left", "right"):
        kids = cat[side]
        inner = kids >= 0
        kids[inner] += level_start[cat["depth"][inner] + 1]
    return Tree(order=order, left=cat["left"], right=cat["right"], first=cat["first"],
                count=cat["count"], lo=cat["lo"], hi=cat["hi"], elo=cat["elo"], ehi=cat["ehi"],
                axis=cat["axis"], depth=cat["depth"], level_start=level_start)


def _best_splits(tri, seg_start, cnt, elo, ehi, prims: _Prims, model: CostModel, bins: int):
    """Best binned-SAH split of every open node over all three axes.

    Returns per node the charged cost sum A(L)*n(L) + A(R)*n(R) (inf where no split exists),
    the axis, the last bin of the left child, and every triangle's bin per axis (3, n); bins are
    numbered across the level (a node's bins follow the previous node's), so one comparison with
    the node's last left bin sorts a triangle. A node of n triangles gets min(bins, n) bins, so
    a level never holds more bins than triangles however many small nodes it has.
    """
    c = np.take(prims.cent, tri, axis=1)
    # Bins depend on these extremes' values only (a -0.0 for a 0.0 bins alike), so they may be
    # reduced lane by lane; the children's boxes, which the tree keeps, are reduced row by row.
    cmin = np.minimum.reduceat(c, seg_start, axis=1).astype(np.float64)
    cext = np.maximum.reduceat(c, seg_start, axis=1) - cmin
    nb = np.minimum(cnt, bins)
    boff = _excl_cumsum(nb)
    n_bins = int(nb.sum())
    bseg = np.repeat(np.arange(cnt.size), nb)
    box = np.take(prims.keys, tri, axis=1)  # (6, n): a lane per row
    charge = _Charge(model, elo, ehi)
    tri_first_bin = np.repeat(boff, cnt)
    tri_last_bin = np.repeat(boff + nb - 1, cnt)
    best = np.full(cnt.size, np.inf)
    chosen = np.full(cnt.size, np.inf)  # the chosen candidate's selection key
    longest = np.argmax(cext, axis=0)
    best_axis = np.zeros(cnt.size, np.int64)
    best_key = np.zeros(cnt.size, np.int64)
    tri_keys = np.empty((3, tri.size), np.int64)
    for a in range(3):
        scale = np.divide(nb, cext[a], out=np.zeros(cnt.size), where=cext[a] > 0)
        t = c[a] - np.repeat(cmin[a], cnt)
        t *= np.repeat(scale, cnt)
        key = tri_keys[a]
        np.copyto(key, t, casting="unsafe")  # truncation, as astype
        key += tri_first_bin
        np.minimum(key, tri_last_bin, out=key)
        n_in = np.bincount(key, minlength=n_bins)
        # Only the non-empty bins are candidates (most deep bins are empty): an empty bin's
        # candidate has the very boxes and counts of the previous non-empty bin's in its node,
        # or none on its left, so it never is a node's first cheapest.
        used = np.flatnonzero(n_in)
        seg = bseg[used]
        # Only the lanes that the charged box takes from the child's own box: its axis' pair
        # when the cost model charges effective boxes, else all six.
        lanes = (a, a + 3) if model.effective_boxes else tuple(range(6))
        bin_keys = np.zeros((len(lanes), used.size), np.uint32)
        used_key = (np.cumsum(n_in > 0) - 1)[key]
        for row, lane in zip(bin_keys, lanes):
            np.maximum.at(row, used_key, box[lane])
        n_left = np.cumsum(n_in[used]) - seg_start[seg]
        n_right = cnt[seg] - n_left
        with np.errstate(invalid="ignore", over="ignore"):
            area_l = charge.areas(a, seg, _sweep(bin_keys, seg, False))
            # Candidate j puts bins ..j left and j+1.. right: the right box of j is the suffix
            # at j + 1 (the last bin's is masked below).
            area_r = np.empty(used.size)
            area_r[:-1] = charge.areas(a, seg, _sweep(bin_keys, seg, True))[1:]
            area_r[-1] = np.inf
            cost = area_l * n_left + area_r * n_right
        cost[n_right == 0] = np.inf  # a node's last bin: every used bin has a triangle on its left
        if model.split == "sah":
            select = cost
        else:
            # Bins are equal slices of the centroid range: the candidate whose left bins are
            # nearest half of them cuts nearest the middle.
            select = np.where(np.isfinite(cost) & (longest[seg] == a),
                              np.abs(used - boff[seg] + 1 - nb[seg] / 2), np.inf)
        starts = np.searchsorted(used, boff)
        node_best = np.minimum.reduceat(select, starts)
        first_best = np.minimum.reduceat(
            np.where(select == node_best[seg], np.arange(used.size), used.size), starts
        )
        better = node_best < chosen
        chosen[better] = node_best[better]
        best[better] = cost[first_best[better]]
        best_axis[better] = a
        best_key[better] = used[first_best[better]]
    return best, best_axis, best_key, tri_keys


def _sweep(bin_keys: np.ndarray, seg: np.ndarray, backward: bool) -> np.ndarray:
    """Per lane of ``bin_keys`` (k, B) from ``_min_keys``, the running minimum within each run of
    the nondecreasing ``seg`` (a node's bins), from its first bin (or, ``backward``, its last) up
    to every bin, as float32.

    numpy has no segmented accumulate: segment numbers above the 32 key bits let one
    ``maximum.accumulate`` restart per segment; backward they count down the segments.
    """
    high = (seg[-1] - seg) if backward else seg
    acc = (high.astype(np.uint64) << np.uint64(32)) | bin_keys
    run = acc[:, ::-1] if backward else acc
    np.maximum.accumulate(run, axis=1, out=run)
    return _from_min_keys(acc.astype(np.uint32))  # the cast keeps the low 32 bits


class _Charge:
    """The surface areas that a cost model charges children of one level's nodes with."""

    def __init__(self, model: CostModel, elo, ehi):
        self.model, self.elo, self.ehi = model, elo, ehi
        self._extent = None

    def areas(self, axis: int, seg: np.ndarray, swept: np.ndarray) -> np.ndarray:
        """Surface areas (float64) of the swept boxes of children split along ``axis`` of the
        nodes ``seg``; ``swept`` holds the [lo, -hi] lanes of the child's own box that the model
        charges: all six, or for effective boxes the axis' two."""
        if not self.model.effective_boxes:
            lo, hi = swept[:3], -swept[3:]
            return _area(*(hi[k].astype(np.float64) - lo[k] for k in range(3)))
        # The charged box is the parent's, clipped along the axis to the child's interval.
        lo = np.maximum(swept[0], self.elo[:, axis][seg])
        hi = np.minimum(-swept[1], self.ehi[:, axis][seg])
        if self._extent is None:
            self._extent = np.ascontiguousarray((np.asarray(self.ehi, np.float64) - self.elo).T)
        d = [hi.astype(np.float64) - lo if k == axis else self._extent[k][seg] for k in range(3)]
        return _area(*d)


def _area(dx, dy, dz):
    """Surface area of boxes from their extents, in the one order of operations every caller
    shares (the partitioner compares areas computed in different places exactly)."""
    return 2.0 * (dx * dy + dy * dz + dz * dx)


def _min_keys(v: np.ndarray) -> np.ndarray:
    """float32 -> uint32 that is larger where the float is smaller (exact)."""
    b = v.view(np.uint32)
    # IEEE sign-magnitude to an order-preserving code: flip all bits of negatives, the sign of
    # positives; then complement so that the minimum becomes a maximum.
    sortable = b ^ ((np.uint32(0) - (b >> np.uint32(31))) | np.uint32(0x80000000))
    return ~sortable


def _from_min_keys(k: np.ndarray) -> np.ndarray:
    """Inverse of ``_min_keys`` on uint32 keys; key 0 (an empty bin) gives nan, callers mask it."""
    # A key below 2**31 is a float of sign 0 with its 31 low bits flipped; above, the float itself.
    flip = k >> np.uint32(31)
    flip -= np.uint32(1)
    flip &= np.uint32(0x7FFFFFFF)
    flip ^= k
    return flip.view(np.float32)


def _excl_cumsum(a: np.ndarray, total: bool = False) -> np.ndarray:
    """Exclusive prefix sums (int64); with ``total`` the grand total is appended."""
    out = np.zeros(len(a) + 1, np.int64)
    np.cumsum(a, out=out[1:])
    return out if total else out[:-1]
