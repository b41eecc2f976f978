"""Parameters of the acceleration-structure builders, each with a default, a unit and a help."""

from __future__ import annotations

import dataclasses
import math

from rtecl import layouts as L
from rtecl.errors import InputError

#: The kernels pack a BVH leaf's triangle count into 4 bits of its ref (kernels/trav.h); a
#: structure may hold fewer (``rtecl.accel.structures.Structure.max_leaf``).
MAX_LEAF_SIZE = 16

#: How a node is split (``BuildParams.split``).
SPLITS = ("sah", "spatial-median")

#: Vertex layouts by name (``rtecl.layouts.VertexLayout``, lower case).
VERTEX_LAYOUTS = tuple(v.name.lower() for v in L.VertexLayout)


@dataclasses.dataclass(frozen=True)
class BuildParams:
    """Builder configuration; part of the build cache key.

    The SAH costs are relative: only their ratio matters for the tree shape, and they scale the
    reported ``sah_cost``.
    """

    bins: int = dataclasses.field(default=32, metadata={
        "unit": "bins",
        "help": "centroid bins per axis and node for the binned SAH (a node of n < bins "
                "triangles gets n bins)",
    })
    max_leaf_size: int | None = dataclasses.field(default=None, metadata={
        "unit": "triangles",
        "help": "most triangles in a BVH leaf (1 to 16; cwbvh 1 to 3); smaller nodes become leaves only "
                "where the SAH says splitting does not pay (default: 4, cwbvh 3; the B-KD trees always "
                "have one per leaf)",
    })
    traversal_cost: float = dataclasses.field(default=1.0, metadata={
        "unit": "cost",
        "help": "SAH cost of visiting one inner node",
    })
    intersection_cost: float = dataclasses.field(default=1.0, metadata={
        "unit": "cost",
        "help": "SAH cost of one ray-triangle test",
    })
    split: str = dataclasses.field(default="sah", metadata={
        "unit": "name",
        "help": "sah: the binned SAH's cheapest split; spatial-median: the middle of the node's "
                "centroid bounds along their longest axis (its SAH cost still decides BVH leaves)",
    })
    vertex_layout: str = dataclasses.field(default="copies", metadata={
        "unit": "name",
        "help": "copies: 48 B triangle records with their own vertices; indexed: a 16 B record of "
                "three vertex indices per triangle, then shared 16 B vertices",
    })

    def __post_init__(self):
        for name in ("bins", "max_leaf_size"):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, int)) and value is not None:
                raise InputError(f"build parameter {name}: expected an integer, got {value!r}")
        if self.bins is None:
            raise InputError("build parameter bins: expected an integer, got None")
        if self.bins < 2:
            raise InputError(f"build parameter bins: must be at least 2, got {self.bins}")
        if self.vertex_layout not in VERTEX_LAYOUTS:
            raise InputError(f"build parameter vertex_layout: expected one of {', '.join(VERTEX_LAYOUTS)}, "
                             f"got {self.vertex_layout!r}")
        if self.split not in SPLITS:
            raise InputError(f"build parameter split: expected one of {', '.join(SPLITS)}, got {self.split!r}")
        if self.max_leaf_size is not None and not 1 <= self.max_leaf_size <= MAX_LEAF_SIZE:
            raise InputError(
                f"build parameter max_leaf_size: expected 1 to {MAX_LEAF_SIZE} (a leaf ref packs "
                f"its count in 4 bits), got {self.max_leaf_size}"
            )
        for name in ("traversal_cost", "intersection_cost"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value <= 0:
                raise InputError(f"build parameter {name}: must be a positive number, got {value!r}")
            # 1 and 1.0 must give the same cache key
            object.__setattr__(self, name, float(value))

    def as_dict(self) -> dict:
        """Plain JSON-able values by field name."""
        return dataclasses.asdict(self)
