"""The engine on every OpenCL device here, side by side: the same Conference frame (the built-in
room without RTECL_SCENES) simulated on every CPU runtime that builds (PoCL, Intel's) and on
each GPU, its figures and host time per device, and whether every counter is bit-identical
across devices (exit status 1 if not). ``benchmarks/gpu_check.sh`` runs the exactness tests on
each GPU first.

    python benchmarks/gpu_check.py [--scene conference] [--width 512] [--spp 16] [--treelets]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import pyopencl as cl

from rtecl.accel import build
from rtecl.camera import camera_for
from rtecl.catalog import find_scene_file, load_scene
from rtecl.device import all_devices, runtime, usable
from rtecl.engine import EngineConfig, simulate
from rtecl.engine.frame import machine_counters
from rtecl.host.ao import AOParams

def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="conference" if find_scene_file("conference") else "room")
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--treelets", action="store_true")
    ap.add_argument("--devices", default=None,
                    help="comma-separated device indices (default: every device that builds, GPUs last)")
    args = ap.parse_args()
    devices = all_devices()
    if args.devices:
        chosen = [int(i) for i in args.devices.split(",")]
    else:
        ok = usable(report=print)
        gpus = [i for i in ok if devices[i].type & cl.device_type.GPU]
        chosen = [i for i in ok if not devices[i].type & cl.device_type.GPU] + gpus
        if not gpus:
            print("no GPU among the OpenCL devices (rtecl devices): the CPU runtimes alone")
    sc = load_scene(args.scene)
    cam = dataclasses.replace(camera_for(sc), width=args.width, height=args.width)
    img = build(sc, "bkd", progress=True)
    cfg = EngineConfig(l2=True, treelets=args.treelets)
    print(f"{sc.name}: {sc.triangle_count:,} triangles, {cam.width}x{cam.height}x{args.spp}, tail, L2 on, "
          f"treelets {'on' if args.treelets else 'off'}")
    rows, counters = [], {}
    for i in chosen:
        rt = runtime(str(i))
        t = time.perf_counter()
        simulate(sc, img, rt, dataclasses.replace(cam, width=16, height=16), AOParams(spp=1), cfg)  # compile
        compile_s = time.perf_counter() - t
        rec = simulate(sc, img, rt, cam, AOParams(spp=args.spp), cfg, shader="tail").record
        counters[rt.label] = machine_counters(rec["counters"])
        rows.append((rt.label, rec["throughput_mrays"], rec["l1_hit_nodes"], rec["l2_hit_nodes"], rec["host_s"],
                     rec["sim_rays_per_host_s"], compile_s))
    print(f"\n{'device':44} {'Mrays/s':>8} {'L1 node %':>9} {'L2 node %':>9} {'host s':>7} {'sim rays/host s':>15} {'compile s':>9}")
    for name, mrays, l1, l2, host_s, speed, compile_s in rows:
        print(f"{name[:44]:44} {mrays:>8.1f} {l1:>9.2f} {l2:>9.2f} {host_s:>7.2f} {speed:>15,.0f} {compile_s:>9.1f}")
    names = list(counters)
    ref = counters[names[0]]
    same = True
    for name in names[1:]:
        diff = sorted(k for k in ref if ref[k] != counters[name].get(k))
        same &= not diff
        print(f"\ncounters on {name} against {names[0]}: "
              + ("bit-identical" if not diff else f"DIFFER in {len(diff)}: " + ", ".join(
                  f"{k} {ref[k]} vs {counters[name][k]}" for k in diff[:8])))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
