"""B-KD tree records (``Layout.BKD``, 32 B, and ``Layout.BKD16``, 16 B) from a binned-SAH tree
built on effective boxes with one triangle per leaf.

Inner nodes are records in depth-first preorder (root first); a leaf is no record: its parent's
child word is a NodeRef to its TRIANGLE (or, in a top tree, INSTANCE) record. Child c's
interval along the node's axis is the exact float32 min/max of its triangles' vertices (BKD), or
that interval rounded outward to an 8-bit grid spanning the node's two intervals (BKD16), so it
is conservative either way. ``max_depth`` counts the inner nodes on the longest root-to-leaf
path plus one for the leaf.
"""

from __future__ import annotations

import numpy as np

from rtecl import layouts as L
from rtecl.accel import quantize
from rtecl.accel.subtree import Laid, Subtree


def lay_out_bkd(sub: Subtree) -> Laid:
    """32 B B-KD records of ``sub``; the root is a NodeRef (a leaf ref for one triangle)."""
    tree, lv = sub.tree, sub.leaves
    inner = ~tree.is_leaf
    idx = tree.preorder(inner)
    leaf_ref = L.NodeRef.make(np.where(lv.instance, L.NodeRef.INSTANCE, L.NodeRef.TRIANGLE), lv.first)
    refs = np.where(inner, L.NodeRef.make_inner(sub.node_base + np.maximum(idx, 0)), leaf_ref)
    p = np.flatnonzero(inner)
    nodes = np.zeros(p.size, L.BKD_NODE)
    rows = idx[p]
    ax = tree.axis[p].astype(np.int64)
    for c, kids in enumerate((tree.left[p], tree.right[p])):
        nodes["bounds"][rows, 2 * c] = tree.lo[kids, ax]
        nodes["bounds"][rows, 2 * c + 1] = tree.hi[kids, ax]
        nodes["child"][rows, c] = refs[kids]
    nodes["axis"][rows] = ax
    root = int(refs[0])
    return Laid(nodes, root, root, tree.levels, int(tree.is_leaf.sum()), tree.sah_cost(sub.model))


def compress(nodes: np.ndarray) -> np.ndarray:
    """BKD16 records of BKD records: each node's two intervals on one 8-bit grid from a base at
    or below both lower ends (a float32 with 10 low bits cut) with the smallest power-of-two step
    that reaches both upper ends; lower ends rounded down, upper ends up."""
    b = nodes["bounds"]
    base = quantize.truncated_base(np.minimum(b[:, 0], b[:, 2]))
    e = quantize.exponents(base, np.maximum(b[:, 1], b[:, 3]))
    out = np.zeros(len(nodes), L.BKD16_NODE)
    out["frame"] = L.Bkd16Frame.make(base, nodes["axis"], e)
    out["q"][:, 0::2] = quantize.round_down(base[:, None], e[:, None], b[:, 0::2])
    out["q"][:, 1::2] = quantize.round_up(base[:, None], e[:, None], b[:, 1::2])
    out["child"] = nodes["child"]
    return out


def decoded_bounds(nodes: np.ndarray) -> np.ndarray:
    """The intervals (n, 4) that the kernels decode from BKD16 records: lo0, hi0, lo1, hi1."""
    base = L.Bkd16Frame.base(nodes["frame"])[:, None]
    step = L.grid_step(L.Bkd16Frame.exponent(nodes["frame"]))[:, None]
    return L.grid_point(base, nodes["q"], step)


def lay_out_bkd16(sub: Subtree) -> Laid:
    """16 B B-KD records of ``sub``: the 32 B ones, compressed."""
    laid = lay_out_bkd(sub)
    return Laid(compress(laid.nodes), laid.root, laid.header_root, laid.max_depth, laid.leaves,
                laid.sah_cost)
