"""Traversal speed: rtecl's functional kernels against Embree (embreex) on the very same rays.

    python benchmarks/traversal.py [SCENE] [--spp 4] [--repeat 3] [--device D]

SCENE defaults to `conference` from RTECL_SCENES, else the built-in default. Prints build seconds
per structure (a fresh build, not the cache) and image size, then Mrays/s of primary rays
(closest hit) and AO rays (any hit) per structure and for Embree on the very same rays, and the
ratio rtecl / Embree. Medians of --repeat runs. Embree runs on one thread (embreex); rtecl uses
every compute unit of the device.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np

from rtecl.accel import STRUCTURES, BuildParams, build
from rtecl.camera import camera_for
from rtecl.catalog import find_scene_file, load_scene
from rtecl.device import runtime
from rtecl.host.ao import AOParams, ao_rays
from rtecl.trace import Tracer


def embree_scene(scene):
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    es = rtcs.EmbreeScene()
    TriangleMesh(es, scene.triangles)
    return es


def embree_time(es, rays, any_hit):
    o, d = np.ascontiguousarray(rays[:, 0:3]), np.ascontiguousarray(rays[:, 4:7])
    dist = np.ascontiguousarray(rays[:, 7])
    t0 = time.perf_counter()
    out = es.run(o, d, dists=dist, query="OCCLUDED" if any_hit else "INTERSECT")
    return time.perf_counter() - t0, np.asarray(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", nargs="?", default=None)
    ap.add_argument("--spp", type=int, default=4, help="AO rays per pixel to time (default 4)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", default=None)
    ap.add_argument("--accel", action="append", choices=list(STRUCTURES),
                    help="structures to time (default: all)")
    ap.add_argument("--vertex-layout", default="copies", choices=["copies", "indexed"])
    args = ap.parse_args()
    name = args.scene or ("conference" if find_scene_file("conference") else None)
    scene = load_scene(name)
    rt = runtime(args.device)
    cam = camera_for(scene)
    primary = cam.rays()
    print(f"scene {scene.name}: {scene.triangle_count:,} triangles ({scene.dropped_degenerate:,} degenerate dropped), "
          f"{cam.width}x{cam.height}, device {rt.name}")

    images = {}
    params = BuildParams(vertex_layout=args.vertex_layout)
    with tempfile.TemporaryDirectory() as tmp:
        for accel in args.accel or STRUCTURES:
            img = build(scene, accel, params, cache_dir=tmp)
            images[accel] = img
            s = img.stats
            print(f"build {accel:5}: {s.build_s:6.2f} s  {s.nodes:,} nodes, depth {s.max_depth}, "
                  f"{s.bytes / 2**20:.1f} MiB, SAH {s.sah_cost:.1f}")

    ref = Tracer(next(iter(images.values())), rt).trace(primary)
    ao, _ = ao_rays(scene, primary, ref.t, ref.prim, np.arange(len(primary)), AOParams(spp=args.spp))
    es = embree_scene(scene)
    sets = {"primary": (primary, False), "AO": (ao, True)}
    rows = []
    for label, (rays, any_hit) in sets.items():
        et = statistics.median(embree_time(es, rays, any_hit)[0] for _ in range(args.repeat))
        e_mrays = len(rays) / et / 1e6
        for accel, img in images.items():
            tracer = Tracer(img, rt)
            tracer.trace(rays[:4096], any_hit=any_hit)
            kt = statistics.median(tracer.trace(rays, any_hit=any_hit).kernel_s for _ in range(args.repeat))
            rows.append((label, accel, len(rays), len(rays) / kt / 1e6, e_mrays))
    print(f"\n{'rays':8} {'accel':6} {'count':>10} {'rtecl Mrays/s':>14} {'embree Mrays/s':>15} {'ratio':>7}")
    for label, accel, n, m, e in rows:
        print(f"{label:8} {accel:6} {n:>10,} {m:>14.2f} {e:>15.2f} {m / e:>7.2f}x")
    best = max((r for r in rows if r[0] == "AO"), key=lambda r: r[3])
    print(f"\nbest AO structure: {best[1]}, {best[3]:.2f} Mrays/s = {best[3] / best[4]:.2f}x embree "
          f"(target >= 1.0x; embree on one thread, rtecl on {rt.device.max_compute_units} compute units)")


if __name__ == "__main__":
    main()
