"""Wide BVHs (4-wide ``bvh4``, 8-wide ``cwbvh``) by collapsing the binary SAH tree.

The collapse is top-down and greedy, one wide level at a time over all of its nodes at once: a
wide node starts with the two children of its binary node and, while it has fewer than W
children, replaces the inner child of largest surface area by that child's two children
(Wald, Benthin and Boulos 2008; what Embree does). The binary leaves it meets become leaf slots;
its remaining inner children root the wide nodes of the next level.

Nodes are then numbered in *block preorder*: depth first, where visiting a node allocates the
block of all its inner children at once, in slot order. A node's inner children are therefore
consecutive (the compressed node addresses them from one base index), and a root-to-leaf path
still runs forward through memory.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rtecl.accel import sah
from rtecl.accel.topology import depths

EMPTY, INNER, LEAF = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class WideTree:
    """Per wide node and slot (M, W): ``kind`` (EMPTY, INNER, LEAF), the child's float32 box
    ``lo``/``hi`` (M, W, 3) (empty: +inf / -inf), ``node`` the child's wide node (INNER, else -1),
    ``leaf`` the binary leaf it is and ``count`` its triangles (LEAF, else -1 and 0). Node 0 is
    the root."""

    kind: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    node: np.ndarray
    leaf: np.ndarray
    count: np.ndarray

    @property
    def width(self) -> int:
        return self.kind.shape[1]

    def fields(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def parent(self) -> np.ndarray:
        """Each node's parent (-1: the root)."""
        parent = np.full(len(self.kind), -1, np.int64)
        rows, slots = np.nonzero(self.kind == INNER)
        parent[self.node[rows, slots]] = rows
        return parent

    def levels(self) -> int:
        """Node levels on the longest root-to-leaf path, the leaf level included."""
        return int(depths(self.parent()).max()) + 2

    def sah_cost(self, model: sah.CostModel) -> float:
        """SAH cost of the wide tree relative to its root's box: every node visit costs the
        traversal cost, every leaf triangle the intersection cost, weighted by box area."""
        filled = self.kind != EMPTY
        root_lo = np.where(filled[0, :, None], self.lo[0], np.inf).min(axis=0)
        root_hi = np.where(filled[0, :, None], self.hi[0], -np.inf).max(axis=0)
        root_area = sah.surface_area(root_lo[None], root_hi[None])[0]
        with np.errstate(invalid="ignore"):  # empty slots: inf - inf, masked
            area = sah.surface_area(self.lo.reshape(-1, 3), self.hi.reshape(-1, 3)).reshape(self.kind.shape)
        area = np.where(filled, area, 0.0)
        total = model.traversal_cost * (root_area + area[self.kind == INNER].sum()) \
            + model.intersection_cost * (area * self.count).sum()
        return float(total / root_area) if root_area > 0 else float(total)


def collapse(tree: sah.Tree, width: int) -> WideTree:
    """The wide tree of ``tree`` with up to ``width`` children per node, in level order."""
    inner = ~tree.is_leaf
    area = sah.surface_area(tree.lo, tree.hi)
    rows_of_levels = []
    kids = np.full((1, width), -1, np.int64)
    if inner[0]:
        kids[0, :2] = tree.left[0], tree.right[0]
    else:  # one triangle: a root with one leaf slot
        kids[0, 0] = 0
    while len(kids):
        r = np.arange(len(kids))
        for _ in range(width - 2):
            filled = kids >= 0
            open_area = np.where(filled & inner[np.maximum(kids, 0)], area[np.maximum(kids, 0)], -np.inf)
            j = np.argmax(open_area, axis=1)
            n = filled.sum(axis=1)
            ok = np.isfinite(open_area[r, j]) & (n < width)
            c = kids[r[ok], j[ok]]
            kids[r[ok], j[ok]] = tree.left[c]
            kids[r[ok], n[ok]] = tree.right[c]
        rows_of_levels.append(kids)
        nxt = kids[(kids >= 0) & inner[np.maximum(kids, 0)]]
        kids = np.full((len(nxt), width), -1, np.int64)
        kids[:, 0], kids[:, 1] = tree.left[nxt], tree.right[nxt]
    kids = np.concatenate(rows_of_levels)
    # Level order: the inner children, row by row, are wide nodes 1, 2, ...
    safe = np.maximum(kids, 0)
    is_inner = (kids >= 0) & inner[safe]
    wide_of = np.full(len(tree.left), -1, np.int64)
    wide_of[kids[is_inner]] = 1 + np.arange(int(is_inner.sum()))
    kind = np.where(kids < 0, EMPTY, np.where(is_inner, INNER, LEAF)).astype(np.int8)
    filled = (kids >= 0)[..., None]
    return WideTree(kind, np.where(filled, tree.lo[safe], np.float32(np.inf)).astype(np.float32),
                    np.where(filled, tree.hi[safe], np.float32(-np.inf)).astype(np.float32),
                    np.where(is_inner, wide_of[safe], -1), np.where(kind == LEAF, kids, -1),
                    np.where(kind == LEAF, tree.count[safe], 0))


_EMPTY_SLOT = {"kind": EMPTY, "lo": np.inf, "hi": -np.inf, "node": -1, "leaf": -1, "count": 0}


def _slots(wt: WideTree, rows: np.ndarray, keep: np.ndarray) -> dict:
    """The fields of ``rows`` with only the slots ``keep``, moved to the front in order."""
    order = np.argsort(~keep, axis=1, kind="stable")
    r = np.arange(len(rows))[:, None]
    kept = keep[r, order]
    out = {}
    for f, v in wt.fields().items():
        v = v[rows][r, order]
        out[f] = np.where(kept.reshape(kept.shape + (1,) * (v.ndim - 2)), v, _EMPTY_SLOT[f]).astype(v.dtype)
    return out


def separate(wt: WideTree, instance_leaf: np.ndarray) -> WideTree:
    """``wt`` where no node has both instance leaves and triangle leaves (``instance_leaf``: per
    binary node), so that one base index serves a node's leaves: the triangle leaves of a mixed
    node move into a new child node of their own."""
    leaf = wt.kind == LEAF
    inst = leaf & instance_leaf[np.maximum(wt.leaf, 0)]
    tri = leaf & ~inst
    mixed = np.flatnonzero(inst.any(axis=1) & tri.any(axis=1))
    if not mixed.size:
        return wt
    moved = _slots(wt, mixed, tri[mixed])
    kept_mask = ~tri[mixed] & (wt.kind[mixed] != EMPTY)
    kept = _slots(wt, mixed, kept_mask)
    r, slot = np.arange(mixed.size), kept_mask.sum(axis=1)
    kept["kind"][r, slot] = INNER
    kept["node"][r, slot] = len(wt.kind) + r
    kept["lo"][r, slot] = np.where(tri[mixed][..., None], wt.lo[mixed], np.inf).min(axis=1)
    kept["hi"][r, slot] = np.where(tri[mixed][..., None], wt.hi[mixed], -np.inf).max(axis=1)
    out = {}
    for f, v in wt.fields().items():
        v = v.copy()
        v[mixed] = kept[f]
        out[f] = np.concatenate([v, moved[f]])
    return WideTree(**out)


def block_ordered(wt: WideTree) -> WideTree:
    """``wt`` renumbered in block preorder (see the module docstring)."""
    parent = wt.parent()
    depth = depths(parent)
    m = len(parent)
    is_inner = wt.kind == INNER
    size = np.ones(m, np.int64)  # nodes in each subtree
    for d in range(int(depth.max()), 0, -1):
        kids = np.flatnonzero(depth == d)
        np.add.at(size, parent[kids], size[kids])
    idx = np.zeros(m, np.int64)
    base = np.ones(m, np.int64)  # where each node's block of children starts
    for d in range(int(depth.max())):
        nodes = np.flatnonzero(depth == d)
        inner = is_inner[nodes]
        kid = np.where(inner, wt.node[nodes], 0)
        rank = np.cumsum(inner, axis=1) - 1
        k = inner.sum(axis=1, keepdims=True)
        below = np.where(inner, size[kid] - 1, 0)
        before = np.cumsum(below, axis=1) - below
        idx[kid[inner]] = (base[nodes][:, None] + rank)[inner]
        base[kid[inner]] = (base[nodes][:, None] + k + before)[inner]
    order = np.argsort(idx)
    node = np.where(is_inner, idx[np.maximum(wt.node, 0)], -1)
    return WideTree(wt.kind[order], wt.lo[order], wt.hi[order], node[order], wt.leaf[order],
                    wt.count[order])
