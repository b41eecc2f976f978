"""What shared (indexed) vertices would do to the L1 vertex cache: a what-if on a recorded trace.

    python benchmarks/vertex_sharing.py [SCENE] [--width 128] [--spp 16] [--shader tail]

rtecl's triangle records carry their own copies of their three vertices (48 B), so neighbouring
triangles never share a vertex line. This runs one frame on the engine, records every vertex
request, and replays the requests through the plain LRU model twice: as recorded, and with
each (triangle, corner) mapped to one 16 B slot per distinct vertex position (slots in first-use
order of the leaf-ordered triangles, as an indexed mesh laid out for the tree would be). It
prints both hit rates (merged requests count as hits here: the LRU model has no timing) beside
the engine's own (hits / requests, merged ones not counted as hits).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from rtecl.accel import build
from rtecl.camera import camera_for
from rtecl.catalog import find_scene_file, load_scene
from rtecl.device import runtime
from rtecl.engine import EngineConfig
from rtecl.engine.frame import run_frame
from rtecl.engine.lru_reference import replay
from rtecl.engine.machine import Engine
from rtecl.host.ao import AOParams
from rtecl.host.shaders import SHADERS


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=None)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--shader", default="tail", choices=sorted(SHADERS))
    args = ap.parse_args()
    name = args.scene or ("conference" if find_scene_file("conference") else "room")
    sc = load_scene(name)
    cam = dataclasses.replace(camera_for(sc), width=args.width, height=args.width)
    img = build(sc, "bkd", progress=True)
    cfg = EngineConfig()
    requests = cam.width * cam.height * (1 + args.spp) * 64  # ample: about 20 per ray are seen
    eng = Engine(img, runtime(None), cfg, trace_capacity=requests)
    frame = run_frame(eng, SHADERS[args.shader](sc, cam.rays(), AOParams(spp=args.spp)), progress=True)
    trace = eng.trace()
    c = frame.counters
    if len(trace) >= requests:
        raise SystemExit("trace buffer full: lower --width")
    v = trace[trace[:, 0] == 1, 1].astype(np.int64)
    sets, ways, line = cfg.cache_geometry("l1_vertex")
    hits, misses = replay(v, sets, ways, line)
    t = img.triangles
    corners = np.stack([t["v0"], t["v1"], t["v2"]], 1).reshape(-1, 3)
    _, first, inverse = np.unique(corners, axis=0, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    slot = rank[inverse.reshape(-1)][(v - int(img.header["tri_offset"])) // 16]
    shits, smisses = replay(slot * 16, sets, ways, line)
    print(f"{sc.name}, {cam.width}x{cam.height}x{args.spp}, {args.shader}: {len(v):,} vertex requests; "
          f"{len(first):,} distinct vertices in {len(corners):,} corners")
    print(f"  engine L1 vertex hit rate (merged not counted): {100 * c['l1_vertex_hit'] / c['l1_vertex_access']:.1f}%")
    print(f"  LRU replay, per-triangle vertex copies:         {100 * hits / (hits + misses):.1f}%")
    print(f"  LRU replay, shared vertices:                     {100 * shits / (shits + smisses):.1f}%")


if __name__ == "__main__":
    main()
