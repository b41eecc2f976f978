"""Node BVH (``Layout.NBVH``) and child BVH (``Layout.CBVH``) records.

Both lay out the same binned-SAH tree (own boxes, leaves of up to ``max_leaf_size`` triangles,
an inner root whenever the tree has two or more primitives); only the node records differ.
``max_depth`` is the number of tree levels on the longest root-to-leaf path, the leaf level
included (for the child BVH the leaf lives in its parent's record).
"""

from __future__ import annotations

import numpy as np

from rtecl import layouts as L
from rtecl.accel.subtree import Laid, Subtree


def lay_out_nbvh(sub: Subtree) -> Laid:
    """Every node (leaves too) is an NBVH_NODE with its own box, in depth-first preorder with
    both children of a node allocated together, so the second child is at ``index + 1``. A leaf's
    ``index`` is its first TRIANGLE record, or its INSTANCE."""
    tree, lv = sub.tree, sub.leaves
    idx = tree.pair_preorder()
    leaf = tree.is_leaf
    nodes = np.zeros(len(idx), L.NBVH_NODE)
    nodes["lo"][idx] = tree.lo
    nodes["hi"][idx] = tree.hi
    meta = np.where(leaf, 0, L.NbvhMeta.make_inner(tree.axis))
    meta[leaf & ~lv.instance] = L.NbvhMeta.make_leaf(tree.count[leaf & ~lv.instance])
    meta[lv.instance] = L.NbvhMeta.make_instance()
    nodes["meta"][idx] = meta
    nodes["index"][idx] = np.where(leaf, lv.first, sub.node_base + idx[np.maximum(tree.left, 0)])
    return Laid(nodes, int(L.NodeRef.make_inner(sub.node_base)), sub.node_base, tree.levels,
                int(leaf.sum()), tree.sah_cost(sub.model))


def lay_out_cbvh(sub: Subtree) -> Laid:
    """Inner nodes only, each holding both children's boxes, in depth-first preorder (root 0).

    A one-triangle tree still gets a root node: child 0 is the leaf, child 1 is empty: count 0
    and ref 0 (which would otherwise point back at the root) with an empty box (lo = +inf,
    hi = -inf), so that no ray ever enters it.
    """
    tree, lv = sub.tree, sub.leaves
    inner = ~tree.is_leaf
    idx = tree.preorder(inner)
    p = np.flatnonzero(inner)
    root = int(L.NodeRef.make_inner(sub.node_base))
    if p.size == 0:  # a single triangle: one root node, see above
        nodes = np.zeros(1, L.CBVH_NODE)
        nodes["lo0"], nodes["hi0"], nodes["count0"], nodes["ref0"] = tree.lo[0], tree.hi[0], 1, lv.first[0]
        nodes["lo1"], nodes["hi1"] = np.inf, -np.inf
        return Laid(nodes, root, sub.node_base, 2, 1, tree.sah_cost(sub.model))
    nodes = np.zeros(p.size, L.CBVH_NODE)
    rows = idx[p]
    for c, kids in enumerate((tree.left[p], tree.right[p])):
        kid_leaf = tree.is_leaf[kids]
        nodes[f"lo{c}"][rows] = tree.lo[kids]
        nodes[f"hi{c}"][rows] = tree.hi[kids]
        count = np.where(kid_leaf, tree.count[kids], 0)
        nodes[f"count{c}"][rows] = np.where(lv.instance[kids], L.CBVH_INSTANCE, count)
        nodes[f"ref{c}"][rows] = np.where(kid_leaf, lv.first[kids], sub.node_base + idx[kids])
    return Laid(nodes, root, sub.node_base, tree.levels, int(tree.is_leaf.sum()), tree.sah_cost(sub.model))
