"""A binary SAH tree on its way into node records, and the image that the records go into.

Every node layout is written by one ``lay_out(Subtree) -> Laid`` function (``rtecl.accel.bkd``,
``bvh``, ``bvh4``, ``cwbvh``). A Subtree says where the tree's records go in its image (its
node indices start at ``node_base``, its triangle records at ``tri_base``: bottom trees of a
two-level image follow the top tree) and what its leaves are (triangles, or in a top tree
instances). The flat and the two-level builders share this, so each layout is written once.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from rtecl import layouts as L
from rtecl.accel import sah, vertices
from rtecl.accel.image import AccelImage, BuildStats


@dataclasses.dataclass(frozen=True)
class Leaves:
    """Per node of a binary tree (meaningful at leaves; 0 elsewhere): ``instance`` (the leaf is
    one INSTANCE), ``first`` its first record in the array of its kind, counted from the image's
    start (a triangle leaf's ``first`` includes the tree's ``tri_base``), ``count``."""

    instance: np.ndarray
    first: np.ndarray
    count: np.ndarray


@dataclasses.dataclass(frozen=True)
class Subtree:
    """A binary tree, its cost model, its leaves, and where its records start in the image."""

    tree: sah.Tree
    model: sah.CostModel
    leaves: Leaves
    node_base: int = 0
    tri_base: int = 0

    @staticmethod
    def of(tree: sah.Tree, model: sah.CostModel, is_instance=None, node_base: int = 0,
           tri_base: int = 0) -> "Subtree":
        """The Subtree whose records keep the leaf order: triangle records (and instance records)
        numbered in the order the leaves meet them; ``is_instance`` per leaf-order position (a top
        tree; None: all triangles). A leaf that holds an instance holds only it."""
        leaf = tree.is_leaf
        pos = np.where(leaf, tree.first, 0)
        if is_instance is None:
            inst = np.zeros(len(leaf), bool)
            first = np.where(leaf, tri_base + pos, 0)
        else:
            inst = leaf & is_instance[pos]
            if np.any(inst & (tree.count != 1)):
                raise AssertionError("an instance leaf must hold exactly one primitive")
            tri_rank = np.cumsum(~is_instance) - 1
            inst_rank = np.cumsum(is_instance) - 1
            first = np.where(leaf, np.where(inst, inst_rank[pos], tri_base + tri_rank[pos]), 0)
        count = np.where(leaf, tree.count, 0)
        return Subtree(tree, model, Leaves(inst, first.astype(np.int64), count), node_base, tri_base)


@dataclasses.dataclass(frozen=True)
class Laid:
    """A tree's node records. ``root``: the NodeRef an instance points at; ``header_root`` the
    image header's root field (a NodeRef for the B-KD trees, a node index for the BVHs);
    ``prim_order``: leaf-order positions in record order (None: leaf order); ``max_depth``:
    node levels on the longest root-to-leaf path, the leaf level included; ``leaves``: leaf
    records or slots; ``sah_cost``: the SAH cost of the laid-out tree's shape."""

    nodes: np.ndarray
    root: int
    header_root: int
    max_depth: int
    leaves: int
    sah_cost: float
    prim_order: np.ndarray | None = None

    def record_order(self, order: np.ndarray) -> np.ndarray:
        """The primitives of leaf-order ``order`` (a tree's ``order``) in record order."""
        return order if self.prim_order is None else order[self.prim_order]


def triangle_records(triangles: np.ndarray, prim_ids: np.ndarray) -> np.ndarray:
    """TRIANGLE records of float32 triangles (T, 3, 3) with their file indices; pads zero."""
    rec = np.zeros(len(triangles), L.TRIANGLE)
    rec["v0"], rec["v1"], rec["v2"] = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    rec["prim"] = prim_ids
    return rec


def assemble(layout: L.Layout, laid: Laid, triangles: np.ndarray, params, t0: float, *, lo, hi,
             nodes=None, instances=None, leaves=None, max_depth=None) -> AccelImage:
    """The image of laid-out records: TRIANGLE records (in record order) put in the vertex layout
    of ``params``, statistics, header. ``nodes``/``leaves``/``max_depth`` override ``laid``'s
    for an image of several trees; ``t0`` is the ``time.perf_counter()`` of the build's start."""
    nodes = laid.nodes if nodes is None else nodes
    max_depth = laid.max_depth if max_depth is None else max_depth
    tris, verts = vertices.records(triangles, L.VertexLayout[params["vertex_layout"].upper()])
    stats = BuildStats(nodes=len(nodes), leaves=laid.leaves if leaves is None else leaves,
                       max_depth=max_depth, bytes=0, sah_cost=laid.sah_cost,
                       build_s=time.perf_counter() - t0)
    return AccelImage.assemble(layout, nodes, tris, root=laid.header_root, max_depth=max_depth, lo=lo,
                               hi=hi, stats=stats, params=params, instances=instances, vertices=verts)
