"""The shape of a built image as plain arrays: each node's parent, the box a ray must enter to
visit it (for the compressed layouts, the decoded box), and the groups of nodes that must stay
adjacent, for every node layout.

Treelets (``rtecl.accel.treelets``) cut and re-lay trees through this module only, so a new node
layout needs its entries here: one function that reads its records into a ``NodeTree`` and one
that rewrites its node indices after a permutation.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rtecl import layouts as L
from rtecl.accel.bkd import decoded_bounds
from rtecl.accel.image import AccelImage


@dataclasses.dataclass(frozen=True)
class NodeTree:
    """Per node of an image: ``parent`` (-1 for a root: the image's root and, in a two-level
    image, every bottom tree's), ``lo``/``hi`` the box a ray must enter to visit the node (the
    B-KD tree's effective box: the scene box clipped by every ancestor's interval), and
    ``group``: nodes of one group are one record block that must stay contiguous and in order
    (a node-BVH sibling pair, a compressed wide node's inner children), numbered in index order."""

    parent: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    group: np.ndarray

    def depth(self) -> np.ndarray:
        """Depth of each node below its root: one whole-array step per level."""
        return depths(self.parent)


def depths(parent: np.ndarray) -> np.ndarray:
    """Depth of each entry of a parent array (roots -1): one whole-array step per level."""
    depth = np.zeros(len(parent), np.int64)
    has = parent >= 0
    for _ in range(len(parent) + 1):  # a tree settles within its depth
        new = np.where(has, depth[np.maximum(parent, 0)] + 1, 0)
        if np.array_equal(new, depth):
            return depth
        depth = new
    raise ValueError("the parent links have a cycle: not a tree")


def _start_boxes(image: AccelImage, n: int):
    """Boxes every node starts from: the scene's; in a two-level image the bottom roots (which
    have no parent) get a box around every triangle, since only areas relative to a tree's own
    root matter."""
    lo = np.empty((n, 3), np.float64)
    hi = np.empty((n, 3), np.float64)
    lo[:], hi[:] = image.header["lo"], image.header["hi"]
    if len(image.instances) and n > 1:
        corners = image.triangle_vertices().reshape(-1, 3)
        lo[1:], hi[1:] = corners.min(axis=0), corners.max(axis=0)
    return lo, hi


def _bkd_tree(image: AccelImage, axis: np.ndarray, bounds: np.ndarray) -> NodeTree:
    """A B-KD tree's shape from each node's axis and intervals (n, 4): lo0, hi0, lo1, hi1."""
    nodes = image.nodes
    n = len(nodes)
    parent = np.full(n, -1, np.int64)
    second = np.zeros(n, bool)  # the node is its parent's child 1
    for c in range(2):
        ref = nodes["child"][:, c]
        kids = np.flatnonzero(L.NodeRef.kind(ref) == L.NodeRef.INNER)
        k = L.NodeRef.index(ref[kids]).astype(np.int64)
        parent[k] = kids
        second[k] = c == 1
    lo, hi = _start_boxes(image, n)
    depth = depths(parent)
    for d in range(1, int(depth.max()) + 1 if n else 0):
        kids = np.flatnonzero(depth == d)
        par = parent[kids]
        lo[kids], hi[kids] = lo[par], hi[par]
        ax = axis[par].astype(np.int64)
        side = second[kids].astype(np.int64)
        lo[kids, ax] = bounds[par, 2 * side]
        hi[kids, ax] = bounds[par, 2 * side + 1]
    return NodeTree(parent, lo, hi, np.arange(n))


def _bkd(image: AccelImage) -> NodeTree:
    return _bkd_tree(image, image.nodes["axis"], image.nodes["bounds"])


def _bkd16(image: AccelImage) -> NodeTree:
    return _bkd_tree(image, L.Bkd16Frame.axis(image.nodes["frame"]), decoded_bounds(image.nodes))


def _nbvh(image: AccelImage) -> NodeTree:
    nodes = image.nodes
    n = len(nodes)
    parent = np.full(n, -1, np.int64)
    inner = np.flatnonzero(L.NbvhMeta.is_inner(nodes["meta"]))
    first = nodes["index"][inner].astype(np.int64)
    parent[first] = parent[first + 1] = inner
    # A group is a root alone, else the pair starting at a first child.
    starts = np.zeros(n, bool)
    starts[0] = True
    starts[first] = True
    if len(image.instances):
        starts[parent < 0] = True
    return NodeTree(parent, nodes["lo"].astype(np.float64), nodes["hi"].astype(np.float64),
                    np.cumsum(starts) - 1)


def _cbvh(image: AccelImage) -> NodeTree:
    nodes = image.nodes
    n = len(nodes)
    parent = np.full(n, -1, np.int64)
    lo, hi = _start_boxes(image, n)
    for c in range(2):  # a child's box is stored in its parent
        kids = np.flatnonzero((nodes[f"count{c}"] == 0) & (nodes[f"ref{c}"] != 0))
        k = nodes[f"ref{c}"][kids].astype(np.int64)
        parent[k] = kids
        lo[k], hi[k] = nodes[f"lo{c}"][kids], nodes[f"hi{c}"][kids]
    return NodeTree(parent, lo, hi, np.arange(n))


def _wide_tree(image: AccelImage, kids: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               block: bool) -> NodeTree:
    """A wide tree's shape from each node's child node per slot (n, W; -1: none) and each
    slot's box (n, W, 3); with ``block`` a node's inner children form one group (cwbvh)."""
    n = len(image.nodes)
    parent = np.full(n, -1, np.int64)
    blo, bhi = _start_boxes(image, n)
    rows, slots = np.nonzero(kids >= 0)
    k = kids[rows, slots]
    parent[k] = rows
    blo[k], bhi[k] = lo[rows, slots], hi[rows, slots]
    if not block:
        return NodeTree(parent, blo, bhi, np.arange(n))
    # A group is a root alone, else the block of one node's inner children.
    starts = parent < 0
    first = np.where(kids >= 0, kids, n).min(axis=1)
    starts[first[first < n]] = True
    return NodeTree(parent, blo, bhi, np.cumsum(starts) - 1)


def _bvh4(image: AccelImage) -> NodeTree:
    nodes = image.nodes
    ref = nodes["child"]
    inner = (L.NodeRef.kind(ref) == L.NodeRef.INNER) & (ref != 0)
    kids = np.where(inner, L.NodeRef.index(ref).astype(np.int64), -1)
    return _wide_tree(image, kids, nodes["lo"].transpose(0, 2, 1), nodes["hi"].transpose(0, 2, 1), block=False)


def _cwbvh(image: AccelImage) -> NodeTree:
    nodes = image.nodes
    inner = (nodes["imask"][:, None] >> np.arange(8)) & 1 == 1
    kids = np.where(inner, nodes["child_base"][:, None].astype(np.int64) + np.cumsum(inner, axis=1) - 1, -1)
    step = L.grid_step(nodes["e"])[:, :, None]
    lo = L.grid_point(nodes["p"][:, :, None], nodes["qlo"], step).transpose(0, 2, 1)
    hi = L.grid_point(nodes["p"][:, :, None], nodes["qhi"], step).transpose(0, 2, 1)
    return _wide_tree(image, kids, lo, hi, block=True)


def _remap_bkd(nodes: np.ndarray, new_index: np.ndarray) -> np.ndarray:
    ref = nodes["child"]
    inner = L.NodeRef.kind(ref) == L.NodeRef.INNER
    nodes["child"] = np.where(inner, L.NodeRef.make_inner(new_index[L.NodeRef.index(np.where(inner, ref, 0))]), ref)
    return nodes


def _remap_nbvh(nodes: np.ndarray, new_index: np.ndarray) -> np.ndarray:
    inner = L.NbvhMeta.is_inner(nodes["meta"])
    nodes["index"] = np.where(inner, new_index[np.where(inner, nodes["index"], 0)], nodes["index"])
    return nodes


def _remap_cbvh(nodes: np.ndarray, new_index: np.ndarray) -> np.ndarray:
    for c in range(2):
        node_ref = (nodes[f"count{c}"] == 0) & (nodes[f"ref{c}"] != 0)
        nodes[f"ref{c}"] = np.where(node_ref, new_index[np.where(node_ref, nodes[f"ref{c}"], 0)], nodes[f"ref{c}"])
    return nodes


def _remap_bvh4(nodes: np.ndarray, new_index: np.ndarray) -> np.ndarray:
    ref = nodes["child"]
    inner = (L.NodeRef.kind(ref) == L.NodeRef.INNER) & (ref != 0)  # ref 0: an empty slot
    nodes["child"] = np.where(inner, L.NodeRef.make_inner(new_index[L.NodeRef.index(np.where(inner, ref, 0))]), ref)
    return nodes


def _remap_cwbvh(nodes: np.ndarray, new_index: np.ndarray) -> np.ndarray:
    # A node's inner children are one group, which stays contiguous and in order.
    has = nodes["imask"] != 0
    nodes["child_base"] = np.where(has, new_index[np.where(has, nodes["child_base"], 0)], 0)
    return nodes


#: Per layout: read the image into a NodeTree; rewrite node indices of a copy of its records.
READERS = {L.Layout.BKD: _bkd, L.Layout.NBVH: _nbvh, L.Layout.CBVH: _cbvh, L.Layout.BKD16: _bkd16,
           L.Layout.BVH4: _bvh4, L.Layout.CWBVH: _cwbvh}
REMAPPERS = {L.Layout.BKD: _remap_bkd, L.Layout.NBVH: _remap_nbvh, L.Layout.CBVH: _remap_cbvh,
             L.Layout.BKD16: _remap_bkd, L.Layout.BVH4: _remap_bvh4, L.Layout.CWBVH: _remap_cwbvh}


def node_tree(image: AccelImage) -> NodeTree:
    """The NodeTree of ``image``."""
    return READERS[image.layout](image)


def relaid(image: AccelImage, order: np.ndarray, params: dict) -> AccelImage:
    """``image`` with its nodes in ``order`` (old index of each new position), every node index
    rewritten (instance roots included); triangles and statistics unchanged."""
    n = len(image.nodes)
    new_index = np.empty(n, np.int64)
    new_index[order] = np.arange(n)
    nodes = REMAPPERS[image.layout](image.nodes.copy(), new_index)[order]
    instances = image.instances.copy()
    inner_root = L.NodeRef.kind(instances["root"]) == L.NodeRef.INNER
    instances["root"][inner_root] = L.NodeRef.make_inner(new_index[L.NodeRef.index(instances["root"][inner_root])])
    return AccelImage.assemble(image.layout, nodes, image.triangles, root=int(image.header["root"]),
                               max_depth=int(image.header["max_depth"]), lo=image.header["lo"],
                               hi=image.header["hi"], stats=image.stats, params=params,
                               instances=instances, vertices=image.vertices)
