"""Parameters of the acceleration-structure builders, each with a default, a unit and a help."""

from __future__ import annotations

import dataclasses
import math

from rtecl.errors import InputError

#: The kernels pack a BVH leaf's triangle count into 4 bits of its ref (kernels/trav.h).
MAX_LEAF_SIZE = 16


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
    max_leaf_size: int = dataclasses.field(default=4, metadata={
        "unit": "triangles",
        "help": "most triangles in a BVH leaf (1 to 16); smaller nodes become leaves only where the SAH "
                "says splitting does not pay (the B-KD tree always has one per leaf)",
    })
    traversal_cost: float = dataclasses.field(default=1.0, metadata={
        "unit": "cost",
        "help": "SAH cost of visiting one inner node",
    })
    intersection_cost: float = dataclasses.field(default=1.0, metadata={
        "unit": "cost",
        "help": "SAH cost of one ray-triangle test",
    })

    def __post_init__(self):
        for name in ("bins", "max_leaf_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise InputError(f"build parameter {name}: expected an integer, got {value!r}")
        if self.bins < 2:
            raise InputError(f"build parameter bins: must be at least 2, got {self.bins}")
        if not 1 <= self.max_leaf_size <= MAX_LEAF_SIZE:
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
