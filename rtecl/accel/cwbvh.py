"""Compressed 8-wide BVH records (``Layout.CWBVH``, 80 B; Ylitie, Karras and Laine, HPG 2017).

The binary SAH tree (leaves of at most three triangles) is collapsed to eight children per node
(``rtecl.accel.wide``). A node stores its box's lower corner ``p`` and per axis a power-of-two
step 2^(e - 127), the smallest whose 8-bit grid reaches the box's upper corner; each child's box
is rounded outward to that grid (``rtecl.accel.quantize``). A node's inner children are
consecutive from ``child_base`` (block preorder), and the triangles of its leaves are
consecutive from ``tri_base``: triangle records go node by node, slot by slot, not in the binary
tree's leaf order. In a two-level top tree a node's leaves are either all triangles or all
instances (``wide.separate``), so that ``tri_base`` indexes one array.
"""

from __future__ import annotations

import numpy as np

from rtecl import layouts as L
from rtecl.accel import quantize, wide
from rtecl.accel.subtree import Laid, Subtree


def lay_out_cwbvh(sub: Subtree) -> Laid:
    """CWBVH records of ``sub``; ``prim_order`` gives the triangles' (and instances') order."""
    tree, lv = sub.tree, sub.leaves
    wt = wide.collapse(tree, 8)
    if lv.instance.any():
        wt = wide.separate(wt, lv.instance)
    wt = wide.block_ordered(wt)
    m = len(wt.kind)
    filled = wt.kind != wide.EMPTY
    leaf = np.maximum(wt.leaf, 0)
    is_leaf = wt.kind == wide.LEAF
    inst = is_leaf & lv.instance[leaf]
    inner = wt.kind == wide.INNER
    nodes = np.zeros(m, L.CWBVH_NODE)

    # Quantized boxes: the grid from the node's lower corner reaches its upper corner.
    p = np.where(filled[..., None], wt.lo, np.inf).min(axis=1)
    top = np.where(filled[..., None], wt.hi, -np.inf).max(axis=1)
    e = quantize.exponents(p, top)
    nodes["p"], nodes["e"] = p, e
    lo = np.where(filled[..., None], wt.lo, p[:, None])
    hi = np.where(filled[..., None], wt.hi, p[:, None])
    nodes["qlo"] = quantize.round_down(p[:, None], e[:, None], lo).transpose(0, 2, 1)
    nodes["qhi"] = quantize.round_up(p[:, None], e[:, None], hi).transpose(0, 2, 1)

    # Children: inner ones from child_base, leaves from tri_base, both in slot order.
    slot_bit = np.left_shift(1, np.arange(8))
    nodes["imask"] = (inner * slot_bit).sum(axis=1)
    first_inner = np.where(inner.any(axis=1), np.where(inner, wt.node, m).min(axis=1), 0)
    nodes["child_base"] = np.where(inner.any(axis=1), sub.node_base + first_inner, 0)
    size = np.where(is_leaf, np.where(inst, 1, wt.count), 0)  # records per slot
    offset = np.cumsum(size, axis=1) - size
    node_inst = inst.any(axis=1)
    per_node = size.sum(axis=1)
    tri_first = np.cumsum(np.where(node_inst, 0, per_node)) - np.where(node_inst, 0, per_node)
    inst_first = np.cumsum(np.where(node_inst, per_node, 0)) - np.where(node_inst, per_node, 0)
    nodes["tri_base"] = np.where(node_inst, inst_first, sub.tri_base + tri_first)
    meta = np.zeros((m, 8), np.uint8)
    rows, slots = np.nonzero(inner)
    meta[rows, slots] = L.CwbvhMeta.make_inner(slots)
    tri = is_leaf & ~inst
    meta[tri] = L.CwbvhMeta.make_leaf(wt.count[tri], offset[tri])
    meta[inst] = L.CwbvhMeta.make_instance(offset[inst])
    nodes["meta"] = meta

    # Record order: node by node, slot by slot, each leaf's leaf-order positions.
    starts, counts = tree.first[leaf[is_leaf]], wt.count[is_leaf]
    prim_order = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(int(counts.sum()))
    return Laid(nodes, int(L.NodeRef.make_inner(sub.node_base)), sub.node_base, wt.levels(),
                int(is_leaf.sum()), wt.sah_cost(sub.model), prim_order)
