"""A built acceleration structure as one flat byte image (see ``rtecl.layouts`` for the layout)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from rtecl import layouts as L


@dataclasses.dataclass(frozen=True)
class BuildStats:
    """What ``rtecl scene info`` reports per structure."""

    nodes: int
    leaves: int
    max_depth: int
    bytes: int
    sah_cost: float
    build_s: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class AccelImage:
    """Header, node records, triangle records and (vertex layout INDEXED) shared vertices of one
    structure, plus its build statistics.

    ``nodes`` has the layout's node dtype, ``triangles`` the vertex layout's triangle dtype in
    leaf order (TRIANGLE or TRI_INDEX), ``vertices`` VERTEX records (INDEXED only), ``instances``
    INSTANCE records (two-level images only). ``params`` are the builder parameters it was built
    with (part of the cache key).
    """

    layout: L.Layout
    header: np.ndarray  # shape (), IMAGE_HEADER
    nodes: np.ndarray
    triangles: np.ndarray
    stats: BuildStats
    params: dict
    instances: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, L.INSTANCE))
    vertices: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, L.VERTEX))

    @staticmethod
    def assemble(layout, nodes, triangles, root, max_depth, lo, hi, stats, params,
                 instances=None, vertices=None) -> "AccelImage":
        """Fill in the header (offsets, counts) for the records; ``triangles`` are TRIANGLE
        records (vertex layout COPIES) or TRI_INDEX records naming ``vertices`` (INDEXED)."""
        layout = L.Layout(layout)
        vertex_layout = next((k for k, dt in L.TRIANGLE_DTYPES.items() if dt == triangles.dtype), None)
        if nodes.dtype != L.NODE_DTYPES[layout] or vertex_layout is None:
            raise TypeError("nodes/triangles do not have the layout's dtypes")
        vertices = np.zeros(0, L.VERTEX) if vertices is None else vertices
        if vertex_layout == L.VertexLayout.COPIES and len(vertices):
            raise TypeError("TRIANGLE records carry their vertices: no shared vertices go with them")
        h = np.zeros((), L.IMAGE_HEADER)
        h["magic"] = L.IMAGE_MAGIC
        h["layout"] = int(layout)
        h["vertex_layout"] = int(vertex_layout)
        h["node_count"] = len(nodes)
        h["tri_count"] = len(triangles)
        h["node_offset"] = L.align_up(L.IMAGE_HEADER.itemsize)
        h["tri_offset"] = L.align_up(int(h["node_offset"]) + nodes.nbytes)
        end = L.align_up(int(h["tri_offset"]) + triangles.nbytes)
        if len(vertices):
            h["vert_offset"], h["vert_count"] = end, len(vertices)
            end = L.align_up(end + vertices.nbytes)
        h["root"] = root
        h["max_depth"] = max_depth
        h["lo"] = lo
        h["hi"] = hi
        instances = np.zeros(0, L.INSTANCE) if instances is None else instances
        h["inst_offset"] = end
        h["inst_count"] = len(instances)
        total = L.align_up(end + instances.nbytes)
        stats = dataclasses.replace(stats, bytes=total)
        return AccelImage(layout, h, nodes, triangles, stats, dict(params), instances, vertices)

    @property
    def vertex_layout(self) -> L.VertexLayout:
        return L.VertexLayout(int(self.header["vertex_layout"]))

    @property
    def nbytes(self) -> int:
        return L.align_up(int(self.header["inst_offset"]) + self.instances.nbytes)

    def _sections(self):
        """(header offset field, records) of every record section after the header."""
        return (("node_offset", self.nodes), ("tri_offset", self.triangles),
                ("vert_offset", self.vertices), ("inst_offset", self.instances))

    def to_bytes(self) -> np.ndarray:
        """The image as one uint8 array: what the device buffer holds, byte for byte."""
        buf = np.zeros(self.nbytes, np.uint8)
        buf[: L.IMAGE_HEADER.itemsize] = np.frombuffer(self.header.tobytes(), np.uint8)
        for field, records in self._sections():
            at = int(self.header[field])
            buf[at : at + records.nbytes] = records.view(np.uint8).reshape(-1)
        return buf

    @staticmethod
    def from_bytes(buf: np.ndarray, stats: BuildStats, params: dict) -> "AccelImage":
        """Inverse of ``to_bytes``; checks the magic and the layouts."""
        buf = np.ascontiguousarray(buf, dtype=np.uint8)
        h = np.frombuffer(buf[: L.IMAGE_HEADER.itemsize].tobytes(), L.IMAGE_HEADER)[0]
        if int(h["magic"]) != L.IMAGE_MAGIC:
            raise ValueError("not an rtecl acceleration-structure image (bad magic)")
        layout = L.Layout(int(h["layout"]))

        def records(offset, count, dtype):
            at = int(h[offset])
            return np.frombuffer(buf[at : at + int(h[count]) * dtype.itemsize].tobytes(), dtype).copy()

        tri_dtype = L.TRIANGLE_DTYPES[L.VertexLayout(int(h["vertex_layout"]))]
        return AccelImage(layout, np.array(h), records("node_offset", "node_count", L.NODE_DTYPES[layout]),
                          records("tri_offset", "tri_count", tri_dtype), stats, dict(params),
                          records("inst_offset", "inst_count", L.INSTANCE),
                          records("vert_offset", "vert_count", L.VERTEX))

    def triangle_vertices(self) -> np.ndarray:
        """Every triangle record's vertices, float32 (T, 3, 3), in record order, either layout."""
        t = self.triangles
        if self.vertex_layout == L.VertexLayout.INDEXED:
            return self.vertices["p"][t["v"]]
        return np.stack([t["v0"], t["v1"], t["v2"]], axis=1)

    def save(self, path) -> None:
        """Write the image to an ``.npz`` (no pickles)."""
        np.savez(
            path,
            image=self.to_bytes(),
            stats=np.array(json.dumps(self.stats.as_dict())),
            params=np.array(json.dumps(self.params, sort_keys=True)),
        )

    @staticmethod
    def load(path) -> "AccelImage":
        with np.load(path, allow_pickle=False) as z:
            stats = BuildStats(**json.loads(str(z["stats"])))
            params = json.loads(str(z["params"]))
            return AccelImage.from_bytes(z["image"], stats, params)
