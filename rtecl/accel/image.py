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
    """Header, node records and triangle records of one structure, plus its build statistics.

    ``nodes`` has the layout's node dtype, ``triangles`` the TRIANGLE dtype in leaf order,
    ``instances`` INSTANCE records (two-level images only).
    ``params`` are the builder parameters it was built with (part of the cache key).
    """

    layout: L.Layout
    header: np.ndarray  # shape (), IMAGE_HEADER
    nodes: np.ndarray
    triangles: np.ndarray
    stats: BuildStats
    params: dict
    instances: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, L.INSTANCE))

    @staticmethod
    def assemble(layout, nodes, triangles, root, max_depth, lo, hi, stats, params,
                 instances=None) -> "AccelImage":
        """Fill in the header (offsets, counts) for node and triangle records."""
        layout = L.Layout(layout)
        if nodes.dtype != L.NODE_DTYPES[layout] or triangles.dtype != L.TRIANGLE:
            raise TypeError("nodes/triangles do not have the layout's dtypes")
        h = np.zeros((), L.IMAGE_HEADER)
        h["magic"] = L.IMAGE_MAGIC
        h["layout"] = int(layout)
        h["node_count"] = len(nodes)
        h["tri_count"] = len(triangles)
        h["node_offset"] = L.align_up(L.IMAGE_HEADER.itemsize)
        h["tri_offset"] = L.align_up(int(h["node_offset"]) + nodes.nbytes)
        h["root"] = root
        h["max_depth"] = max_depth
        h["lo"] = lo
        h["hi"] = hi
        instances = np.zeros(0, L.INSTANCE) if instances is None else instances
        h["inst_offset"] = L.align_up(int(h["tri_offset"]) + triangles.nbytes)
        h["inst_count"] = len(instances)
        total = L.align_up(int(h["inst_offset"]) + instances.nbytes)
        stats = dataclasses.replace(stats, bytes=total)
        return AccelImage(layout, h, nodes, triangles, stats, dict(params), instances)

    @property
    def nbytes(self) -> int:
        return L.align_up(int(self.header["inst_offset"]) + self.instances.nbytes)

    def to_bytes(self) -> np.ndarray:
        """The image as one uint8 array: what the device buffer holds, byte for byte."""
        buf = np.zeros(self.nbytes, np.uint8)
        buf[: L.IMAGE_HEADER.itemsize] = np.frombuffer(self.header.tobytes(), np.uint8)
        no, to = int(self.header["node_offset"]), int(self.header["tri_offset"])
        buf[no : no + self.nodes.nbytes] = self.nodes.view(np.uint8).reshape(-1)
        buf[to : to + self.triangles.nbytes] = self.triangles.view(np.uint8).reshape(-1)
        io = int(self.header["inst_offset"])
        buf[io : io + self.instances.nbytes] = self.instances.view(np.uint8).reshape(-1)
        return buf

    @staticmethod
    def from_bytes(buf: np.ndarray, stats: BuildStats, params: dict) -> "AccelImage":
        """Inverse of ``to_bytes``; checks the magic and the layout."""
        buf = np.ascontiguousarray(buf, dtype=np.uint8)
        h = np.frombuffer(buf[: L.IMAGE_HEADER.itemsize].tobytes(), L.IMAGE_HEADER)[0]
        if int(h["magic"]) != L.IMAGE_MAGIC:
            raise ValueError("not an rtecl acceleration-structure image (bad magic)")
        layout = L.Layout(int(h["layout"]))
        ndt = L.NODE_DTYPES[layout]
        no, to = int(h["node_offset"]), int(h["tri_offset"])
        nodes = np.frombuffer(buf[no : no + int(h["node_count"]) * ndt.itemsize].tobytes(), ndt)
        tris = np.frombuffer(
            buf[to : to + int(h["tri_count"]) * L.TRIANGLE.itemsize].tobytes(), L.TRIANGLE
        )
        io = int(h["inst_offset"])
        inst = np.frombuffer(buf[io : io + int(h["inst_count"]) * L.INSTANCE.itemsize].tobytes(), L.INSTANCE)
        return AccelImage(layout, np.array(h), nodes.copy(), tris.copy(), stats, dict(params), inst.copy())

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
