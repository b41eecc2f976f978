"""Two-level B-KD tree (SPEC §2): a top tree whose leaves hold a triangle or an instance, a
world-to-object matrix and a pointer to a bottom tree shared by every instance of a mesh.

Rule: a mesh that two or more instances place (with two or more triangles) gets one bottom tree (built from its object-space
triangles) and each of its instances becomes one top-tree leaf; everything else (meshes placed
once, geometry without instances) is triangles of the top tree. The top tree is built by the same
binned SAH over triangles and instance boxes (an instance is charged as one leaf). A hit's index
is the instance's first file index plus the bottom triangle's own, so results equal those of the
flattened scene.
"""

from __future__ import annotations

import collections
import time

import numpy as np

from rtecl import layouts as L
from rtecl.accel import sah
from rtecl.accel.bkd import build_bkd
from rtecl.accel.image import AccelImage, BuildStats
from rtecl.accel.params import BuildParams
from rtecl.loaders import degenerate
from rtecl.scene import Scene

#: Instance boxes grow by this fraction of their extent: object-space hits computed from
#: transformed rays may round a hair outside the transformed bounds.
BOX_PAD = 1e-5


def shared_meshes(scene: Scene) -> list[str]:
    """Meshes placed by two or more instances whose object-space triangles the scene has (at
    least two of non-zero area, so that every bottom tree has an inner root node)."""
    uses = collections.Counter(i.mesh for i in scene.instances)
    return [m for m, k in uses.items() if k >= 2 and m in scene.objects
            and int((~degenerate(scene.objects[m])).sum()) >= 2]


def _bottom(name: str, tris: np.ndarray, params: BuildParams) -> AccelImage:
    keep = ~degenerate(tris)
    sub = Scene(name, f"object:{name}", np.ascontiguousarray(tris[keep]),
                np.flatnonzero(keep).astype(np.int32), len(tris), int((~keep).sum()))
    return build_bkd(sub, params)


def _world_box(lo, hi, transform):
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])],
                       np.float64)
    w = corners @ transform[:3, :3].T + transform[:3, 3]
    wlo, whi = w.min(axis=0), w.max(axis=0)
    pad = (whi - wlo) * BOX_PAD + 1e-30
    return wlo - pad, whi + pad


def build_bkd2(scene: Scene, params: BuildParams | None = None, *, on_level=None) -> AccelImage:
    """Build the two-level B-KD tree of ``scene`` as one image (``Layout.BKD`` with instances)."""
    t0 = time.perf_counter()
    params = params or BuildParams()
    shared = shared_meshes(scene)
    bottoms = {m: _bottom(m, scene.objects[m], params) for m in shared}
    placed = [i for i in scene.instances if i.mesh in bottoms]
    covered = np.zeros(scene.input_triangles, bool)
    for inst in placed:
        covered[inst.first:inst.first + inst.count] = True
    top = ~covered[scene.prim_ids]
    top_tris, top_ids = scene.triangles[top], scene.prim_ids[top]
    boxes = [_world_box(bottoms[i.mesh].header["lo"], bottoms[i.mesh].header["hi"], i.transform) for i in placed]
    # An instance enters the SAH as the "triangle" (lo, hi, hi): its box and its centre.
    pseudo = np.array([[lo, hi, hi] for lo, hi in boxes], np.float32).reshape(-1, 3, 3)
    prims = np.concatenate([top_tris, pseudo])
    n_tri = len(top_tris)
    model = sah.CostModel(effective_boxes=True, max_leaf_size=1, traversal_cost=params.traversal_cost,
                          intersection_cost=params.intersection_cost)
    tree = sah.build_tree(prims, model, params.bins, on_level)

    # Leaves in leaf order: triangle records and instance records each in that order.
    is_tri = tree.order < n_tri
    tri_rank = np.cumsum(is_tri) - 1
    inst_rank = np.cumsum(~is_tri) - 1
    inner = ~tree.is_leaf
    idx = tree.preorder(inner)
    q = tree.first
    leaf_ref = np.where(is_tri[q], L.NodeRef.make_leaf(np.where(is_tri[q], tri_rank[q], 0)),
                        L.NodeRef.make(L.NodeRef.INSTANCE, np.where(is_tri[q], 0, inst_rank[q])))
    refs = np.where(inner, L.NodeRef.make_inner(np.maximum(idx, 0)), leaf_ref)
    p = np.flatnonzero(inner)
    nodes = np.zeros(p.size, L.BKD_NODE)
    rows, ax = idx[p], tree.axis[p].astype(np.int64)
    for c, kids in enumerate((tree.left[p], tree.right[p])):
        nodes["bounds"][rows, 2 * c] = tree.lo[kids, ax]
        nodes["bounds"][rows, 2 * c + 1] = tree.hi[kids, ax]
        nodes["child"][rows, c] = refs[kids]
    nodes["axis"][rows] = ax
    top_records = np.zeros(n_tri, L.TRIANGLE)
    order_tri = tree.order[is_tri]
    for k, name in enumerate(("v0", "v1", "v2")):
        top_records[name] = top_tris[order_tri, k]
    top_records["prim"] = top_ids[order_tri]

    # Bottom trees after the top tree, node and triangle refs shifted.
    node_parts, tri_parts, roots = [nodes], [top_records], {}
    node_base, tri_base, depth, leaves = len(nodes), n_tri, 0, int(tree.is_leaf.sum())
    for m, b in bottoms.items():
        bn = b.nodes.copy()
        kind = L.NodeRef.kind(bn["child"])
        shift = np.where(kind == L.NodeRef.INNER, node_base, tri_base).astype(np.uint32)
        bn["child"] = bn["child"] + shift
        r = int(b.header["root"])
        roots[m] = r + (node_base if L.NodeRef.kind(r) == L.NodeRef.INNER else tri_base)
        node_parts.append(bn)
        tri_parts.append(b.triangles)
        node_base += len(bn)
        tri_base += len(b.triangles)
        depth = max(depth, int(b.header["max_depth"]))
        leaves += b.stats.leaves
    instances = np.zeros(len(placed), L.INSTANCE)
    order_inst = tree.order[~is_tri] - n_tri
    for k, j in enumerate(order_inst):
        inst = placed[j]
        instances["rows"][k] = np.linalg.inv(inst.transform)[:3, :4]
        instances["root"][k] = roots[inst.mesh]
        instances["prim_base"][k] = inst.first
    all_nodes = np.concatenate(node_parts)
    max_depth = tree.levels + depth
    stats = BuildStats(nodes=len(all_nodes), leaves=leaves, max_depth=max_depth, bytes=0,
                       sah_cost=tree.sah_cost(model), build_s=time.perf_counter() - t0)
    lo, hi = scene.bounds
    return AccelImage.assemble(L.Layout.BKD, all_nodes, np.concatenate(tri_parts), root=refs[0],
                               max_depth=max_depth, lo=lo, hi=hi, stats=stats,
                               params={**params.as_dict(), "two_level": True}, instances=instances)
