"""The acceleration structures rtecl builds, one entry per node layout, and the flat builder.

Every structure is a binned-SAH binary tree (``rtecl.accel.sah``) under the structure's cost
model, laid out into its records by its ``lay_out`` function (``rtecl.accel.subtree``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

from rtecl import layouts as L
from rtecl.accel import sah
from rtecl.accel.bkd import lay_out_bkd, lay_out_bkd16
from rtecl.accel.bvh import lay_out_cbvh, lay_out_nbvh
from rtecl.accel.bvh4 import lay_out_bvh4
from rtecl.accel.cwbvh import lay_out_cwbvh
from rtecl.accel.image import AccelImage
from rtecl.accel.params import BuildParams
from rtecl.accel.subtree import Laid, Subtree, assemble, triangle_records
from rtecl.errors import InputError


@dataclasses.dataclass(frozen=True)
class Structure:
    """A node layout and how the builder shapes its tree.

    ``effective_boxes``: the SAH charges a child with its parent's box clipped along the split
    axis (B-KD trees, whose nodes bound one axis) instead of its own box. ``max_leaf``: the most
    triangles a leaf can hold in the packed format (``why_max_leaf``), ``default_leaf`` the leaf
    size when ``BuildParams.max_leaf_size`` is unset. ``max_triangles``: the most triangles its
    refs address.
    """

    name: str
    layout: L.Layout
    lay_out: Callable[[Subtree], Laid]
    effective_boxes: bool
    max_leaf: int
    default_leaf: int
    max_triangles: int
    why_max_leaf: str

    def leaf_size(self, params: BuildParams) -> int:
        """The leaf size of ``params`` for this structure; refuses one its records cannot hold."""
        size = self.default_leaf if params.max_leaf_size is None else params.max_leaf_size
        if self.max_leaf == 1:  # one triangle per leaf, whatever was asked
            return 1
        if not 1 <= size <= self.max_leaf:
            raise InputError(f"build parameter max_leaf_size: {self.name} leaves hold 1 to {self.max_leaf} "
                             f"triangles ({self.why_max_leaf}), got {size}")
        return size

    def model(self, params: BuildParams, max_leaf_size: int | None = None) -> sah.CostModel:
        """The SAH cost model of this structure under ``params`` (leaf size overridable)."""
        return sah.CostModel(effective_boxes=self.effective_boxes,
                             max_leaf_size=max_leaf_size or self.leaf_size(params),
                             traversal_cost=params.traversal_cost,
                             intersection_cost=params.intersection_cost, split=params.split)

    def resolved(self, params: BuildParams) -> dict:
        """``params`` as the image records them: the leaf size this structure used."""
        return {**params.as_dict(), "max_leaf_size": self.leaf_size(params)}


_B_KD_LEAF = "a B-KD leaf is one triangle"
_BVH_LEAF = "a leaf ref packs its count in 4 bits"

#: The structures by name.
STRUCTURES = {s.name: s for s in (
    Structure("bkd", L.Layout.BKD, lay_out_bkd, True, 1, 1, 1 << 30, _B_KD_LEAF),
    Structure("bkd16", L.Layout.BKD16, lay_out_bkd16, True, 1, 1, 1 << 30, _B_KD_LEAF),
    Structure("nbvh", L.Layout.NBVH, lay_out_nbvh, False, 16, 4, 1 << 26, _BVH_LEAF),
    Structure("cbvh", L.Layout.CBVH, lay_out_cbvh, False, 16, 4, 1 << 26, _BVH_LEAF),
    Structure("bvh4", L.Layout.BVH4, lay_out_bvh4, False, 16, 4, 1 << 26, _BVH_LEAF),
    Structure("cwbvh", L.Layout.CWBVH, lay_out_cwbvh, False, L.CwbvhMeta.MAX_LEAF, L.CwbvhMeta.MAX_LEAF,
              1 << 26, "a child's meta byte counts them in 3 unary bits"),
)}


def build_flat(scene, structure: Structure, params: BuildParams | None = None, *, on_level=None) -> AccelImage:
    """Build ``structure`` over every triangle of ``scene`` as one image."""
    t0 = time.perf_counter()
    params = params or BuildParams()
    model = structure.model(params)
    tree = sah.build_tree(scene.triangles, model, params.bins, on_level)
    laid = structure.lay_out(Subtree.of(tree, model))
    order = laid.record_order(tree.order)
    tris = triangle_records(scene.triangles[order], scene.prim_ids[order])
    lo, hi = tree.lo[0], tree.hi[0]
    return assemble(structure.layout, laid, tris, structure.resolved(params), t0, lo=lo, hi=hi)
