"""4-wide BVH records (``Layout.BVH4``, 112 B): the binary SAH tree collapsed to four children
per node (``rtecl.accel.wide``), every child's box stored in its parent as float32, per axis
and side four values side by side, so that one 16 B vector load serves four slab tests."""

from __future__ import annotations

import numpy as np

from rtecl import layouts as L
from rtecl.accel import wide
from rtecl.accel.subtree import Laid, Subtree


def lay_out_bvh4(sub: Subtree) -> Laid:
    """Nodes in block preorder (root 0). Child refs: an inner node, a leaf range of TRIANGLE
    records (leaf order), or an INSTANCE; an empty slot is inner node 0 with the box +inf..+inf."""
    wt = wide.block_ordered(wide.collapse(sub.tree, 4))
    lv = sub.leaves
    nodes = np.zeros(len(wt.kind), L.BVH4_NODE)
    # An empty slot's box is +inf..+inf, outside everything (the kernel masks the slot by its ref).
    empty = (wt.kind == wide.EMPTY)[..., None]
    nodes["lo"] = np.where(empty, np.inf, wt.lo).transpose(0, 2, 1)
    nodes["hi"] = np.where(empty, np.inf, wt.hi).transpose(0, 2, 1)
    leaf = np.maximum(wt.leaf, 0)
    is_leaf = wt.kind == wide.LEAF
    inst = is_leaf & lv.instance[leaf]
    tri = is_leaf & ~inst
    child = np.zeros(wt.kind.shape, np.uint32)  # EMPTY: inner node 0
    inner = wt.kind == wide.INNER
    child[inner] = L.NodeRef.make_inner(sub.node_base + wt.node[inner])
    child[tri] = L.NodeRef.make_leaf_range(lv.first[leaf[tri]], lv.count[leaf[tri]])
    child[inst] = L.NodeRef.make(L.NodeRef.INSTANCE, lv.first[leaf[inst]])
    nodes["child"] = child
    return Laid(nodes, int(L.NodeRef.make_inner(sub.node_base)), sub.node_base, wt.levels(),
                int(is_leaf.sum()), wt.sah_cost(sub.model))
