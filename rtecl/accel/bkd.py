"""B-KD tree builder: binned SAH on effective boxes, one triangle per leaf (``Layout.BKD``)."""

from __future__ import annotations

import time

import numpy as np

from rtecl import layouts as L
from rtecl.accel import sah
from rtecl.accel.image import AccelImage
from rtecl.accel.params import BuildParams


def build_bkd(scene, params: BuildParams | None = None, *, on_level=None) -> AccelImage:
    """Build the B-KD tree of ``scene`` as an image.

    Inner nodes are BKD_NODE records in depth-first preorder (root 0); a leaf is no record: its
    parent's child word is a NodeRef to its TRIANGLE record. Child c's interval along the node's
    axis is the exact float32 min/max of its triangles' vertices, so it is conservative. The header
    root is a NodeRef (a leaf ref for a one-triangle scene); ``max_depth`` counts the inner nodes
    on the longest root-to-leaf path plus one for the leaf.
    """
    t0 = time.perf_counter()
    params = params or BuildParams()
    model = sah.CostModel(effective_boxes=True, max_leaf_size=1,
                          traversal_cost=params.traversal_cost,
                          intersection_cost=params.intersection_cost)
    tree = sah.build_tree(scene.triangles, model, params.bins, on_level)
    inner = ~tree.is_leaf
    idx = tree.preorder(inner)
    # Leaves hold one triangle each, so a leaf's triangle record is its position in leaf order.
    refs = np.where(inner, L.NodeRef.make_inner(np.maximum(idx, 0)), L.NodeRef.make_leaf(tree.first))

    p = np.flatnonzero(inner)
    nodes = np.zeros(p.size, L.BKD_NODE)
    rows = idx[p]
    ax = tree.axis[p].astype(np.int64)
    for c, kids in enumerate((tree.left[p], tree.right[p])):
        nodes["bounds"][rows, 2 * c] = tree.lo[kids, ax]
        nodes["bounds"][rows, 2 * c + 1] = tree.hi[kids, ax]
        nodes["child"][rows, c] = refs[kids]
    nodes["axis"][rows] = ax

    return sah.finish(L.Layout.BKD, scene, tree, model, nodes, refs[0], tree.levels, t0, params)
