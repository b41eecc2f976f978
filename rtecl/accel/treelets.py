"""Treelets (SPEC §3): the tree cut into pieces of at most a byte budget, each laid out
contiguously, so that a treelet's nodes fit the L1 node cache together.

Three cuts, each in whole-array numpy rounds (``rtecl.accel.treelet_cuts``):

- ``cost`` (default), Aila and Karras (HPG 2010): the cut that minimises the expected cost of a
  ray's treelet visits, every treelet costing the probability that a ray enters it (its root's
  surface area relative to the tree's root) plus a fixed charge (``charge``), so that small
  subtrees are absorbed by their parent's treelet instead of becoming treelets of their own.
- ``greedy``: each treelet grows from its root by the node a ray most likely visits until the
  budget is full; the frontier roots new treelets (most of them tiny).
- ``merged``: the cost cut, then small treelets packed first-fit into budget-sized ones that
  share one queue (a merged treelet holds several disjoint subtrees).

Treelets are numbered in the order they are created (treelet 0 holds the root); nodes keep
their index order inside a treelet. The bottom trees of a two-level image have no parent node:
each roots treelets of its own.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib

import numpy as np

from rtecl.accel import topology
from rtecl.accel.image import AccelImage
from rtecl.accel.treelet_cuts import cut, first_fit, units_of
from rtecl.errors import InputError

#: Cuts by name (``EngineConfig.treelet_partition``).
PARTITIONS = ("cost", "greedy", "merged")

#: Default charge per treelet of the cost cut, in units of the root's surface area: a treelet
#: costs as much as visiting a node whose box has 1% of the root's area (see EngineConfig).
DEFAULT_CHARGE = 0.01


@dataclasses.dataclass(frozen=True)
class Treelets:
    """A partition of an image's nodes into treelets, after re-layout.

    ``starts[k]`` .. ``starts[k + 1]`` are the node indices of treelet k. ``subtrees[k]`` is the
    number of disjoint subtrees it holds (1 unless merged). ``node_size`` is the node record
    size in bytes.
    """

    method: str
    budget_bytes: int
    charge: float
    starts: np.ndarray
    subtrees: np.ndarray
    node_size: int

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
        """Count, mean fill (mean bytes / budget) and the size distribution in bytes."""
        s = self.sizes_bytes
        out = {"partition": self.method, "treelets": self.count, "budget_bytes": self.budget_bytes}
        if self.method != "greedy":
            out["charge"] = self.charge
        if not len(s):
            return out
        q = np.percentile(s, [25, 50, 75])
        return {**out, "mean_fill": float(s.mean() / self.budget_bytes), "bytes_min": int(s.min()),
                "bytes_p25": float(q[0]), "bytes_median": float(q[1]), "bytes_p75": float(q[2]),
                "bytes_max": int(s.max()), "bytes_mean": float(s.mean()),
                "subtrees_mean": float(self.subtrees.mean())}


#: Partitions this process made last, by image content and cut: the runs of a campaign worker
#: come in groups of one structure (shaders, L2 on and off), and a cut of a 260k-triangle
#: scene takes 0.6 s against 0.04 s to recognise its image. Two entries bound the memory held.
_RECENT: collections.OrderedDict = collections.OrderedDict()
_RECENT_KEEP = 2


def partition(image: AccelImage, budget_bytes: int, method: str = "cost",
              charge: float = DEFAULT_CHARGE) -> tuple[AccelImage, Treelets]:
    """Cut ``image`` into treelets of at most ``budget_bytes`` by ``method`` (one of
    ``PARTITIONS``); return the re-laid image and the partition (both shared with later calls
    for the same image and cut: read-only)."""
    if method not in PARTITIONS:
        raise InputError(f"treelet partition {method!r}: expected one of {', '.join(PARTITIONS)}")
    if not (isinstance(charge, (int, float)) and np.isfinite(charge) and charge >= 0):
        raise InputError(f"treelet charge {charge!r}: expected a finite number >= 0")
    content = hashlib.blake2b(image.to_bytes().data, digest_size=16)
    content.update(repr(sorted(image.params.items())).encode())
    key = (content.digest(), budget_bytes, method, charge)
    if key not in _RECENT:
        _RECENT[key] = _partition(image, budget_bytes, method, charge)
        while len(_RECENT) > _RECENT_KEEP:
            _RECENT.popitem(last=False)
    _RECENT.move_to_end(key)
    return _RECENT[key]


def _partition(image: AccelImage, budget_bytes: int, method: str, charge: float) -> tuple[AccelImage, Treelets]:
    node_size = image.nodes.dtype.itemsize
    n = len(image.nodes)
    if n == 0:  # one empty treelet
        return image, Treelets(method, budget_bytes, float(charge), np.zeros(2, np.int64),
                               np.ones(1, np.int64), node_size)
    units = units_of(topology.node_tree(image), node_size)
    if budget_bytes < units.bytes.max():
        raise InputError(f"treelet budget {budget_bytes} B is smaller than one {int(units.bytes.max())} B "
                         f"group of {image.layout.name} nodes")
    unit_treelet = cut(units, budget_bytes, charge, greedy=method == "greedy")
    count = int(unit_treelet.max()) + 1
    subtrees = np.ones(count, np.int64)
    if method == "merged":
        sizes = np.bincount(unit_treelet, weights=units.bytes, minlength=count).astype(np.int64)
        bin_of = first_fit(sizes, budget_bytes)
        subtrees = np.bincount(bin_of)
        # Bins in creation order, their subtrees in creation order inside.
        key = bin_of * count + np.arange(count)
        rank = np.empty(count, np.int64)
        rank[np.argsort(key, kind="stable")] = np.arange(count)
        unit_order = rank[unit_treelet]
        final = bin_of[unit_treelet]
    else:
        unit_order = final = unit_treelet
    node_key = unit_order[units.node_unit]
    order = np.lexsort((np.arange(n), node_key))
    starts = np.searchsorted(final[units.node_unit][order], np.arange(int(final.max()) + 2))
    params = {**image.params, "treelet_bytes": budget_bytes, "treelet_partition": method,
              "treelet_charge": float(charge)}
    return (topology.relaid(image, order, params),
            Treelets(method, budget_bytes, float(charge), starts.astype(np.int64), subtrees, node_size))
