"""The engine on Conference beside SPEC §6's published figures, and the simulator's own speed.

    python benchmarks/simulate.py [--scenes conference,room] [--width 512] [--spp 16] [--json F]

For each scene (default: conference from RTECL_SCENES when present, and the built-in default):
both shader models x L2 off/on on the B-KD tree without treelets, one table per scene; for
Conference the published figures stand beside ours with the difference. Then the simulator's
speed (simulated rays and cycles per host second) and a check that the launch length does not
move the statistics: the first configuration again with launches 10x shorter.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

from rtecl.accel import build
from rtecl.camera import camera_for
from rtecl.catalog import find_scene_file, load_scene
from rtecl.device import runtime
from rtecl.engine import EngineConfig, simulate
from rtecl.host.ao import AOParams

CONFIGS = [("continuation", False), ("continuation", True), ("tail", False), ("tail", True)]

#: SPEC §6, Conference without treelets: (shader, l2) -> figures.
PUBLISHED = {
    ("continuation", False): dict(l1_hit_vertices=68, l1_hit_nodes=53, l1_bw_vertices_gbs=6.7,
                                  l1_bw_nodes_gbs=4.7, mem_bw_gbs=4.4, latency_cycles=6.0e6,
                                  throughput_mrays=47.8),
    ("continuation", True): dict(l1_hit_vertices=69, l1_hit_nodes=55, l1_bw_vertices_gbs=15.7,
                                 l1_bw_nodes_gbs=11.0, l2_hit_vertices=95, l2_hit_nodes=84,
                                 l2_bw_vertices_gbs=4.8, l2_bw_nodes_gbs=4.9, mem_bw_gbs=4.2,
                                 latency_cycles=2.7e6, throughput_mrays=112.4),
    ("tail", False): dict(l1_hit_vertices=76, l1_hit_nodes=64, l1_bw_vertices_gbs=8.3,
                          l1_bw_nodes_gbs=5.8, mem_bw_gbs=4.4, latency_cycles=4.9e6,
                          throughput_mrays=61.1),
    ("tail", True): dict(l1_hit_vertices=78, l1_hit_nodes=67, l1_bw_vertices_gbs=16.3,
                         l1_bw_nodes_gbs=11.2, l2_hit_vertices=93, l2_hit_nodes=79,
                         l2_bw_vertices_gbs=3.6, l2_bw_nodes_gbs=3.7, mem_bw_gbs=4.1,
                         latency_cycles=2.6e6, throughput_mrays=117.4),
}

ROWS = [
    ("L1 hit vertices %", "l1_hit_vertices", "{:.1f}"), ("L1 hit nodes %", "l1_hit_nodes", "{:.1f}"),
    ("L1 bw vertices GB/s", "l1_bw_vertices_gbs", "{:.1f}"), ("L1 bw nodes GB/s", "l1_bw_nodes_gbs", "{:.1f}"),
    ("L2 hit vertices %", "l2_hit_vertices", "{:.1f}"), ("L2 hit nodes %", "l2_hit_nodes", "{:.1f}"),
    ("L2 bw vertices GB/s", "l2_bw_vertices_gbs", "{:.1f}"), ("L2 bw nodes GB/s", "l2_bw_nodes_gbs", "{:.1f}"),
    ("ray bw GB/s", "ray_bw_gbs", "{:.2f}"), ("memory bw GB/s", "mem_bw_gbs", "{:.1f}"),
    ("latency Mcycles", "latency_cycles", "{:.2f}"), ("throughput Mrays/s", "throughput_mrays", "{:.1f}"),
    ("trav unit busy %", "trav_utilisation", "{:.1f}"), ("geom unit busy %", "geom_utilisation", "{:.1f}"),
    ("threads occupied", "mean_threads_occupied", "{:.1f}"),
    ("host s", "host_s", "{:.1f}"), ("sim krays/host s", "sim_rays_per_host_s", "{:.0f}"),
    ("sim Mcycles/host s", "sim_cycles_per_host_s", "{:.1f}"),
]
SCALE = {"latency_cycles": 1e-6, "trav_utilisation": 100, "geom_utilisation": 100,
         "sim_rays_per_host_s": 1e-3, "sim_cycles_per_host_s": 1e-6}


def cell(rec, key, fmt, published=None):
    v = rec.get(key)
    if v is None:
        return "-"
    s = fmt.format(v * SCALE.get(key, 1))
    if published and key in published:
        p = published[key] * SCALE.get(key, 1)
        s += f" / {fmt.format(p)} ({(v * SCALE.get(key, 1) - p):+.1f})"
    return s


def table(name, recs, published):
    heads = [f"{sh} L2 {'on' if l2 else 'off'}" for sh, l2 in CONFIGS]
    width = 30 if published else 20
    print(f"\n{name}" + ("  (ours / published (difference))" if published else ""))
    print(f"{'':22}" + "".join(f"{h:>{width}}" for h in heads))
    for label, key, fmt in ROWS:
        cells = [cell(r, key, fmt, published.get(c) if published else None) for c, r in zip(CONFIGS, recs)]
        print(f"{label:22}" + "".join(f"{x:>{width}}" for x in cells))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default=None, help="comma-separated (default: conference if present, and room)")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--device", default=None)
    ap.add_argument("--json", default=None, help="write every record to this JSON file")
    args = ap.parse_args()
    names = args.scenes.split(",") if args.scenes else (
        (["conference"] if find_scene_file("conference") else []) + ["room"])
    rt = runtime(args.device)
    ao = AOParams(spp=args.spp)
    everything = []
    for name in names:
        sc = load_scene(name)
        cam = dataclasses.replace(camera_for(sc), width=args.width, height=args.height or args.width)
        img = build(sc, "bkd", progress=True)
        print(f"{sc.name}: {sc.triangle_count:,} triangles, {cam.width}x{cam.height}x{args.spp}, "
              f"B-KD tree, no treelets, on {rt.name}", flush=True)
        recs = []
        for shader, l2 in CONFIGS:
            run = simulate(sc, img, rt, cam, ao, EngineConfig(l2=l2), shader=shader, progress=True)
            recs.append(run.record)
            print(f"  {shader:12} L2 {'on ' if l2 else 'off'}: {run.record['throughput_mrays']:.1f} Mrays/s, "
                  f"{run.record['host_s']:.1f} host s", flush=True)
        table(sc.name, recs, PUBLISHED if sc.name == "conference" else None)
        everything += recs
        if name == names[0]:
            base = EngineConfig(l2=CONFIGS[0][1])
            short = dataclasses.replace(base, launch_cycles=base.launch_cycles // 10)
            rec = simulate(sc, img, rt, cam, ao, short, shader=CONFIGS[0][0]).record
            print(f"\nlaunch length {short.launch_cycles:,} instead of {base.launch_cycles:,} cycles "
                  f"({CONFIGS[0][0]}, L2 {'on' if CONFIGS[0][1] else 'off'}):")
            worst = 0.0
            for key in ("cycles", "throughput_mrays", "l1_hit_vertices", "l1_hit_nodes", "mem_bw_gbs",
                        "latency_cycles"):
                a, b = recs[0][key], rec[key]
                rel = abs(b - a) / abs(a) if a else 0.0
                worst = max(worst, rel)
                print(f"  {key:18} {a:14.4g} {b:14.4g}  {rel:.3%}")
            print(f"  largest difference {worst:.3%}: {'within' if worst <= 0.01 else 'NOT within'} 1%")
    total_rays = sum(r["rays"] for r in everything)
    total_s = sum(r["host_s"] for r in everything)
    print(f"\nsimulator speed: {total_rays:,} rays in {total_s:.1f} host s = "
          f"{total_rays / total_s:,.0f} simulated rays per host second (median per run "
          f"{sorted(r['sim_rays_per_host_s'] for r in everything)[len(everything) // 2]:,.0f})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(everything, f, indent=1)


if __name__ == "__main__":
    main()
