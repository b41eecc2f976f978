"""Several units on one scene (SPEC §7): throughput, DRAM traffic and L2 hit rate against the unit
count, at unlimited bandwidth and at a GPU memory of the design's era, for every scheduler; where
scaling stops (the busiest part); and the simulator's speed per unit count.

    python benchmarks/units.py [--scene conference] [--width 512] [--spp 16] [--l2-kb 1024]
                               [--memory both|unlimited|era] [--no-treelets] [--ports] [--json F]

Tail shaders, B-KD tree, treelets (or not), the L2 on; ``--ports``: the units study's finite
ports and banks (1 line request a cycle per L1, 1 L2 bank per 4 units). The full sweep (L2
sizes, treelets off) is ``rtecl reproduce --study units``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics

from rtecl.accel import build
from rtecl.camera import camera_for
from rtecl.study.runs import ERA_MEMORY, UNIT_COUNTS, ports_and_banks
from rtecl.catalog import find_scene_file, load_scene
from rtecl.device import runtime
from rtecl.engine import EngineConfig, simulate
from rtecl.host.ao import AOParams
from rtecl.host.scheduler import SCHEDULERS
from rtecl.study.units import l2_hit_rate


def busiest(rec) -> str:
    parts = {"traversal": rec["trav_utilisation"], "geometry": rec["geom_utilisation"]}
    if rec.get("dram_utilisation") is not None:
        parts["DRAM"] = rec["dram_utilisation"]
        parts["busiest channel"] = rec["dram_channel_utilisation_max"]
    return ", ".join(f"{k} {v:.0%}" for k, v in sorted(parts.items(), key=lambda kv: -kv[1]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="conference" if find_scene_file("conference") else "room")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--l2-kb", type=int, default=1024)
    ap.add_argument("--units", default=",".join(map(str, UNIT_COUNTS)))
    ap.add_argument("--memory", choices=("both", "unlimited", "era"), default="both",
                    help="unlimited bandwidth, the design era's memory (ERA_MEMORY), or both")
    ap.add_argument("--treelets", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--ports", action="store_true", help="finite L1 ports and L2 banks (ports_and_banks)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rt = runtime(None)
    sc = load_scene(args.scene)
    cam = dataclasses.replace(camera_for(sc), width=args.width, height=args.width)
    img = build(sc, "bkd", progress=True)
    counts = [int(n) for n in args.units.split(",")]
    print(f"{sc.name}: {sc.triangle_count:,} triangles, {cam.width}x{cam.height}x{args.spp}, tail, "
          f"{'treelets' if args.treelets else 'no treelets'}, L2 {args.l2_kb} kB"
          f"{', 1 port per L1, 1 L2 bank per 4 units' if args.ports else ''}, on {rt.label}", flush=True)
    records = []
    memories = {"both": ({}, ERA_MEMORY), "unlimited": ({},), "era": (ERA_MEMORY,)}[args.memory]
    for memory in memories:
        label = f"{memory['mem_gbs']:g} GB/s over {memory['mem_channels']} channels" if memory else "unlimited bandwidth"
        for scheduler in SCHEDULERS if args.treelets else ("lazy",):
            print(f"\n{label}, {scheduler}")
            print(f"{'units':>5} {'Mrays/s':>8} {'speedup':>7} {'DRAM GB/s':>9} {'util.':>6} {'L2 hit %':>8} "
                  f"{'mem lat mean/p99':>17} {'switches/unit':>13} {'krays/host s':>12}  busiest")
            one = None
            for n in counts:
                cfg = EngineConfig(units=n, treelets=args.treelets, l2=True, l2_kb=args.l2_kb, scheduler=scheduler,
                                   **memory, **(ports_and_banks(n) if args.ports else {}))
                rec = simulate(sc, img, rt, cam, AOParams(spp=args.spp), cfg, shader="tail").record
                rec["memory"] = label
                records.append(rec)
                one = one or rec
                util = rec["dram_utilisation"]
                print(f"{n:>5} {rec['throughput_mrays']:>8.1f} {rec['throughput_mrays'] / one['throughput_mrays']:>6.2f}x "
                      f"{rec['mem_bw_gbs']:>9.1f} {'-' if util is None else f'{util:.0%}':>6} {l2_hit_rate(rec):>8.1f} "
                      f"{rec['mem_latency_mean']:>8.0f} / {rec['mem_latency_p99']:>6.0f} "
                      f"{(rec['queue_switches'] or 0) / n:>13,.0f} {rec['sim_rays_per_host_s'] / 1e3:>12.0f}  {busiest(rec)}",
                      flush=True)
    speed = {n: statistics.median(r["sim_rays_per_host_s"] for r in records if r["units"] == n) for n in counts}
    if 1 in speed and 8 in speed:
        print(f"\nsimulated rays per host second, medians over the runs: 1 unit {speed[1]:,.0f}, "
              f"8 units {speed[8]:,.0f}: {speed[8] / speed[1]:.2f}x (target at least 0.7x)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=1)


if __name__ == "__main__":
    main()
