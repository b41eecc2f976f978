"""The engine on Conference beside SPEC §6's published figures, the spec's claims checked, and
the simulator's own speed.

    python benchmarks/simulate.py [--scenes conference,room] [--width 512] [--spp 16] [--json F]

For each scene (default: conference from RTECL_SCENES when present, and the built-in default):
both shader models x L2 off/on on the B-KD tree, without treelets (Table 1) and with treelets
and the lazy scheduler (Table 2); for Conference the published figures stand beside ours with
the difference. Then each of SPEC §6's claims, as holds / does not hold with its figures; the
simulator's speed (simulated rays and cycles per host second, treelets against none); and a
check that the launch length does not move the statistics (launches 10x shorter).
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
from rtecl.published import CONFERENCE

CONFIGS = [("continuation", False), ("continuation", True), ("tail", False), ("tail", True)]

ROWS = [
    ("L1 hit vertices %", "l1_hit_vertices", "{:.1f}"), ("L1 hit nodes %", "l1_hit_nodes", "{:.1f}"),
    ("L1 bw vertices GB/s", "l1_bw_vertices_gbs", "{:.1f}"), ("L1 bw nodes GB/s", "l1_bw_nodes_gbs", "{:.1f}"),
    ("L2 hit vertices %", "l2_hit_vertices", "{:.1f}"), ("L2 hit nodes %", "l2_hit_nodes", "{:.1f}"),
    ("L2 bw vertices GB/s", "l2_bw_vertices_gbs", "{:.1f}"), ("L2 bw nodes GB/s", "l2_bw_nodes_gbs", "{:.1f}"),
    ("ray bw GB/s", "ray_bw_gbs", "{:.2f}"), ("memory bw GB/s", "mem_bw_gbs", "{:.1f}"),
    ("latency Mcycles", "latency_cycles", "{:.2f}"), ("queue switches", "queue_switches", "{:.0f}"),
    ("avg. queue size", "avg_queue_size", "{:.0f}"), ("throughput Mrays/s", "throughput_mrays", "{:.1f}"),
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
        d = v * SCALE.get(key, 1) - p
        s += f" / {fmt.format(p)} ({d:+.0f})" if abs(d) >= 1000 else f" / {fmt.format(p)} ({d:+.1f})"
    return s


def table(name, recs, published):
    heads = [f"{sh} L2 {'on' if l2 else 'off'}" for sh, l2 in CONFIGS]
    width = 30 if published else 20
    print(f"\n{name}" + ("  (ours / published (difference))" if published else ""))
    print(f"{'':22}" + "".join(f"{h:>{width}}" for h in heads))
    for label, key, fmt in ROWS:
        cells = [cell(r, key, fmt, published.get(c) if published else None) for c, r in zip(CONFIGS, recs)]
        print(f"{label:22}" + "".join(f"{x:>{width}}" for x in cells))


def check_claims(by):
    """SPEC §6's claims on one scene's eight runs ``by[(shader, l2, treelets)]``: lines to print."""
    out = []

    def say(ok, claim, figures):
        out.append(f"  {'holds        ' if ok else 'does not hold'}  {claim}: {figures}")

    r = {k: v["throughput_mrays"] for k, v in by.items()}
    ups = {sh: r[(sh, True, False)] / r[(sh, False, False)] for sh in ("tail", "continuation")}
    say(all(1.3 <= u <= 2.3 for u in ups.values()), "the L2 speeds the scene up 1.3-2.3x without treelets",
        ", ".join(f"{sh} {u:.2f}x" for sh, u in ups.items()))
    rows = []
    ok = True
    for l2 in (False, True):
        for tl in (False, True):
            t, c = by[("tail", l2, tl)], by[("continuation", l2, tl)]
            fast = t["throughput_mrays"] >= 0.95 * c["throughput_mrays"]
            hits = t["l1_hit_vertices"] > c["l1_hit_vertices"] and t["l1_hit_nodes"] > c["l1_hit_nodes"]
            ok &= fast and hits
            rows.append(f"L2 {'on' if l2 else 'off'} treelets {'on' if tl else 'off'}: "
                        f"{t['throughput_mrays']:.1f} vs {c['throughput_mrays']:.1f} Mrays/s, L1 "
                        f"{t['l1_hit_vertices']:.0f}/{t['l1_hit_nodes']:.0f} vs "
                        f"{c['l1_hit_vertices']:.0f}/{c['l1_hit_nodes']:.0f}%")
    say(ok, "tail is about as fast as continuations or faster, with higher L1 hit rates", "; ".join(rows))
    rows, ok_hits, ok_mem, growth = [], True, True, []
    for sh in ("tail", "continuation"):
        for l2 in (False, True):
            a, b = by[(sh, l2, False)], by[(sh, l2, True)]
            ca, cb = a["counters"], b["counters"]
            mem = lambda c: c["mem_line_bytes"] + c["ray_bytes_read"] + c["result_bytes_written"] + c["treelet_ray_bytes"]
            ray = lambda c: c["ray_bytes_read"] + c["result_bytes_written"] + c["treelet_ray_bytes"]
            ok_hits &= b["l1_hit_vertices"] > a["l1_hit_vertices"] and b["l1_hit_nodes"] > a["l1_hit_nodes"]
            ok_mem &= mem(cb) < mem(ca)
            growth.append(ray(cb) / ray(ca))
            rows.append(f"{sh} L2 {'on' if l2 else 'off'}: L1 {a['l1_hit_vertices']:.0f}/{a['l1_hit_nodes']:.0f} -> "
                        f"{b['l1_hit_vertices']:.0f}/{b['l1_hit_nodes']:.0f}%, memory {mem(ca) / 2**20:.1f} -> "
                        f"{mem(cb) / 2**20:.1f} MiB, ray traffic x{growth[-1]:.1f}")
    say(ok_hits, "treelets raise L1 hit rates", "; ".join(r.split(", memory")[0] for r in rows))
    say(ok_mem, "treelets cut total memory traffic", "; ".join(r.split(": ")[0] + ": " + r.split(", ")[1] for r in rows))
    say(all(5 <= g <= 20 for g in growth), "ray traffic grows about tenfold with treelets",
        ", ".join(f"x{g:.1f}" for g in growth))
    rows, ok = [], True
    for l2 in (False, True):
        t, c = by[("tail", l2, True)], by[("continuation", l2, True)]
        fewer = c["queue_switches"] / max(t["queue_switches"], 1)
        larger = t["avg_queue_size"] / max(c["avg_queue_size"], 1e-9)
        ok &= 5 <= fewer <= 20 and 5 <= larger <= 20
        rows.append(f"L2 {'on' if l2 else 'off'}: {t['queue_switches']:,} vs {c['queue_switches']:,} switches "
                    f"({fewer:.1f}x fewer), queues {t['avg_queue_size']:.0f} vs {c['avg_queue_size']:.0f} ({larger:.1f}x larger)")
    say(ok, "with treelets tail makes about 10x fewer and 10x larger queue switches", "; ".join(rows))
    lat = [v["latency_cycles"] for v in by.values()]
    say(min(lat) >= 1e6, "per-ray latency is millions of cycles",
        f"{min(lat) / 1e6:.2f} to {max(lat) / 1e6:.2f} Mcycles")
    return out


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
              f"B-KD tree, on {rt.name}", flush=True)
        by = {}
        for treelets in (False, True):
            for shader, l2 in CONFIGS:
                run = simulate(sc, img, rt, cam, ao, EngineConfig(l2=l2, treelets=treelets),
                               shader=shader, progress=True)
                by[(shader, l2, treelets)] = run.record
                print(f"  {shader:12} L2 {'on ' if l2 else 'off'} treelets {'on ' if treelets else 'off'}: "
                      f"{run.record['throughput_mrays']:.1f} Mrays/s, {run.record['host_s']:.1f} host s", flush=True)
        conf = sc.name == "conference"
        for tl, title in ((False, "Table 1: no treelets"), (True, "Table 2: treelets, lazy scheduler")):
            pub = {c: CONFERENCE[c + (tl,)] for c in CONFIGS} if conf else None
            table(f"{sc.name}, {title}", [by[c + (tl,)] for c in CONFIGS], pub)
        print(f"\n{sc.name}: SPEC §6's claims")
        print("\n".join(check_claims(by)))
        host = {tl: sum(by[c + (tl,)]["host_s"] for c in CONFIGS) for tl in (False, True)}
        print(f"\nhost time with treelets / without: {host[True]:.1f} / {host[False]:.1f} s = "
              f"{host[True] / host[False]:.2f}x (limit 2x)")
        everything += list(by.values())
        if name == names[0]:
            base = EngineConfig(l2=CONFIGS[0][1])
            short = dataclasses.replace(base, launch_cycles=base.launch_cycles // 10)
            rec = simulate(sc, img, rt, cam, ao, short, shader=CONFIGS[0][0]).record
            ref = by[CONFIGS[0] + (False,)]
            print(f"\nlaunch length {short.launch_cycles:,} instead of {base.launch_cycles:,} cycles "
                  f"({CONFIGS[0][0]}, L2 {'on' if CONFIGS[0][1] else 'off'}):")
            worst = 0.0
            for key in ("cycles", "throughput_mrays", "l1_hit_vertices", "l1_hit_nodes", "mem_bw_gbs",
                        "latency_cycles"):
                a, b = ref[key], rec[key]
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
