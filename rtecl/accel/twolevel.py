"""Two-level images (SPEC §2) of any structure: a top tree whose leaves hold a triangle or an
instance (a world-to-object matrix and a pointer to a bottom tree shared by every instance of a
mesh), then the bottom trees, all in one image of the structure's layout.

Rule: a mesh that two or more instances place (with two or more triangles) gets one bottom tree
(built from its object-space triangles) and each of its instances becomes one top-tree leaf;
everything else (meshes placed once, geometry without instances) is triangles of the top tree.
The top tree is built by the same binned SAH over triangles and instance boxes, one primitive
per leaf (an instance is charged as one leaf). A hit's index is the instance's first file index
plus the bottom triangle's own, so results equal those of the flattened scene.
"""

from __future__ import annotations

import collections
import time

import numpy as np

from rtecl import layouts as L
from rtecl.accel import sah
from rtecl.accel.params import BuildParams
from rtecl.accel.structures import Structure
from rtecl.accel.subtree import Subtree, assemble, triangle_records
from rtecl.errors import InputError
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


def require_shared(scene: Scene, structure: Structure) -> list[str]:
    """``shared_meshes(scene)``; refuses a scene that has none (nothing to build two levels of)."""
    shared = shared_meshes(scene)
    if not shared:
        raise InputError(
            f"scene {scene.name}: two-level {structure.name} needs a mesh placed by 2 or more instances "
            f"(with 2 or more non-degenerate triangles); its {len(scene.instances)} instances place "
            f"{len({i.mesh for i in scene.instances})} meshes, none of them shared")
    return shared


def _world_box(lo, hi, transform):
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])],
                       np.float64)
    w = corners @ transform[:3, :3].T + transform[:3, 3]
    wlo, whi = w.min(axis=0), w.max(axis=0)
    pad = (whi - wlo) * BOX_PAD + 1e-30
    return wlo - pad, whi + pad


def _world_to_object(scene: Scene, k: int, inst) -> np.ndarray:
    """The three rows of instance k's inverse transform; refuses a singular transform."""
    det = float(np.linalg.det(inst.transform[:3, :3]))
    if not np.isfinite(det) or abs(det) < 1e-30:
        raise InputError(f"scene {scene.name}: instance {k} of mesh {inst.mesh!r} has a singular transform "
                         f"(determinant {det:.3g}; two-level needs |determinant| > 1e-30 to take rays "
                         f"into object space)")
    return np.linalg.inv(inst.transform)[:3, :4]


def build_two_level(scene: Scene, structure: Structure, params: BuildParams | None = None, *,
                    on_level=None):
    """Build the two-level ``structure`` image of ``scene``."""
    t0 = time.perf_counter()
    params = params or BuildParams()
    shared = require_shared(scene, structure)
    model = structure.model(params)
    bottoms = {}
    for m in shared:
        keep = ~degenerate(scene.objects[m])
        tris = np.ascontiguousarray(scene.objects[m][keep])
        bottoms[m] = (sah.build_tree(tris, model, params.bins), tris, np.flatnonzero(keep).astype(np.int32))
    placed = [(k, i) for k, i in enumerate(scene.instances) if i.mesh in bottoms]
    rows = [_world_to_object(scene, k, i) for k, i in placed]
    covered = np.zeros(scene.input_triangles, bool)
    for _, inst in placed:
        covered[inst.first:inst.first + inst.count] = True
    top = ~covered[scene.prim_ids]
    top_tris, top_ids = scene.triangles[top], scene.prim_ids[top]
    boxes = [_world_box(bottoms[i.mesh][0].lo[0], bottoms[i.mesh][0].hi[0], i.transform) for _, i in placed]
    # An instance enters the SAH as the "triangle" (lo, hi, hi): its box and its centre.
    pseudo = np.array([[lo, hi, hi] for lo, hi in boxes], np.float32).reshape(-1, 3, 3)
    n_tri = len(top_tris)
    top_model = structure.model(params, max_leaf_size=1)
    tree = sah.build_tree(np.concatenate([top_tris, pseudo]), top_model, params.bins, on_level)
    top_laid = structure.lay_out(Subtree.of(tree, top_model, is_instance=tree.order >= n_tri))
    prims = top_laid.record_order(tree.order)
    tri_prims, inst_prims = prims[prims < n_tri], prims[prims >= n_tri] - n_tri

    # Bottom trees after the top tree; their node and triangle indices start where it ends.
    node_parts, tri_parts = [top_laid.nodes], [triangle_records(top_tris[tri_prims], top_ids[tri_prims])]
    roots, depth, leaves = {}, 0, top_laid.leaves
    node_base, tri_base = len(top_laid.nodes), n_tri
    for m, (btree, tris, ids) in bottoms.items():
        laid = structure.lay_out(Subtree.of(btree, model, node_base=node_base, tri_base=tri_base))
        order = laid.record_order(btree.order)
        node_parts.append(laid.nodes)
        tri_parts.append(triangle_records(tris[order], ids[order]))
        roots[m] = laid.root
        node_base += len(laid.nodes)
        tri_base += len(tris)
        depth = max(depth, laid.max_depth)
        leaves += laid.leaves
    instances = np.zeros(len(placed), L.INSTANCE)
    for k, j in enumerate(inst_prims):
        inst = placed[j][1]
        instances["rows"][k] = rows[j]
        instances["root"][k] = roots[inst.mesh]
        instances["prim_base"][k] = inst.first
    lo, hi = scene.bounds
    return assemble(structure.layout, top_laid, np.concatenate(tri_parts),
                    {**structure.resolved(params), "two_level": True}, t0, lo=lo, hi=hi,
                    nodes=np.concatenate(node_parts), instances=instances, leaves=leaves,
                    max_depth=top_laid.max_depth + depth)
