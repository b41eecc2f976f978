"""The engine on Conference beside SPEC §6's published figures, the design's claims checked under
each accounting of memory traffic, the treelet partitions, the input queue's capacity, and the
simulator's own speed.

    python benchmarks/simulate.py [--scenes conference,room] [--width 512] [--spp 16] [--json F]
    python benchmarks/simulate.py --speed [--repeat 3] [--study-time] [--bands] [--traversal-spp N]
    python benchmarks/simulate.py --fidelity [--preset seed2010] [--out DIR] [--jobs 2]

For each scene (default: conference from RTECL_SCENES when present, and the built-in default):
the treelet partitions (greedy, cost, merged: count, mean fill, quartiles); both shader models x
L2 off/on on the B-KD tree, without treelets (Table 1) and with treelets and the lazy scheduler
(Table 2), for Conference beside the published figures; the claims of SPEC §6; host time with
treelets against without (limit 2x). For the first scene: latency and rays in flight against the
input queue's capacity for both shaders, and a check that launches of 20,000 cycles change no
counter.

``--speed``: the simulator's own speed against issue 16/16's gates and goals (benchmarks/speed.py).

``--fidelity`` (issue 13/16): the design study's eight B-KD runs of Conference under the defaults
and under ``--preset``, as campaigns in ``--out`` (resumable, ``--jobs`` at once); every published
cell beside both, marked calibration or validation, with the counts within tolerance and the
mechanism of each validation cell still off; the design's claims under both configurations and
both accountings of ray traffic; the crossings per ray the published ray column implies against
ours; then the held-out scenes (sponza, sibenik, foliage) under the preset, with their claims.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

from rtecl.accel import build
from rtecl.accel.treelets import PARTITIONS, partition
from rtecl.camera import camera_for
from rtecl.catalog import find_scene_file, load_scene
from rtecl.study.claims import CONFIGS, check
from rtecl.study.design import ROWS as DESIGN_ROWS, row_label
from rtecl.device import runtime
from rtecl.engine import EngineConfig, simulate
from rtecl.engine import launches as M
from rtecl.engine.frame import machine_counters
from rtecl.host.ao import AOParams
from rtecl.study.published import CONFERENCE

#: SPEC §6's rows (rtecl.study.design), then the units' business and the simulator's own speed:
#: (record key, format, scale, unit shown scaled, note).
ROWS = DESIGN_ROWS + (
    ("trav_utilisation", "{:.1f}", 100, "%", None), ("geom_utilisation", "{:.1f}", 100, "%", None),
    ("host_s", "{:.1f}", 1, None, None), ("sim_rays_per_host_s", "{:.0f}", 1e-3, "k", None),
)

#: Input queue capacities of the latency sweep (the default is 2**18).
CAPACITIES = (1 << 14, 1 << 16, 1 << 18, 1 << 20)


def cell(rec, key, fmt, scale, published=None):
    v = rec.get(key)
    if v is None:
        return "-"
    s = fmt.format(v * scale)
    if published and key in published:
        p = published[key] * scale
        d = v * scale - p
        s += f" / {fmt.format(p)} ({d:+.0f})" if abs(d) >= 1000 else f" / {fmt.format(p)} ({d:+.1f})"
    return s


def table(name, recs, published):
    heads = [f"{sh} L2 {'on' if l2 else 'off'}" for sh, l2 in CONFIGS]
    width = 30 if published else 20
    print(f"\n{name}" + ("  (ours / published (difference))" if published else ""))
    print(f"{'':44}" + "".join(f"{h:>{width}}" for h in heads))
    for key, fmt, scale, unit, note in ROWS:
        cells = [cell(r, key, fmt, scale, published.get(c) if published else None) for c, r in zip(CONFIGS, recs)]
        print(f"{row_label(key, unit, note)[:44]:44}" + "".join(f"{x:>{width}}" for x in cells))


def partitions(img, budget):
    print(f"\ntreelet partitions, {budget // 1024} kB budget (count, mean fill, bytes quartiles, seconds):")
    for method in PARTITIONS:
        t0 = time.perf_counter()
        s = partition(img, budget, method)[1].summary()
        print(f"  {method:6} {s['treelets']:>7,} treelets, mean fill {s['mean_fill']:6.1%}, quartiles "
              f"{s['bytes_p25']:.0f} / {s['bytes_median']:.0f} / {s['bytes_p75']:.0f} B, "
              f"{s['subtrees_mean']:.1f} subtrees each, {time.perf_counter() - t0:.2f} s")


def capacity_sweep(sc, img, rt, cam, ao):
    print("\ninput queue capacity (no treelets, L2 off): latency and mean rays in flight (Little's law)")
    print(f"{'capacity':>10} {'shader':>13} {'latency Mcycles':>16} {'rays in flight':>15} {'Mrays/s':>8}")
    for shader in ("tail", "continuation"):
        for cap in CAPACITIES:
            r = simulate(sc, img, rt, cam, ao, EngineConfig(queue_capacity=cap), shader=shader).record
            print(f"{cap:>10,} {shader:>13} {r['latency_cycles'] / 1e6:>16.2f} "
                  f"{r['rays_in_flight_mean']:>15,.0f} {r['throughput_mrays']:>8.1f}", flush=True)


def launch_check(sc, img, rt, cam, ao, by):
    print(f"\nlaunches of 20,000 cycles instead of the default ({M.default_launch_cycles(rt):,} on this device), treelets on:")
    for shader, l2 in CONFIGS[::3]:
        base = by[(shader, l2, True)]
        rec = simulate(sc, img, rt, cam, ao, EngineConfig(l2=l2, treelets=True, launch_cycles=20_000),
                       shader=shader).record
        la, lb = base["counters"]["launches"], rec["counters"]["launches"]
        a, b = machine_counters(base["counters"]), machine_counters(rec["counters"])
        diff = sorted(k for k in a if a[k] != b[k])
        print(f"  {shader} L2 {'on' if l2 else 'off'}: {la} -> {lb} launches; "
              + ("every machine counter equal" if not diff else f"counters differ: {', '.join(diff)}"))


HELD_OUT = ("sponza", "sibenik", "foliage")


def _design_bkd(run) -> bool:
    """The design study's eight B-KD runs (no area-aware variant)."""
    return run.accel == "bkd" and not dict(run.options).get("trav_planes_per_cycle")


def fidelity(args):
    """Issue 13/16's validation: the 88 published cells under the defaults and a preset."""
    from pathlib import Path

    from rtecl.study.campaign import reproduce
    from rtecl.study.design import design_records
    from rtecl.study.published import implied_crossings
    from rtecl.study.validation import frame_rays_match, report

    out = Path(args.out)
    configs = {}
    for name, preset in (("default", None), (args.preset, args.preset)):
        recs = reproduce(["conference"], out / name, jobs=args.jobs, spp=args.spp, device=args.device,
                         preset=preset, only=_design_bkd)
        configs[name] = design_records(recs)
        if configs[name] is None or not frame_rays_match(configs[name]):
            raise SystemExit(f"{name}: the eight design runs at the published frame are not all there")
    from rtecl.accel import BuildParams

    last = next(iter(configs[args.preset].values()))
    img = build(load_scene("conference"), last["accel"], BuildParams(vertex_layout=last["vertex_layout"]))
    mb = {"node_mb": img.nodes.nbytes / 2**20, "triangle_mb": (img.triangles.nbytes + img.vertices.nbytes) / 2**20,
          "l2_mb": last["config"]["l2_kb"] / 1024}
    print(f"\nConference: every published cell under the defaults and under {args.preset} "
          f"(ours; 'ok': within tolerance, hit rates ±10 points, the rest ±35%)\n")
    print(report(configs, mb))
    for name, by in configs.items():
        print(f"\n{name}: SPEC §6's claims")
        print("\n".join("  " + v.line() for v in check(by)))
        print(f"{name}: treelet crossings per ray, ours against what the published ray column implies "
              "(one 32 B store per ray and per crossing):")
        for c in CONFIGS:
            r = by[c + (True,)]
            implied = implied_crossings(CONFERENCE[c + (True,)])
            print(f"  {c[0]} L2 {'on' if c[1] else 'off'}: {r['crossings_per_ray']:.2f} against {implied:.2f}; "
                  f"or, at our crossings, {implied / r['crossings_per_ray']:.2f} moves of 32 B per crossing")
    held = reproduce(list(HELD_OUT), out / f"{args.preset}-held-out", jobs=args.jobs, spp=args.spp,
                     device=args.device, preset=args.preset, only=_design_bkd)
    for scene in HELD_OUT:
        by = design_records([r for r in held if r["scene"] == scene])
        if by is None:
            print(f"\n{scene}: skipped (not found or incomplete)")
            continue
        print(f"\n{scene} under {args.preset}: SPEC §6's claims")
        print("\n".join("  " + v.line() for v in check(by)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default=None, help="comma-separated (default: conference if present, and room)")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--device", default=None)
    ap.add_argument("--json", default=None, help="write every record to this JSON file")
    ap.add_argument("--speed", action="store_true",
                    help="only the simulator's speed against issue 16/16's gates (benchmarks/speed.py)")
    ap.add_argument("--repeat", type=int, default=3, help="--speed: runs per configuration (the median)")
    ap.add_argument("--study-time", action="store_true", help="--speed: also time the whole default study")
    ap.add_argument("--study-out", default=None, help="--speed --study-time: keep each runtime's records here")
    ap.add_argument("--bands", action="store_true", help="--speed: also the frame in bands (--parts)")
    ap.add_argument("--traversal-spp", type=int, default=4,
                    help="--speed: AO rays per pixel of the traversal figures (0: none)")
    ap.add_argument("--fidelity", action="store_true", help="issue 13/16's validation of a preset")
    ap.add_argument("--preset", default="seed2010", help="--fidelity: the preset validated")
    ap.add_argument("--out", default="fidelity", help="--fidelity: folder of the campaigns (resumable)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="--fidelity: runs at once")
    args = ap.parse_args()
    if args.fidelity:
        fidelity(args)
        return
    names = args.scenes.split(",") if args.scenes else (
        (["conference"] if find_scene_file("conference") else []) + ["room"])
    if args.speed:
        from speed import speed, speed_runtimes

        speed(names, speed_runtimes(args.device), args.width, args.spp, args.repeat, args.study_time,
              args.bands, args.traversal_spp, args.study_out)
        return
    rt = runtime(args.device)
    ao = AOParams(spp=args.spp)
    everything = []
    for name in names:
        sc = load_scene(name)
        cam = dataclasses.replace(camera_for(sc), width=args.width, height=args.height or args.width)
        img = build(sc, "bkd", progress=True)
        print(f"{sc.name}: {sc.triangle_count:,} triangles, {cam.width}x{cam.height}x{args.spp}, "
              f"B-KD tree, on {rt.label}", flush=True)
        partitions(img, EngineConfig().treelet_bytes)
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
        print("\n".join("  " + v.line() for v in check(by)))
        host = {tl: sum(by[c + (tl,)]["host_s"] for c in CONFIGS) for tl in (False, True)}
        print(f"\nhost time with treelets / without: {host[True]:.1f} / {host[False]:.1f} s = "
              f"{host[True] / host[False]:.2f}x (limit 2x)")
        everything += list(by.values())
        if name == names[0]:
            capacity_sweep(sc, img, rt, cam, ao)
            launch_check(sc, img, rt, cam, ao, by)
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
