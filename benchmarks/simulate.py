"""The engine on Conference beside SPEC §6's published figures, the design's claims checked under
each accounting of memory traffic, the treelet partitions, the input queue's capacity, and the
simulator's own speed.

    python benchmarks/simulate.py [--scenes conference,room] [--width 512] [--spp 16] [--json F]
    python benchmarks/simulate.py --speed [--repeat 3] [--study-time]
    python benchmarks/simulate.py --fidelity [--preset seed2010] [--out DIR] [--jobs 2]

For each scene (default: conference from RTECL_SCENES when present, and the built-in default):
the treelet partitions (greedy, cost, merged: count, mean fill, quartiles); both shader models x
L2 off/on on the B-KD tree, without treelets (Table 1) and with treelets and the lazy scheduler
(Table 2), for Conference beside the published figures; the claims of SPEC §6; host time with
treelets against without (limit 2x). For the first scene: latency and rays in flight against the
input queue's capacity for both shaders, and a check that launches of 20,000 cycles change no
counter.

``--speed``: the simulator's own speed (issue 8's gates), medians of ``--repeat`` runs: simulated
rays per host second for every shader x L2 x treelets configuration and for 8 units, per scene,
a column per CPU runtime that builds (the default device's first; ``--device`` times one);
then, per scene, tail L2 in 2 and 4 bands on the host's cores (``--parts``, approximate): the
host time saved and how far each figure moved; with ``--study-time``, the wall time of the
whole default ``rtecl reproduce`` on this machine.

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
from rtecl.engine.limits import host_cores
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


#: Issue 8's gates: simulated rays per host second for Conference tail L2 on without treelets,
#: the fraction of it with treelets, and the default study's wall time.
SPEED_GATE, TREELET_FRACTION, STUDY_GATE_S = 700_000, 0.7, 8 * 60


def speed(names, rts, width, spp, repeat, study_time):
    """Simulated rays per host second, medians of ``repeat`` runs, per scene and configuration,
    a column per runtime (the runs of one configuration alternate between runtimes, so a slow
    spell of the machine hits them alike); then the split runs and the gates on the first."""
    import statistics
    import subprocess
    import sys
    import tempfile

    from rtecl.opencl.probe import runtime_label

    configs = [(sh, l2, tl, 1) for tl in (False, True) for sh in ("tail", "continuation") for l2 in (False, True)]
    configs += [("tail", True, False, 8), ("tail", True, True, 8)]
    ao = AOParams(spp=spp)
    heads = [runtime_label(rt.device)[:22] for rt in rts]
    for name in names:
        sc = load_scene(name)
        cam = dataclasses.replace(camera_for(sc), width=width, height=width)
        img = build(sc, "bkd", progress=True)
        print(f"\n{sc.name}: {sc.triangle_count:,} triangles, {width}x{width}x{spp}, B-KD tree; simulated rays per "
              f"host second (host s), median of {repeat}, on " + "; ".join(rt.label for rt in rts))
        print(f"{'shader':13} {'L2':>3} {'treelets':>8} {'units':>5} " + " ".join(f"{h:>24}" for h in heads)
              + ("  ratio" if len(rts) > 1 else ""))
        exact = {}  # the first runtime's runs of each configuration
        for shader, l2, tl, units in configs:
            cfg = EngineConfig(l2=l2, treelets=tl, units=units)
            for rt in rts:
                simulate(sc, img, rt, dataclasses.replace(cam, width=16, height=16), AOParams(spp=1), cfg,
                         shader=shader)  # compile and warm up: not timed
            runs = [[] for _ in rts]
            for _ in range(repeat):
                for i, rt in enumerate(rts):
                    runs[i].append(simulate(sc, img, rt, cam, ao, cfg, shader=shader).record)
            exact[(shader, l2, tl, units)] = runs[0]
            sp = [statistics.median(r["sim_rays_per_host_s"] for r in rs) for rs in runs]
            cells = [f"{v:,.0f} ({statistics.median(r['host_s'] for r in rs):.2f})" for v, rs in zip(sp, runs)]
            print(f"{shader:13} {'on' if l2 else 'off':>3} {'on' if tl else 'off':>8} {units:>5} "
                  + " ".join(f"{c:>24}" for c in cells) + (f"  {sp[1] / sp[0]:.2f}x" if len(rts) > 1 else ""),
                  flush=True)
        speeds = {k: statistics.median(r["sim_rays_per_host_s"] for r in runs) for k, runs in exact.items()}
        base, with_tl = speeds[("tail", True, False, 1)], speeds[("tail", True, True, 1)]
        print(f"{sc.name} on {rts[0].label}: tail L2 on {base:,.0f} rays/host s (gate {SPEED_GATE:,}: "
              f"{'meets' if base >= SPEED_GATE else 'falls short'}); with treelets {with_tl / base:.2f}x of it "
              f"(gate {TREELET_FRACTION}x: {'meets' if with_tl >= TREELET_FRACTION * base else 'falls short'}); "
              f"8 units {speeds[('tail', True, False, 8)] / base:.2f}x")
        split_check(sc, img, rts[0], cam, ao, repeat, exact)
    if study_time:
        with tempfile.TemporaryDirectory() as out:
            t = time.perf_counter()
            done = subprocess.run([sys.executable, "-m", "rtecl.cli", "reproduce", "--out", out],
                                  capture_output=True, text=True)
            wall = time.perf_counter() - t
        print(f"\nrtecl reproduce (the default study, --jobs {os.cpu_count()}): {wall / 60:.1f} min wall "
              f"(gate {STUDY_GATE_S / 60:.0f} min: {'meets' if wall <= STUDY_GATE_S else 'falls short'}); "
              f"exit {done.returncode}" + ("" if done.returncode == 0 else f": {done.stderr.strip().splitlines()[-1]}"))


#: Bands of the split runs (rtecl.engine.bands) and the figures compared with the exact run's:
#: hit rates in points, the rest in per cent.
SPLIT_PARTS = (2, 4)
SPLIT_POINTS = ("l1_hit_nodes", "l1_hit_vertices", "l2_hit_nodes", "l2_hit_vertices")
SPLIT_PERCENT = ("cycles", "fill_bytes", "latency_cycles", "mem_latency_mean")


def split_check(sc, img, rt, cam, ao, repeat, exact):
    """One frame in bands on the host's cores (``--parts``) against the exact runs just made
    (``exact`` by configuration): the median host time of each and their ratio, and how far
    each figure moved."""
    import statistics

    print(f"\n{sc.name}: one frame in bands on {host_cores()} cores (--parts, approximate) against the exact "
          f"model above; host s medians of {repeat}, figure differences (hit rates in points, the rest in %)")
    print(f"{'shader':6} {'treelets':>8} {'parts':>5} {'host s':>7} {'speedup':>7} {'bands host s':>20}  "
          + " ".join(f"{k:>16}" for k in SPLIT_POINTS + SPLIT_PERCENT))
    for tl in (False, True):
        ref = exact[("tail", True, tl, 1)]
        ref_s = statistics.median(r["host_s"] for r in ref)
        for parts in SPLIT_PARTS:
            runs = [simulate(sc, img, rt, cam, ao, EngineConfig(l2=True, treelets=tl), parts=parts).record
                    for _ in range(repeat)]
            host_s = statistics.median(r["host_s"] for r in runs)
            # The bands of the median run: how evenly the work was cut.
            bands = "/".join(f"{p['host_s']:.1f}" for p in sorted(runs, key=lambda r: r["host_s"])[len(runs) // 2]["approximate"]["bands"])
            a, e = runs[0], ref[0]
            diffs = [f"{a[k] - e[k]:+.2f}pt" for k in SPLIT_POINTS]
            diffs += [f"{(a[k] / e[k] - 1) * 100:+.1f}%" if e[k] else "-" for k in SPLIT_PERCENT]
            print(f"{'tail':6} {'on' if tl else 'off':>8} {parts:>5} {host_s:>7.2f} {ref_s / host_s:>6.2f}x {bands:>20}  "
                  + " ".join(f"{d:>16}" for d in diffs), flush=True)


def speed_runtimes(spec):
    """``--speed``'s runtimes: the one named, else the default device first and then every other
    CPU runtime that builds (the others printed with their reason)."""
    import pyopencl as cl

    from rtecl.device import all_devices, usable

    first = runtime(spec)
    if spec is not None:
        return [first]
    devs = all_devices()
    return [first] + [runtime(str(i)) for i in usable(report=print)
                      if devs[i].int_ptr != first.device.int_ptr and devs[i].type & cl.device_type.CPU]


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
    ap.add_argument("--speed", action="store_true", help="only the simulator's speed (issue 8's gates)")
    ap.add_argument("--repeat", type=int, default=3, help="--speed: runs per configuration (the median)")
    ap.add_argument("--study-time", action="store_true", help="--speed: also time the whole default study")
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
        speed(names, speed_runtimes(args.device), args.width, args.spp, args.repeat, args.study_time)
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
