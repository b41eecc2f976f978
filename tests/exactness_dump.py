"""The exactness dump: 72 small frames over every structure, both vertex layouts, both shaders,
the L2 and treelets on and off, several units, schedulers and finite memory with open rows, each
frame's every counter, cycles, channel bytes, latency histogram and image. Taken before and after
a change that must not move a figure, the two dumps must be equal.

    python tests/exactness_dump.py --out before.json [--device D]
    python tests/cross_runtime.py --compare before.json after.json
"""

from __future__ import annotations

import argparse
import json
import sys

from cross_runtime import compact, run_outcome

STRUCTURES = ("bkd", "bkd16", "nbvh", "cbvh", "bvh4", "cwbvh")


def runs() -> dict:
    """name: (scene, structure, vertex layout, shader, EngineConfig fields)."""
    out = {}
    for i, accel in enumerate(STRUCTURES):  # 48: every structure x shader x L2 x treelets
        layout = ("copies", "indexed")[i % 2]
        for shader in ("tail", "continuation"):
            for l2 in (False, True):
                for tl in (False, True):
                    out[f"{accel} {layout} {shader} l2={int(l2)} treelets={int(tl)}"] = (
                        "room:0.02", accel, layout, shader, {"l2": l2, "treelets": tl})
    for shader in ("tail", "continuation"):  # 8: two-level
        for l2 in (False, True):
            for tl in (False, True):
                out[f"bkd2 copies {shader} l2={int(l2)} treelets={int(tl)}"] = (
                    "foliage:0.05", "bkd2", "copies", shader, {"l2": l2, "treelets": tl})
    for units in (2, 4):  # 16: several units, schedulers, memory
        for sched in ("lazy", "lazy-per-unit", "largest"):
            out[f"bkd units={units} {sched}"] = ("room:0.02", "bkd", "copies", "tail",
                                                 {"l2": True, "treelets": True, "units": units, "scheduler": sched})
        out[f"cbvh units={units} 6 channels 177.4 GB/s"] = ("room:0.02", "cbvh", "copies", "continuation",
                                                           {"l2": True, "units": units, "mem_channels": 6,
                                                            "mem_gbs": 177.4})
        out[f"bvh4 units={units} 2 channels rows"] = ("room:0.02", "bvh4", "indexed", "tail",
                                                     {"units": units, "mem_channels": 2, "mem_row_bytes": 2048})
        out[f"cwbvh units={units} treelets defer spill"] = ("room:0.02", "cwbvh", "copies", "tail",
                                                           {"units": units, "treelets": True,
                                                            "treelet_crossing": "defer", "stack_spill": True,
                                                            "stack_entries": 4})
        out[f"nbvh units={units} area-aware queue 256"] = ("foliage:0.05", "nbvh2", "copies", "continuation",
                                                          {"units": units, "trav_planes_per_cycle": 4,
                                                           "queue_capacity": 256})
        out[f"bkd16 units={units} greedy treelets 8 kB"] = ("room:0.02", "bkd16", "indexed", "tail",
                                                           {"units": units, "treelets": True, "treelet_kb": 8,
                                                            "treelet_partition": "greedy"})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    from tqdm import tqdm

    from rtecl.device import runtime

    rt = runtime(args.device)
    table = runs()
    outcomes = {name: run_outcome(rt, *spec, width=48, height=48, spp=4)
                for name, spec in tqdm(table.items(), desc="exactness dump", unit="run")}
    with open(args.out, "w") as f:
        json.dump({"provenance": rt.provenance(), "outcomes": compact(outcomes)}, f, sort_keys=True)
    print(f"{len(outcomes)} runs on {rt.label}: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
