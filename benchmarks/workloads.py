"""The design study's eight B-KD configurations (SPEC §6: shader model x L2 x treelets) on one
scene under the AO workload and the diffuse one (issue 15/16), side by side: what incoherent
path-traced bounces do to the engine's figures.

    RTECL_SCENES=../shared/scenes python benchmarks/workloads.py [--scene conference] [--width 512]
        [--spp 16] [--diffuse-spp 8] [--depth 2] [--json F]

Both workloads run the same frame and camera; the diffuse one traces --diffuse-spp paths of
--depth bounces per pixel (closest-hit, unbounded), AO --spp occlusion rays of 0.1 diagonals.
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
from rtecl.host.diffuse import DiffuseParams

COLUMNS = (("Mrays/s", "throughput_mrays", "{:.1f}"), ("L1 hit v/n %", ("l1_hit_vertices", "l1_hit_nodes"), "{:.0f}"),
           ("L2 hit v/n %", ("l2_hit_vertices", "l2_hit_nodes"), "{:.0f}"), ("node B/ray", "node_bytes_per_ray", "{:.0f}"),
           ("vertex B/ray", "vertex_bytes_per_ray", "{:.0f}"), ("fill GB/s", "fill_bw_gbs", "{:.2f}"),
           ("latency Mcyc", "latency_cycles", "{:.2f}"), ("rays", "rays", "{:,}"))


def _cell(rec, key, fmt):
    keys = key if isinstance(key, tuple) else (key,)
    vals = [rec.get(k) for k in keys]
    if any(v is None for v in vals):
        return "-"
    scale = 1e-6 if key == "latency_cycles" else 1
    return "/".join(fmt.format(v * scale) for v in vals)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="conference" if find_scene_file("conference") else "room")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--diffuse-spp", type=int, default=8)
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rt = runtime(None)
    sc = load_scene(args.scene)
    cam = dataclasses.replace(camera_for(sc), width=args.width, height=args.width)
    img = build(sc, "bkd", progress=True)
    workloads = {"ao": AOParams(spp=args.spp), "diffuse": DiffuseParams(spp=args.diffuse_spp, depth=args.depth)}
    print(f"{sc.name}: {sc.triangle_count:,} triangles, {cam.width}x{cam.height}, bkd, on {rt.label}; ao: {args.spp} "
          f"AO rays per pixel; diffuse: {args.diffuse_spp} paths of {args.depth} bounces per pixel", flush=True)
    print(f"{'configuration':28} {'workload':8} " + " ".join(f"{c[0]:>13}" for c in COLUMNS), flush=True)
    records = []
    for shader in ("continuation", "tail"):
        for l2 in (False, True):
            for tl in (False, True):
                for name, params in workloads.items():
                    rec = simulate(sc, img, rt, cam, params, EngineConfig(l2=l2, treelets=tl), shader=shader).record
                    records.append(rec)
                    label = f"{shader} L2 {'on' if l2 else 'off'} treelets {'on' if tl else 'off'}"
                    print(f"{label:28} {name:8} " + " ".join(f"{_cell(rec, k, f):>13}" for _, k, f in COLUMNS),
                          flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=1)


if __name__ == "__main__":
    main()
