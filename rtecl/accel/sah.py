"""Level-synchronous binned-SAH partitioning shared by the B-KD tree and both BVH builders.

All nodes of one tree level are split at once with whole-array numpy operations: triangles are
binned by centroid per (node, bin) for each axis, bin boxes are reduced with ``np.minimum.at``,
swept with segmented running minima, and every node's triangles are partitioned in place inside
the permutation ``order``, so that the leaves end up in depth-first left-to-right order. Python
loops run once per level, never per node or triangle.

The builders differ only in their ``CostModel``: which box a child is charged with (its own box
for a BVH; for the B-KD tree the parent's effective box clipped along the split axis, because
its traversal clips rays along that one axis only) and how large a leaf may be.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rtecl.errors import InputError

_LOW32 = np.int64(0xFFFFFFFF)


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

    def charged(self, axis: int, parent_lo, parent_hi, lo, hi):
        """The box (lo, hi) that the SAH charges a child with own box (lo, hi) along ``axis``."""
        if not self.effective_boxes:
            return lo, hi
        clo, chi = parent_lo.copy(), parent_hi.copy()
        clo[:, axis] = np.maximum(lo[:, axis], parent_lo[:, axis])
        chi[:, axis] = np.minimum(hi[:, axis], parent_hi[:, axis])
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
    return 2.0 * (d[:, 0] * d[:, 1] + d[:, 1] * d[:, 2] + d[:, 2] * d[:, 0])


def build_tree(triangles: np.ndarray, model: CostModel, bins: int, on_level=None) -> Tree:
    """Partition float32 triangles (T, 3, 3) into a binned-SAH tree under ``model``.

    ``on_level(n)`` is called after each level with the number of triangles that reached a leaf
    in it. Terminates on any input: a node whose centroids all coincide is split at the middle of
    its range, so every split leaves both children non-empty.
    """
    n_tris = len(triangles)
    if n_tris == 0:
        raise InputError("scene has no triangles to build an acceleration structure over")
    tri_lo = triangles.min(axis=1)
    tri_hi = triangles.max(axis=1)
    # [lo, -hi] so that one minimum reduction gives a box; centroid of the triangle's box.
    packed = np.concatenate([tri_lo, -tri_hi], axis=1)
    box_keys = np.ascontiguousarray(_min_keys(packed).T)  # (6, T): lane-major, gathered per lane
    cent = (tri_lo + tri_hi) * np.float32(0.5)
    order = np.arange(n_tris, dtype=np.int64)

    lo0, hi0 = tri_lo.min(axis=0, keepdims=True), tri_hi.max(axis=0, keepdims=True)
    lvl = dict(first=np.zeros(1, np.int64), count=np.array([n_tris]), lo=lo0, hi=hi0,
               elo=lo0, ehi=hi0)
    pos = np.arange(n_tris) if n_tris >= 2 else np.zeros(0, np.int64)
    levels, base = [], 0  # base: id of the current level's first node
    while True:
        first, count = lvl["first"], lvl["count"]
        m = len(count)
        lvl.update(depth=np.full(m, len(levels)), axis=np.zeros(m, np.int8),
                   left=np.full(m, -1, np.int64), right=np.full(m, -1, np.int64))
        open_ = np.flatnonzero(count >= 2)
        levels.append(lvl)
        if open_.size == 0:
            _notify(on_level, count)
            break
        cnt = count[open_]
        tri = order[pos]
        seg = np.repeat(np.arange(open_.size), cnt)
        seg_start = _excl_cumsum(cnt)
        best, axis, best_bin, tri_bins = _best_splits(
            tri, seg, seg_start, cnt, lvl["elo"][open_], lvl["ehi"][open_],
            box_keys, cent, model, bins,
        )
        valid = np.isfinite(best)
        area = surface_area(lvl["elo"][open_], lvl["ehi"][open_])
        make_leaf = (
            (cnt <= model.max_leaf_size) & (len(levels) > 1)
            & (~valid | (model.intersection_cost * cnt * area
                         <= model.traversal_cost * area + model.intersection_cost * best))
        )
        # No SAH split exists only when all centroids coincide: any axis is as good, take the
        # longest side of the node's box.
        extent = lvl["hi"][open_] - lvl["lo"][open_]
        axis = np.where(valid, axis, np.argmax(extent, axis=1))
        lvl["axis"][open_] = axis
        split = ~make_leaf
        leaf_here = np.ones(m, bool)
        leaf_here[open_[split]] = False
        _notify(on_level, count[leaf_here])
        if not split.any():
            break

        # Partition the triangles of split nodes inside their ranges: left child first.
        rank = np.arange(tri.size) - seg_start[seg]
        side_bin = tri_bins[axis[seg], np.arange(tri.size)]
        goes_left = np.where(valid[seg], side_bin <= best_bin[seg], rank < cnt[seg] // 2)
        keep = split[seg]
        tri, seg, pos, goes_left = tri[keep], seg[keep], pos[keep], goes_left[keep]
        n_left = np.bincount(seg, weights=goes_left, minlength=open_.size).astype(np.int64)
        local = np.where(
            goes_left,
            _segment_rank(goes_left, seg),
            n_left[seg] + _segment_rank(~goes_left, seg),
        )
        node_first = first[open_]
        order[node_first[seg] + local] = tri

        # Children of split node k get ids base + 2k (left) and base + 2k + 1 (right).
        parents = open_[split]
        ks = np.flatnonzero(split)
        lvl["left"][parents] = base + m + 2 * np.arange(ks.size)
        lvl["right"][parents] = lvl["left"][parents] + 1
        base += m
        c_first = np.stack([node_first[ks], node_first[ks] + n_left[ks]], axis=1).reshape(-1)
        c_count = np.stack([n_left[ks], cnt[ks] - n_left[ks]], axis=1).reshape(-1)
        box = np.minimum.reduceat(packed[order[pos]], _excl_cumsum(c_count), axis=0)
        c_lo, c_hi = box[:, :3], -box[:, 3:]
        c_axis = np.repeat(axis[ks], 2)
        plo = np.repeat(lvl["elo"][parents], 2, axis=0)
        phi = np.repeat(lvl["ehi"][parents], 2, axis=0)
        c_elo, c_ehi = np.empty_like(c_lo), np.empty_like(c_hi)
        for a in range(3):
            sel = c_axis == a
            c_elo[sel], c_ehi[sel] = model.charged(a, plo[sel], phi[sel], c_lo[sel], c_hi[sel])
        pos = pos[np.repeat(c_count >= 2, c_count)]
        lvl = dict(first=c_first, count=c_count, lo=c_lo, hi=c_hi, elo=c_elo, ehi=c_ehi)

    cat = {k: np.concatenate([lv[k] for lv in levels]) for k in levels[0]}
    level_start = _excl_cumsum(np.array([len(lv["count"]) for lv in levels]), total=True)
    return Tree(order=order, left=cat["left"], right=cat["right"], first=cat["first"],
                count=cat["count"], lo=cat["lo"], hi=cat["hi"], elo=cat["elo"], ehi=cat["ehi"],
                axis=cat["axis"], depth=cat["depth"], level_start=level_start)


def _best_splits(tri, seg, seg_start, cnt, elo, ehi, box_keys, cent, model, bins):
    """Best binned-SAH split of every open node over all three axes.

    Returns per node the charged cost sum A(L)*n(L) + A(R)*n(R) (inf where no split exists),
    the axis, the last bin of the left child, and every triangle's bin per axis (3, n).
    A node of n triangles gets min(bins, n) bins, so a level never holds more bins than
    triangles however many small nodes it has.
    """
    c = cent[tri]
    cmin = np.minimum.reduceat(c, seg_start, axis=0).astype(np.float64)
    cext = np.maximum.reduceat(c, seg_start, axis=0) - cmin
    nb = np.minimum(cnt, bins)
    boff = _excl_cumsum(nb)
    n_bins = int(nb.sum())
    bseg = np.repeat(np.arange(cnt.size), nb)
    box = box_keys[:, tri]  # (6, n): a lane per row
    plo, phi = elo[bseg], ehi[bseg]
    best = np.full(cnt.size, np.inf)
    best_axis = np.zeros(cnt.size, np.int64)
    best_bin = np.zeros(cnt.size, np.int64)
    tri_bins = np.empty((3, tri.size), np.int64)
    for a in range(3):
        scale = np.divide(nb, cext[:, a], out=np.zeros(cnt.size), where=cext[:, a] > 0)
        b = ((c[:, a] - cmin[seg, a]) * scale[seg]).astype(np.int64)
        np.minimum(b, nb[seg] - 1, out=b)
        tri_bins[a] = b
        key = boff[seg] + b
        n_in = np.bincount(key, minlength=n_bins)
        # One 1-D maximum.at per lane: numpy's fast path, 2.5x the 2-D scatter.
        bin_keys = np.zeros((6, n_bins), np.int64)
        for lane in range(6):
            np.maximum.at(bin_keys[lane], key, box[lane])
        left = _segment_running_min(bin_keys, bseg).T
        # Candidate j puts bins ..j left and j+1.. right; the right box of j is the suffix at j+1.
        right = np.empty_like(left)
        right[:-1] = _segment_running_min(bin_keys[:, ::-1], bseg[-1] - bseg[::-1])[:, ::-1].T[1:]
        right[-1] = np.inf
        running = np.cumsum(n_in)
        n_left = running - np.repeat(running[boff] - n_in[boff], nb)
        n_right = cnt[bseg] - n_left
        with np.errstate(invalid="ignore", over="ignore"):
            area_l = surface_area(*model.charged(a, plo, phi, left[:, :3], -left[:, 3:]))
            area_r = surface_area(*model.charged(a, plo, phi, right[:, :3], -right[:, 3:]))
            cost = area_l * n_left + area_r * n_right
        cost[(n_left == 0) | (n_right == 0)] = np.inf
        node_best = np.minimum.reduceat(cost, boff)
        first_best = np.minimum.reduceat(
            np.where(cost == node_best[bseg], np.arange(n_bins), n_bins), boff
        )
        better = node_best < best
        best[better] = node_best[better]
        best_axis[better] = a
        best_bin[better] = (first_best - boff)[better]
    return best, best_axis, best_bin, tri_bins


def _segment_running_min(keys: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Running minimum along each lane (row) of ``keys`` (k, B) from ``_min_keys``, restarting
    where the nondecreasing ``seg`` changes; returned as float32 (k, B).

    numpy has no segmented accumulate; putting the segment number above the 32 key bits lets one
    ``maximum.accumulate`` do it exactly (along rows: contiguous).
    """
    acc = np.maximum.accumulate((seg.astype(np.int64) << 32) | keys, axis=1)
    return _from_min_keys(acc.astype(np.uint32))  # the cast keeps the low 32 bits


def _min_keys(v: np.ndarray) -> np.ndarray:
    """float32 -> int64 in 0..2**32-1 that is larger where the float is smaller (exact)."""
    b = v.view(np.uint32)
    # IEEE sign-magnitude to an order-preserving code: flip all bits of negatives, the sign of
    # positives; then complement so that the minimum becomes a maximum.
    sortable = b ^ ((np.uint32(0) - (b >> np.uint32(31))) | np.uint32(0x80000000))
    return (~sortable).astype(np.int64)


def _from_min_keys(k: np.ndarray) -> np.ndarray:
    """Inverse of ``_min_keys`` on uint32 keys; key 0 (an empty bin) gives nan, callers mask it."""
    u = ~k
    return (u ^ (((u >> np.uint32(31)) - np.uint32(1)) | np.uint32(0x80000000))).view(np.float32)


def _segment_rank(flag: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Per element, how many flagged elements precede it in its segment (seg grouped)."""
    f = flag.astype(np.int64)
    before = np.cumsum(f) - f
    starts = np.r_[True, seg[1:] != seg[:-1]]
    seg_first = np.maximum.accumulate(np.where(starts, np.arange(seg.size), 0))
    return before - before[seg_first]


def _excl_cumsum(a: np.ndarray, total: bool = False) -> np.ndarray:
    """Exclusive prefix sums (int64); with ``total`` the grand total is appended."""
    out = np.zeros(len(a) + 1, np.int64)
    np.cumsum(a, out=out[1:])
    return out if total else out[:-1]


def _notify(on_level, leaf_counts: np.ndarray) -> None:
    if on_level is not None:
        on_level(int(leaf_counts.sum()))
