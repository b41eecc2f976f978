"""Vertex layouts (``rtecl.layouts.VertexLayout``): how an image's triangle records hold their
vertices. Builders emit TRIANGLE records (COPIES); ``records`` turns them into the chosen layout.

INDEXED shares each distinct vertex (equal float32 bits) between the triangles that use it: a
16 B TRI_INDEX record per triangle, then the VERTEX records in the order in which the triangle
records first use them, so that the vertices of neighbouring leaves stay neighbours in memory.
Hits do not change: the kernels test the very same float32 vertices.
"""

from __future__ import annotations

import numpy as np

from rtecl import layouts as L


def records(triangles: np.ndarray, layout: L.VertexLayout) -> tuple[np.ndarray, np.ndarray | None]:
    """(triangle records, shared VERTEX records or None) of TRIANGLE records in ``layout``."""
    if layout == L.VertexLayout.COPIES:
        return triangles, None
    corners = np.stack([triangles["v0"], triangles["v1"], triangles["v2"]], axis=1).reshape(-1, 3)
    bits = np.ascontiguousarray(corners).view(np.uint32)
    # Sort corners by their bits; runs of equal bits are one vertex, numbered by first use.
    order = np.lexsort((bits[:, 2], bits[:, 1], bits[:, 0]))
    s = bits[order]
    new_run = np.r_[True, np.any(s[1:] != s[:-1], axis=1)]
    run = np.cumsum(new_run) - 1
    first_use = np.full(int(run[-1]) + 1 if len(run) else 0, len(corners), np.int64)
    np.minimum.at(first_use, run, order)
    rank = np.empty(len(first_use), np.int64)
    rank[np.argsort(first_use, kind="stable")] = np.arange(len(first_use))
    vertex_of = np.empty(len(corners), np.int64)
    vertex_of[order] = rank[run]
    vertices = np.zeros(len(first_use), L.VERTEX)
    vertices["p"][rank] = corners[first_use]
    index = np.zeros(len(triangles), L.TRI_INDEX)
    index["v"] = vertex_of.reshape(-1, 3)
    index["prim"] = triangles["prim"]
    return index, vertices
