"""Treelets (SPEC §3): the tree cut into connected pieces of at most a byte budget, each laid out
contiguously, the nodes most rays visit grouped together.

Rule (Aila and Karras 2010, greedy top-down): a treelet grows from its root by always adding the
frontier node a ray is most likely to visit, its surface area (its box's, the B-KD node's
effective box) relative to the root's, until the next node would exceed the budget; the
frontier then roots new treelets. Areas are made non-increasing down the tree (a node is never
likelier than its parent), so "the most probable nodes of the subtree" is connected and the
greedy growth of every current root is one sort: rounds of whole-array numpy, one per layer of
treelets, never a loop per node.

The same code serves all three structures through their *units*: a node for the B-KD tree and
the child BVH, a sibling pair for the node BVH (its children must stay adjacent). Treelets are
numbered in the order they are created (treelet 0 holds the root); nodes keep their depth-first
order inside a treelet. Every ray enters a treelet at its root: an edge from one treelet into
another always ends at a treelet root. The bottom trees of a two-level image have no parent
node: each roots treelets of its own, and an instance's bottom root is always another treelet.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rtecl import layouts as L
from rtecl.accel.image import AccelImage
from rtecl.accel.sah import surface_area


@dataclasses.dataclass(frozen=True)
class Treelets:
    """A partition of an image's nodes into treelets, after re-layout.

    ``starts[k]`` .. ``starts[k + 1]`` are the node indices of treelet k; its root is
    ``starts[k]``. ``node_size`` is the node record size in bytes.
    """

    budget_bytes: int
    starts: np.ndarray
    node_size: int
    rounds: int

    @property
    def count(self) -> int:
        return len(self.starts) - 1

    @property
    def sizes_bytes(self) -> np.ndarray:
        return np.diff(self.starts) * self.node_size

    def treelet_of(self, node: np.ndarray) -> np.ndarray:
        """Treelet of each node index."""
        return np.searchsorted(self.starts, node, side="right") - 1

    def summary(self) -> dict:
        """Count and size distribution (bytes) for reports."""
        s = self.sizes_bytes
        if not len(s):
            return {"treelets": 0, "budget_bytes": self.budget_bytes}
        q = np.percentile(s, [0, 25, 50, 75, 100])
        return {"treelets": self.count, "budget_bytes": self.budget_bytes, "rounds": self.rounds,
                "bytes_min": int(q[0]), "bytes_p25": float(q[1]), "bytes_median": float(q[2]),
                "bytes_p75": float(q[3]), "bytes_max": int(q[4]), "bytes_mean": float(s.mean()),
                "full_fraction": float(np.mean(s + self.node_size > self.budget_bytes))}


def _units(image: AccelImage):
    """Units of ``image``: (node -> unit, unit parent, unit area), units in index order."""
    nodes, layout = image.nodes, image.layout
    n = len(nodes)
    parent_node = np.full(n, -1, np.int64)
    lo = np.empty((n, 3), np.float64)
    hi = np.empty((n, 3), np.float64)
    lo[0], hi[0] = image.header["lo"], image.header["hi"]
    if len(image.instances):
        # Bottom-tree roots of a two-level image have no parent node; their subtrees start from
        # a box around every triangle (only relative areas inside a subtree matter).
        t = image.triangles
        corners = np.concatenate([t["v0"], t["v1"], t["v2"]])
        lo[1:], hi[1:] = corners.min(axis=0), corners.max(axis=0)
    if layout == L.Layout.NBVH:
        inner = np.flatnonzero((nodes["meta"] >> 2) == 0)
        first = nodes["index"][inner].astype(np.int64)
        parent_node[first] = parent_node[first + 1] = inner
        lo, hi = nodes["lo"].astype(np.float64), nodes["hi"].astype(np.float64)
        # Unit of node i: the root alone, else the pair starting at the first child.
        starts = np.zeros(n, bool)
        starts[0] = True
        starts[first] = True
        node_unit = np.cumsum(starts) - 1
    else:
        node_unit = np.arange(n)
        if layout == L.Layout.BKD:
            for c in range(2):
                ref = nodes["child"][:, c]
                kids = np.flatnonzero(L.NodeRef.kind(ref) == L.NodeRef.INNER)
                parent_node[L.NodeRef.index(ref[kids]).astype(np.int64)] = kids
        else:  # CBVH: a child's box is stored in its parent
            for c in range(2):
                kids = np.flatnonzero((nodes[f"count{c}"] == 0) & (nodes[f"ref{c}"] != 0))
                k = nodes[f"ref{c}"][kids].astype(np.int64)
                parent_node[k] = kids
                lo[k], hi[k] = nodes[f"lo{c}"][kids], nodes[f"hi{c}"][kids]
    depth = _depths(parent_node)
    if layout == L.Layout.BKD:
        # Effective boxes: the scene box clipped by every ancestor's interval for the child.
        for d in range(1, int(depth.max()) + 1 if n else 0):
            kids = np.flatnonzero(depth == d)
            par = parent_node[kids]
            lo[kids], hi[kids] = lo[par], hi[par]
            side = (L.NodeRef.index(nodes["child"][par, 1]) == kids) & (
                L.NodeRef.kind(nodes["child"][par, 1]) == L.NodeRef.INNER)
            ax = nodes["axis"][par].astype(np.int64)
            lo[kids, ax] = nodes["bounds"][par, 2 * side]
            hi[kids, ax] = nodes["bounds"][par, 2 * side + 1]
    units = int(node_unit[-1]) + 1 if n else 0
    unit_lo = np.full((units, 3), np.inf)
    unit_hi = np.full((units, 3), -np.inf)
    np.minimum.at(unit_lo, node_unit, lo)
    np.maximum.at(unit_hi, node_unit, hi)
    first_node = np.flatnonzero(np.r_[True, node_unit[1:] != node_unit[:-1]]) if n else np.zeros(0, np.int64)
    up = parent_node[first_node]
    unit_parent = np.where(up >= 0, node_unit[np.maximum(up, 0)], -1)
    area = surface_area(unit_lo, unit_hi)
    return node_unit, unit_parent, area / area[0] if units and area[0] > 0 else np.ones(units)


def _depths(parent: np.ndarray) -> np.ndarray:
    """Depth of each node from parent links: one whole-array step per tree level."""
    depth = np.zeros(len(parent), np.int64)
    has = parent >= 0
    while True:
        new = np.where(has, depth[np.maximum(parent, 0)] + 1, 0)
        if np.array_equal(new, depth):
            return depth
        depth = new


def partition(image: AccelImage, budget_bytes: int) -> tuple[AccelImage, Treelets]:
    """Cut ``image`` into treelets of at most ``budget_bytes``; return the re-laid image."""
    node_size = image.nodes.dtype.itemsize
    unit_size = 2 * node_size if image.layout == L.Layout.NBVH else node_size
    if budget_bytes < unit_size:
        raise ValueError(f"treelet budget {budget_bytes} B is smaller than one {unit_size} B unit")
    n = len(image.nodes)
    if n == 0:
        return image, Treelets(budget_bytes, np.zeros(2, np.int64), node_size, 0)  # one, empty
    node_unit, parent, p = _units(image)
    units = len(parent)
    unit_bytes = np.bincount(node_unit, minlength=units) * node_size
    depth = _depths(parent)
    by_depth = [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)]
    for lvl in by_depth[1:]:  # a node is never likelier than its parent
        p[lvl] = np.minimum(p[lvl], p[parent[lvl]])
    treelet = np.full(units, -1, np.int64)
    next_id, rounds = 0, 0
    while (treelet < 0).any():
        rounds += 1
        # Owner: the current root (an unassigned unit with an assigned or no parent) above.
        owner = np.full(units, -1, np.int64)
        for lvl in by_depth:
            lvl = lvl[treelet[lvl] < 0]
            par = parent[lvl]
            is_root = (par < 0) | (treelet[np.maximum(par, 0)] >= 0)
            owner[lvl] = np.where(is_root, lvl, owner[np.maximum(par, 0)])
        free = np.flatnonzero(treelet < 0)
        order = free[np.lexsort((free, -p[free], owner[free]))]
        grp = owner[order]
        new_grp = np.r_[True, grp[1:] != grp[:-1]]
        csum = np.cumsum(unit_bytes[order])
        group_base = np.maximum.accumulate(np.where(new_grp, csum - unit_bytes[order], 0))
        take = (csum - group_base) <= budget_bytes
        roots = order[new_grp]  # the owners in order, each takes at least its root
        ids = next_id + np.cumsum(new_grp) - 1
        treelet[order[take]] = ids[take]
        next_id += len(roots)
    # New layout: treelets in creation order, units (hence nodes) in index order inside each.
    node_treelet = treelet[node_unit]
    new_order = np.lexsort((np.arange(n), node_treelet))
    new_index = np.empty(n, np.int64)
    new_index[new_order] = np.arange(n)
    nodes = _remap(image, new_index)[new_order]
    starts = np.searchsorted(node_treelet[new_order], np.arange(next_id + 1))
    params = {**image.params, "treelet_bytes": budget_bytes}
    instances = image.instances.copy()
    inner_root = L.NodeRef.kind(instances["root"]) == L.NodeRef.INNER
    instances["root"][inner_root] = L.NodeRef.make_inner(new_index[L.NodeRef.index(instances["root"][inner_root])])
    relaid = AccelImage.assemble(image.layout, nodes, image.triangles, root=int(image.header["root"]),
                                 max_depth=int(image.header["max_depth"]), lo=image.header["lo"],
                                 hi=image.header["hi"], stats=image.stats, params=params,
                                 instances=instances)
    return relaid, Treelets(budget_bytes, starts.astype(np.int64), node_size, rounds)


def _remap(image: AccelImage, new_index: np.ndarray) -> np.ndarray:
    """Node records with every node index rewritten through ``new_index`` (not yet permuted)."""
    nodes = image.nodes.copy()
    if image.layout == L.Layout.BKD:
        ref = nodes["child"]
        inner = L.NodeRef.kind(ref) == L.NodeRef.INNER
        nodes["child"] = np.where(inner, L.NodeRef.make_inner(new_index[L.NodeRef.index(np.where(inner, ref, 0))]), ref)
    elif image.layout == L.Layout.CBVH:
        for c in range(2):
            node_ref = (nodes[f"count{c}"] == 0) & (nodes[f"ref{c}"] != 0)
            nodes[f"ref{c}"] = np.where(node_ref, new_index[np.where(node_ref, nodes[f"ref{c}"], 0)], nodes[f"ref{c}"])
    else:
        inner = (nodes["meta"] >> 2) == 0
        nodes["index"] = np.where(inner, new_index[np.where(inner, nodes["index"], 0)], nodes["index"])
    return nodes
