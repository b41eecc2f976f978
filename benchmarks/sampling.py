"""Sampled frames (``--sample-tiles F``, issue 15/16) against the full frame: each figure's error,
the intervals' coverage and the host time saved, on Conference, Sponza and the room, at F = 0.25,
0.1 and 0.05, tail and continuation, L2 and treelets off and on, the input queue as configured
and scaled with F.

    RTECL_SCENES=../shared/scenes python benchmarks/sampling.py [--scenes conference,sponza,room]
        [--fractions 0.25,0.1,0.05] [--replicates 4] [--width 512] [--spp 16] [--queues full,scaled]
        [--json F] [--write-bounds] [--from-json]

Error: the replicates' mean against the full frame's figure, relative. Covered: the full
frame's figure lies in the 95% interval. Saved: the full frame's host seconds over the sampled
run's (its replicates run two at once on two cores), both measured in this run. A figure is
*bounded* at F where, in every configuration, its error is within ``BOUND`` or its interval
covers the full frame's value; ``--write-bounds`` writes the others, per F and per group (with
treelets or without), into rtecl/engine/sampling_bounds.json, which every sampled record then
cites (``unbounded``); ``--from-json`` summarises the rows a ``--json`` file holds again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
from pathlib import Path

from rtecl.accel import build
from rtecl.camera import camera_for
from rtecl.catalog import find_scene_file, load_scene
from rtecl.device import runtime
from rtecl.engine import EngineConfig, simulate
from rtecl.engine.tiles import BOUNDS_FILE, SampleParams
from rtecl.host.ao import AOParams

#: The figures validated: SPEC §5's and the per-ray invariants.
FIGURES = ("throughput_mrays", "cycles", "l1_hit_vertices", "l1_hit_nodes", "l2_hit_vertices", "l2_hit_nodes",
           "l1_bw_vertices_gbs", "l1_bw_nodes_gbs", "l2_bw_vertices_gbs", "l2_bw_nodes_gbs", "ray_bw_gbs",
           "fill_bw_gbs", "mem_bw_gbs", "latency_cycles", "rays_in_flight_mean",
           "node_bytes_per_ray", "vertex_bytes_per_ray", "triangle_tests_per_ray", "queue_switches",
           "avg_queue_size", "crossings_per_ray")

#: The relative error within which a figure counts as bounded though its interval missed.
BOUND = 0.05

CONFIGS = {"L2 off, no treelets": dict(l2=False, treelets=False), "L2 on, treelets": dict(l2=True, treelets=True)}


def _scenes(names):
    for name in names:
        if name != "room" and not find_scene_file(name):
            print(f"{name}: not found in RTECL_SCENES, skipped")
            continue
        yield load_scene(name)


def compare(full: dict, sampled: dict) -> dict:
    """Per figure both records have: the relative error of the sample's mean and whether its
    interval covers the full frame's value."""
    out = {}
    spread = sampled["approximate"]["figures"]
    for k in FIGURES:
        f, s = full.get(k), sampled.get(k)
        if f is None or s is None or k not in spread or not f:
            continue
        lo, hi = spread[k]["interval"] or (s, s)
        out[k] = {"full": f, "sampled": s, "error": (s - f) / f, "covered": lo <= f <= hi}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="conference,sponza,room")
    ap.add_argument("--fractions", default="0.25,0.1,0.05")
    ap.add_argument("--replicates", type=int, default=4)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--queues", default="full,scaled")
    ap.add_argument("--json", default=None)
    ap.add_argument("--write-bounds", action="store_true")
    ap.add_argument("--from-json", action="store_true", help="summarise the rows --json holds, run nothing")
    args = ap.parse_args()
    fractions = [float(f) for f in args.fractions.split(",")]
    queues = args.queues.split(",")
    if args.from_json:
        return summarise(json.loads(Path(args.json).read_text())["rows"], fractions, queues, args)
    rt = runtime(None)
    ao = AOParams(spp=args.spp)
    rows = []
    print(f"on {rt.label}; {args.width}x{args.width}x{args.spp}, bkd, {args.replicates} replicates; error: the "
          f"replicates' mean against the full frame; covered: figures whose 95% interval holds the full frame's "
          f"value; saved: full host s / sampled host s", flush=True)
    print(f"{'scene':10} {'shader':12} {'config':20} {'F':>5} {'queue':6} {'saved':>6} {'covered':>8} "
          f"{'median |err| %':>14} {'worst figure (err %)':>34}", flush=True)
    for sc in _scenes(args.scenes.split(",")):
        cam = dataclasses.replace(camera_for(sc), width=args.width, height=args.width)
        img = build(sc, "bkd", progress=False)
        for shader in ("tail", "continuation"):
            for label, fields in CONFIGS.items():
                cfg = EngineConfig(**fields)
                full = simulate(sc, img, rt, cam, ao, cfg, shader=shader).record
                for f in fractions:
                    for queue in queues:
                        s = simulate(sc, img, rt, cam, ao, cfg, shader=shader,
                                     sample=SampleParams(f, args.replicates, queue)).record
                        cmp = compare(full, s)
                        errs = {k: abs(v["error"]) for k, v in cmp.items()}
                        worst = max(errs, key=errs.get)
                        covered = sum(v["covered"] for v in cmp.values())
                        saved = full["host_s"] / s["host_s"]
                        rows.append({"scene": sc.name, "shader": shader, "config": label, "fraction": f,
                                     "queue": queue, "saved": saved, "full_host_s": full["host_s"],
                                     "sampled_host_s": s["host_s"], "figures": cmp})
                        worst_text = f"{worst} ({100 * cmp[worst]['error']:+.1f})"
                        print(f"{sc.name:10} {shader:12} {label:20} {f:>5g} {queue:6} {saved:>5.1f}x "
                              f"{covered:>3}/{len(cmp):<4} {100 * statistics.median(errs.values()):>14.1f} "
                              f"{worst_text:>34}", flush=True)
    summarise(rows, fractions, queues, args)


def group(config: str) -> str:
    """A validated configuration's group in the bounds table: the treelets decide whether a
    sample keeps the figures (their queues gather fewer rays in a smaller frame)."""
    return "treelets" if CONFIGS[config]["treelets"] else "no treelets"


def summarise(rows, fractions, queues, args):
    """Per queue setting and group: each figure's median and worst error and its coverage at each
    fraction, the host time saved; the JSON and the bounds table where asked."""
    summary = {}
    for queue in queues:
        for g in ("no treelets", "treelets"):
            mine = [r for r in rows if r["queue"] == queue and group(r["config"]) == g]
            if not mine:
                continue
            print(f"\n{g} ({', '.join(sorted({r['config'] for r in mine}))}), queue {queue}: median |error| % / "
                  f"worst |error| % / coverage % over the configurations; * not bounded (worst above "
                  f"{100 * BOUND:g}% with its interval missing)")
            print(f"{'figure':24} " + " ".join(f"{'F = ' + format(f, 'g'):>22}" for f in fractions))
            for k in FIGURES:
                cells = []
                for f in fractions:
                    got = [r["figures"][k] for r in mine if r["fraction"] == f and k in r["figures"]]
                    if not got:
                        cells.append(f"{'-':>22}")
                        continue
                    e = [abs(x["error"]) for x in got]
                    loose = any(abs(x["error"]) > BOUND and not x["covered"] for x in got)
                    summary.setdefault(queue, {}).setdefault(g, {}).setdefault(f, {})[k] = {
                        "median_error": statistics.median(e), "worst_error": max(e),
                        "coverage": sum(x["covered"] for x in got) / len(got), "bounded": not loose}
                    cells.append(f"{100 * statistics.median(e):>6.1f} /{100 * max(e):>6.1f} /"
                                 f"{100 * sum(x['covered'] for x in got) / len(got):>4.0f}{'*' if loose else ' '}")
                print(f"{k:24} " + " ".join(cells))
            for f in fractions:
                saved = [r["saved"] for r in mine if r["fraction"] == f]
                if saved:
                    print(f"host time saved at F = {f:g}: median {statistics.median(saved):.1f}x "
                          f"({min(saved):.1f}-{max(saved):.1f}x)")
    if args.json and not args.from_json:
        Path(args.json).write_text(json.dumps({"rows": rows}, indent=1))
    if args.write_bounds:
        queue = SampleParams().queue
        table = {"queue": queue, "bound": BOUND, "replicates": args.replicates, "width": args.width,
                 "spp": args.spp, "scenes": sorted({r["scene"] for r in rows}),
                 "fractions": {f"{f:g}": {g: sorted(k for k, v in by_f[f].items() if not v["bounded"])
                                          for g, by_f in summary[queue].items() if f in by_f}
                               for f in fractions}}
        out = Path(__file__).resolve().parents[1] / "rtecl" / "engine" / BOUNDS_FILE
        out.write_text(json.dumps(table, indent=1) + "\n")
        print(f"wrote {out}")

if __name__ == "__main__":
    main()
