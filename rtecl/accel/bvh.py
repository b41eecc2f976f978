"""Node BVH (``Layout.NBVH``) and child BVH (``Layout.CBVH``) builders.

Both lay out the same binned-SAH tree (own boxes, leaves of up to ``max_leaf_size`` triangles,
an inner root whenever the scene has two or more triangles); only the node records differ.
``max_depth`` in the header is the number of tree levels on the longest root-to-leaf path, the
leaf level included (for the child BVH the leaf lives in its parent's record).
"""

from __future__ import annotations

import time

import numpy as np

from rtecl import layouts as L
from rtecl.accel import sah
from rtecl.accel.image import AccelImage
from rtecl.accel.params import BuildParams


def _bvh_tree(scene, params: BuildParams, on_level):
    model = sah.CostModel(effective_boxes=False, max_leaf_size=params.max_leaf_size,
                          traversal_cost=params.traversal_cost,
                          intersection_cost=params.intersection_cost)
    return sah.build_tree(scene.triangles, model, params.bins, on_level), model


def build_nbvh(scene, params: BuildParams | None = None, *, on_level=None) -> AccelImage:
    """Build the node BVH of ``scene``: every node (leaves too) is an NBVH_NODE with its own box.

    Nodes are in depth-first preorder with both children of a node allocated together, so the
    second child is at ``index + 1``; root 0. A leaf's ``index`` is its first TRIANGLE record.
    """
    t0 = time.perf_counter()
    params = params or BuildParams()
    tree, model = _bvh_tree(scene, params, on_level)
    idx = tree.pair_preorder()
    leaf = tree.is_leaf
    nodes = np.zeros(len(idx), L.NBVH_NODE)
    nodes["lo"][idx] = tree.lo
    nodes["hi"][idx] = tree.hi
    count = np.where(leaf, tree.count, 0)
    nodes["meta"][idx] = (count << 2) | np.where(leaf, 0, tree.axis)
    nodes["index"][idx] = np.where(leaf, tree.first, idx[np.maximum(tree.left, 0)])
    return sah.finish(L.Layout.NBVH, scene, tree, model, nodes, 0, tree.levels, t0, params)


def build_cbvh(scene, params: BuildParams | None = None, *, on_level=None) -> AccelImage:
    """Build the child BVH of ``scene``: inner nodes only, each holding both children's boxes.

    Nodes are in depth-first preorder (root 0). A one-triangle scene still gets a root node: child
    0 is the leaf, child 1 is empty: count 0 and ref 0 (which would otherwise point back at the
    root) with an empty box (lo = +inf, hi = -inf), so that no ray ever enters it.
    """
    t0 = time.perf_counter()
    params = params or BuildParams()
    tree, model = _bvh_tree(scene, params, on_level)
    inner = ~tree.is_leaf
    idx = tree.preorder(inner)
    p = np.flatnonzero(inner)
    if p.size == 0:  # a single triangle: one root node, see above
        nodes = np.zeros(1, L.CBVH_NODE)
        nodes["lo0"], nodes["hi0"], nodes["count0"] = tree.lo[0], tree.hi[0], 1
        nodes["lo1"], nodes["hi1"] = np.inf, -np.inf
        return sah.finish(L.Layout.CBVH, scene, tree, model, nodes, 0, 2, t0, params)
    nodes = np.zeros(p.size, L.CBVH_NODE)
    rows = idx[p]
    for c, kids in enumerate((tree.left[p], tree.right[p])):
        kid_leaf = tree.is_leaf[kids]
        nodes[f"lo{c}"][rows] = tree.lo[kids]
        nodes[f"hi{c}"][rows] = tree.hi[kids]
        nodes[f"count{c}"][rows] = np.where(kid_leaf, tree.count[kids], 0)
        nodes[f"ref{c}"][rows] = np.where(kid_leaf, tree.first[kids], idx[kids])
    return sah.finish(L.Layout.CBVH, scene, tree, model, nodes, 0, tree.levels, t0, params)
