"""Traversal speed: rtecl's functional kernels against Embree (embreex) on the very same rays,
on every OpenCL device that builds (PoCL and Intel's CPU runtime side by side), in one run.

    python benchmarks/traversal.py [SCENE] [--spp 4] [--repeat 5] [--device D ...] [--accel A ...]
                                   [--vertex-layout copies|indexed] [--vec-type-hint auto|on|off]

SCENE defaults to `conference` from RTECL_SCENES, else the built-in default. Prints per
structure the cold build seconds (a fresh build, not the cache) and the image size, then Mrays/s
of primary rays (closest hit) and AO rays (any hit) per structure on each device (default: every
device that builds; a device that cannot is named with its reason) and for Embree, and the
ratio rtecl / Embree. Every repeat runs Embree and then every structure on every device on the
same rays, so that a slow spell of the machine hits them alike; the figures are medians over
--repeat. Embree runs on one thread (embreex); rtecl on every compute unit of the device.
``busy`` is the process CPU time over the wall time of a trace call (the compute units rtecl
got: on a shared virtual machine another process or steal may take a core, which halves rtecl's
figure but not Embree's).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time

import numpy as np

from rtecl.accel import STRUCTURES, BuildParams, build
from rtecl.camera import camera_for
from rtecl.catalog import find_scene_file, load_scene
from rtecl.device import runtime, usable
from rtecl.opencl.probe import runtime_label
from rtecl.host.ao import AOParams, ao_rays
from rtecl.trace import Tracer


def embree_scene(scene):
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    es = rtcs.EmbreeScene()
    TriangleMesh(es, scene.triangles)
    return es


def embree_time(es, rays, any_hit):
    """Wall seconds of one Embree run (one thread)."""
    o, d = np.ascontiguousarray(rays[:, 0:3]), np.ascontiguousarray(rays[:, 4:7])
    dist = np.ascontiguousarray(rays[:, 7])
    t0 = time.perf_counter()
    es.run(o, d, dists=dist, query="OCCLUDED" if any_hit else "INTERSECT")
    return time.perf_counter() - t0


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def rtecl_time(tracer, rays, any_hit):
    """(kernel seconds, compute units busy) of one trace: the process CPU time over the wall time
    of the whole call (copies included)."""
    c0, t0 = _cpu_s(), time.perf_counter()
    kernel_s = tracer.trace(rays, any_hit=any_hit).kernel_s
    return kernel_s, (_cpu_s() - c0) / (time.perf_counter() - t0)


def devices(specs):
    """The runtimes to time: those named, else every device that builds (the others printed
    with their reason)."""
    return [runtime(d) for d in specs] if specs else [runtime(str(i)) for i in usable(report=print)]


def measure(scene, rts, spp=4, repeat=5, accels=None, vertex_layout="copies", hint=None):
    """Cold build seconds per structure, then Mrays/s of primary and AO rays per structure on each
    runtime and for Embree on the same rays: (builds {accel: BuildStats}, rows of (kind, accel,
    rays, [(Mrays/s, busy) per runtime], Embree Mrays/s))."""
    cam = camera_for(scene)
    primary = cam.rays()
    images = {}
    params = BuildParams(vertex_layout=vertex_layout)
    with tempfile.TemporaryDirectory() as tmp:
        for accel in accels or STRUCTURES:
            images[accel] = build(scene, accel, params, cache_dir=tmp)

    tracers = {(a, i): Tracer(img, rt, vec_type_hint=hint) for a, img in images.items() for i, rt in enumerate(rts)}
    ref = next(iter(tracers.values())).trace(primary)
    ao, _ = ao_rays(scene, primary, ref.t, ref.prim, np.arange(len(primary)), AOParams(spp=spp))
    es = embree_scene(scene)
    rows = []
    for kind, rays, any_hit in (("primary", primary, False), ("AO", ao, True)):
        for tracer in tracers.values():
            tracer.trace(rays[:4096], any_hit=any_hit)  # compile and first touch
        embree, wall, busy = [], {k: [] for k in tracers}, {k: [] for k in tracers}
        for _ in range(repeat):  # interleaved: a slow spell hits every contender
            embree.append(embree_time(es, rays, any_hit))
            for k, tracer in tracers.items():
                w, b = rtecl_time(tracer, rays, any_hit)
                wall[k].append(w)
                busy[k].append(b)
        e = len(rays) / statistics.median(embree) / 1e6
        for a in images:
            speeds = [(len(rays) / statistics.median(wall[(a, i)]) / 1e6, statistics.median(busy[(a, i)]))
                      for i in range(len(rts))]
            rows.append((kind, a, len(rays), speeds, e))
    return {a: img.stats for a, img in images.items()}, rows


def best_ao(rows, i):
    """The AO row whose structure is fastest on runtime ``i``."""
    return max((r for r in rows if r[0] == "AO"), key=lambda r: r[3][i][0])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", nargs="?", default=None)
    ap.add_argument("--spp", type=int, default=4, help="AO rays per pixel to time (default 4)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--device", action="append", help="devices to time (default: every one that builds)")
    ap.add_argument("--accel", action="append", choices=list(STRUCTURES),
                    help="structures to time (default: all)")
    ap.add_argument("--vertex-layout", default="copies", choices=["copies", "indexed"])
    ap.add_argument("--vec-type-hint", default="auto", choices=["auto", "on", "off"],
                    help="build the trace kernel with vec_type_hint(float4): where it pays (auto), or on or off "
                         "everywhere, to measure it")
    args = ap.parse_args()
    hint = {"auto": None, "on": True, "off": False}[args.vec_type_hint]
    name = args.scene or ("conference" if find_scene_file("conference") else None)
    scene = load_scene(name)
    rts = devices(args.device)
    cam = camera_for(scene)
    print(f"scene {scene.name}: {scene.triangle_count:,} triangles ({scene.dropped_degenerate:,} degenerate dropped), "
          f"{cam.width}x{cam.height}; devices: " + "; ".join(f"{runtime_label(rt.device)} ({rt.label})" for rt in rts))
    builds, rows = measure(scene, rts, args.spp, args.repeat, args.accel, args.vertex_layout, hint)
    for accel, s in builds.items():
        print(f"build {accel:5}: {s.build_s:6.2f} s  {s.nodes:,} nodes, depth {s.max_depth}, "
              f"{s.bytes / 2**20:.1f} MiB, SAH {s.sah_cost:.1f}")
    heads = [runtime_label(rt.device)[:22] for rt in rts]
    print(f"\nMrays/s (ratio to embree, compute units busy), medians of {args.repeat}")
    print(f"{'rays':8} {'accel':6} {'count':>10} " + " ".join(f"{h:>24}" for h in heads) + f" {'embree':>7}")
    for kind, accel, n, speeds, e in rows:
        cells = [f"{m:6.2f} ({m / e:4.2f}x, {b:4.2f})" for m, b in speeds]
        print(f"{kind:8} {accel:6} {n:>10,} " + " ".join(f"{c:>24}" for c in cells) + f" {e:>7.2f}")
    for i, rt in enumerate(rts):
        best = best_ao(rows, i)
        m, b = best[3][i]
        print(f"best AO structure on {runtime_label(rt.device)}: {best[1]}, {m:.2f} Mrays/s = {m / best[4]:.2f}x embree "
              f"(gate >= 1.0x, goal 1.5x; embree on one thread, rtecl on {rt.device.max_compute_units} compute "
              f"units, {b:.2f} busy)")


if __name__ == "__main__":
    main()
