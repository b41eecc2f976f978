"""The in-memory scene every other part works on: flat triangles plus instance information."""

from __future__ import annotations

import dataclasses
import functools
import hashlib

import numpy as np


@dataclasses.dataclass(frozen=True)
class Instance:
    """One placement of a mesh of the input's scene graph (kept for the two-level hierarchy).

    ``first``/``count`` give the instance's triangles in ``Scene.triangles`` (after flattening,
    before the degenerate ones were dropped the range is in file order, see ``Scene.prim_ids``).
    """

    mesh: str
    transform: np.ndarray  # (4, 4) float64, object to world
    first: int
    count: int


@dataclasses.dataclass(frozen=True)
class Scene:
    """A triangle scene in world space.

    ``triangles`` holds only triangles of non-zero area, shape (T, 3, 3) float32 (triangle, corner,
    xyz). ``prim_ids[i]`` is the index of triangle i in the input (the order of the flattened
    file, counted before degenerate triangles were dropped); results report that index.
    """

    name: str
    source: str  # a file path, or "builtin:<name>"
    triangles: np.ndarray
    prim_ids: np.ndarray
    input_triangles: int
    dropped_degenerate: int
    instances: tuple = ()
    #: Object-space triangles of every mesh an instance places, by mesh name: float32 (K, 3, 3)
    #: in the mesh's own order (degenerate ones included). The two-level hierarchy builds its
    #: shared bottom trees from these.
    objects: dict = dataclasses.field(default_factory=dict)
    #: Each triangle's emitted radiance (float32 (T,), two-sided), or None: a scene without
    #: emitters. Only the built-in room has any (its lamps); no loader reads materials.
    emission: np.ndarray | None = None

    def __post_init__(self):
        t = self.triangles
        if t.ndim != 3 or t.shape[1:] != (3, 3) or t.dtype != np.float32:
            raise TypeError("Scene.triangles must be float32 of shape (T, 3, 3)")
        if self.prim_ids.shape != (len(t),) or self.prim_ids.dtype != np.int32:
            raise TypeError("Scene.prim_ids must be int32 of shape (T,)")

    @property
    def triangle_count(self) -> int:
        return len(self.triangles)

    @functools.cached_property  # a pass over every vertex: shaders ask for it per launch
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of all vertices, float32."""
        flat = self.triangles.reshape(-1, 3)
        return flat.min(axis=0), flat.max(axis=0)

    @functools.cached_property
    def diagonal(self) -> float:
        lo, hi = self.bounds
        return float(np.linalg.norm(hi.astype(np.float64) - lo))

    def digest(self) -> str:
        """Content hash of the geometry (and ids); the key of cached builds."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.triangles).tobytes())
        h.update(np.ascontiguousarray(self.prim_ids).tobytes())
        return h.hexdigest()

    def normals(self, prims: np.ndarray) -> np.ndarray:
        """Unit geometric normals (float32, (N, 3)) of triangles given by *file* index; -1 gives 0."""
        lookup = self._prim_lookup()
        prims = np.asarray(prims)
        idx = np.where(prims >= 0, lookup[np.clip(prims, 0, len(lookup) - 1)], -1)
        t = self.triangles[np.maximum(idx, 0)].astype(np.float64)
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        n[idx < 0] = 0
        return n.astype(np.float32)

    def emission_of(self, prims: np.ndarray) -> np.ndarray:
        """The emitted radiance (float64) of triangles given by *file* index (0 for none)."""
        if self.emission is None:
            return np.zeros(len(prims))
        lookup = self._prim_lookup()
        prims = np.asarray(prims)
        return np.where(prims >= 0, self.emission[lookup[np.clip(prims, 0, len(lookup) - 1)]], 0.0).astype(np.float64)

    @functools.cached_property
    def lights(self):
        """The emitters, for next-event rays: (rows of ``triangles`` that emit, the cumulative
        sum of their radiance x area, that sum: the lights' total), or None without emitters."""
        if self.emission is None or not np.any(self.emission > 0):
            return None
        rows = np.flatnonzero(self.emission > 0)
        t = self.triangles[rows].astype(np.float64)
        area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
        cdf = np.cumsum(area * self.emission[rows])
        return rows, cdf, float(cdf[-1])

    def _prim_lookup(self) -> np.ndarray:
        # Map file index -> row of `triangles` (-1 for dropped ones); cached on the frozen object.
        cached = self.__dict__.get("_lookup")
        if cached is None:
            cached = np.full(self.input_triangles, -1, np.int64)
            cached[self.prim_ids] = np.arange(len(self.prim_ids))
            object.__setattr__(self, "_lookup", cached)
        return cached
