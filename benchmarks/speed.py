"""The simulator's own speed against issue 16/16's gates, in one run, a column per CPU runtime
(the runs of a configuration alternate between the runtimes, so a slow spell of the machine hits
them alike). Run through ``benchmarks/simulate.py --speed``:

    python benchmarks/simulate.py --speed [--scenes conference,room] [--repeat 3] [--study-time]
                                          [--bands] [--traversal-spp 4] [--device D]

Per scene (512x512x16, B-KD tree): simulated rays per host second, medians of ``--repeat``, for
tail and continuation x L2 off/on x treelets off/on x 1 and 8 units; each 8-unit row's ratio to
the same row with one unit, each one-unit treelet row's to the same row without. A ratio is
paired: the four rows of a shader and L2 setting run in turn in every repeat (forwards, then
backwards), and the ratio is the median over the repeats of the two rows' speeds in that repeat,
seconds apart, so that the machine's speed, which drifts by a third over minutes on a shared
virtual machine, cancels from it. Then the gates
on the first scene (tail, L2 on, one unit: the faster runtime against 1 M, the other against
0.8 M). With
``--traversal-spp N`` (default 4; 0 skips): each structure's cold build seconds and the
functional kernels' Mrays/s on the first scene's primary and AO rays against Embree in the same
run (benchmarks/traversal.py). With ``--study-time``: the default ``rtecl reproduce``'s wall
time on each runtime (``--study-out DIR`` keeps its records, to compare two versions). With
``--bands``: the frame in 2 and 4 bands (``--parts``) against the exact model. Every ratio is
measured within this run; none is a gate of CI.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import subprocess
import sys
import tempfile
import time

from rtecl.accel import build
from rtecl.camera import camera_for
from rtecl.catalog import load_scene
from rtecl.device import runtime
from rtecl.engine import EngineConfig, simulate
from rtecl.engine.limits import host_cores
from rtecl.host.ao import AOParams

#: Issue 16/16's gates. Simulated rays per host second of Conference tail L2 on, one unit: the
#: faster runtime's and the other's (the goal is the first on both); with treelets, a fraction
#: of that; 8 units, a fraction of one unit's; the default study's wall seconds; cold build
#: seconds per structure; functional AO traversal against Embree, the faster runtime's and the
#: other's.
RAYS_GATE, RAYS_GATE_OTHER = 1_000_000, 800_000
TREELET_GATE, UNITS_GATE = 0.75, 0.8
STUDY_GATE_S, BUILD_GATE_S = 5 * 60, 2.0
TRAVERSAL_GATE, TRAVERSAL_GATE_OTHER = 1.5, 1.0

#: The table's groups (shader, L2), each of four rows (treelets, units) measured in turn.
GROUPS = [(sh, l2) for sh in ("tail", "continuation") for l2 in (False, True)]
ROWS = [(tl, units) for units in (1, 8) for tl in (False, True)]
CONFIGS = [(sh, l2, tl, units) for sh, l2 in GROUPS for tl, units in ROWS]


def ratio_base(key):
    """The row a row's ratio is to: an 8-unit row's, the same with one unit; a one-unit treelet
    row's, the same without; None for the rest."""
    shader, l2, tl, units = key
    return (shader, l2, tl, 1) if units > 1 else (shader, l2, False, 1) if tl else None


def paired_ratio(records, base_records) -> float:
    """The median over the repeats of a row's speed over its base row's in the same repeat."""
    return statistics.median(a["sim_rays_per_host_s"] / b["sim_rays_per_host_s"] for a, b in zip(records, base_records))


def verdict(value, gate):
    return f"{value / gate:.2f}x of the gate: {'meets' if value >= gate else 'falls short'}"


def speed(names, rts, width, spp, repeat, study_time, bands=False, traversal_spp=4, study_out=None):
    """Every figure of the module's docstring; ``rts`` are (spec, Runtime) pairs."""
    from rtecl.opencl.probe import runtime_label

    heads = [runtime_label(rt.device)[:22] for _, rt in rts]
    first = None  # the first scene and its speeds: the gates' and the traversal's
    for name in names:
        sc = load_scene(name)
        cam = dataclasses.replace(camera_for(sc), width=width, height=width)
        img = build(sc, "bkd", progress=True)
        print(f"\n{sc.name}: {sc.triangle_count:,} triangles, {width}x{width}x{spp}, B-KD tree; simulated rays per "
              f"host second (host s), median of {repeat}; ratio: an 8-unit row to the same row with 1 unit, "
              f"a 1-unit treelet row to the same row without, the median of the {repeat} repeats' ratios (the "
              f"group's four rows run in turn in each repeat)")
        print(f"{'shader':13} {'L2':>3} {'treelets':>8} {'units':>5} "
              + " ".join(f"{h:>24} {'ratio':>5}" for h in heads))
        speeds, ratios, exact = {}, {}, {}
        for shader, l2 in GROUPS:
            cfgs = {(shader, l2, tl, units): EngineConfig(l2=l2, treelets=tl, units=units) for tl, units in ROWS}
            keys = list(cfgs)
            for key in keys:
                for _, rt in rts:  # compile and warm up: not timed
                    simulate(sc, img, rt, dataclasses.replace(cam, width=16, height=16), AOParams(spp=1), cfgs[key],
                             shader=shader)
            runs = {key: [[] for _ in rts] for key in keys}
            for rep in range(repeat):  # forwards, then backwards: a steady drift hits each row alike
                for key in (keys if rep % 2 == 0 else keys[::-1]):
                    for i, (_, rt) in enumerate(rts):
                        runs[key][i].append(simulate(sc, img, rt, cam, AOParams(spp=spp), cfgs[key],
                                                     shader=shader).record)
            for key in keys:
                exact[key] = runs[key][0]
                speeds[key] = [statistics.median(r["sim_rays_per_host_s"] for r in rs) for rs in runs[key]]
                base = ratio_base(key)
                ratios[key] = [paired_ratio(runs[key][i], runs[base][i]) if base else None for i in range(len(rts))]
                cells = []
                for i, rs in enumerate(runs[key]):
                    ratio = f"{ratios[key][i]:.2f}x" if base else ""
                    cells.append(f"{speeds[key][i]:>11,.0f} ({statistics.median(r['host_s'] for r in rs):6.2f}) "
                                 f"{ratio:>5}")
                print(f"{shader:13} {'on' if l2 else 'off':>3} {'on' if key[2] else 'off':>8} {key[3]:>5} "
                      + " ".join(f"{c:>30}" for c in cells), flush=True)
        first = first or (sc, speeds, ratios)
        if bands:
            split_check(sc, img, rts[0][1], cam, AOParams(spp=spp), repeat, exact)
    scene, speeds, ratios = first
    base = ("tail", True, False, 1)
    order = sorted(range(len(rts)), key=lambda i: -speeds[base][i])
    print(f"\ngates on {scene.name} (tail, L2 on, B-KD tree):")
    for rank, i in enumerate(order):
        gate = RAYS_GATE if rank == 0 else RAYS_GATE_OTHER
        v = speeds[base][i]
        tl = ratios[("tail", True, True, 1)][i]
        u = [ratios[c][i] for c in CONFIGS if c[3] == 8]
        print(f"  {heads[i]} ({'faster' if rank == 0 else 'other'} runtime): one unit {v:,.0f} rays/host s, "
              f"{verdict(v, gate)} ({gate:,}; goal {RAYS_GATE:,}: {v / RAYS_GATE:.2f}x); with treelets "
              f"{tl:.2f}x of it, {verdict(tl, TREELET_GATE)} ({TREELET_GATE}x); 8 units "
              f"{min(u):.2f}-{max(u):.2f}x of one unit's over the 8 configurations, worst "
              f"{verdict(min(u), UNITS_GATE)} ({UNITS_GATE}x)")
    if traversal_spp:
        traversal(scene, [rt for _, rt in rts], heads, traversal_spp, repeat)
    if study_time:
        for spec, rt in rts:
            out = study_out and os.path.join(study_out, spec)
            with tempfile.TemporaryDirectory() as tmp:
                t = time.perf_counter()
                done = subprocess.run([sys.executable, "-m", "rtecl.cli", "reproduce", "--out", out or tmp,
                                       "--device", spec], capture_output=True, text=True)
                wall = time.perf_counter() - t
            print(f"\nrtecl reproduce --device {spec} (the default study, --jobs {os.cpu_count()}, {rt.label}): "
                  f"{wall / 60:.2f} min wall, {verdict(STUDY_GATE_S, wall)} of {STUDY_GATE_S / 60:.0f} min "
                  f"(ratio: gate / wall); exit {done.returncode}"
                  + ("" if done.returncode == 0 else f": {done.stderr.strip().splitlines()[-1]}"))


def traversal(scene, rts, heads, spp, repeat):
    """Cold builds and functional traversal against Embree (benchmarks/traversal.py)."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from traversal import best_ao, measure

    builds, rows = measure(scene, rts, spp, repeat)
    print(f"\n{scene.name}: cold build seconds per structure (gate {BUILD_GATE_S} s): "
          + ", ".join(f"{a} {s.build_s:.2f} ({BUILD_GATE_S / s.build_s:.2f}x)" for a, s in builds.items())
          + f"; slowest {verdict(BUILD_GATE_S, max(s.build_s for s in builds.values()))} (ratio: gate / seconds)")
    print(f"\n{scene.name}: functional traversal, Mrays/s (ratio to Embree on one thread), medians of {repeat}")
    print(f"{'rays':8} {'accel':6} " + " ".join(f"{h:>24}" for h in heads) + f" {'embree':>7}")
    for kind, accel, _, sp, e in rows:
        print(f"{kind:8} {accel:6} " + " ".join(f"{m:>15.2f} ({m / e:4.2f}x)" for m, _ in sp) + f" {e:>7.2f}")
    best = [best_ao(rows, i) for i in range(len(rts))]
    order = sorted(range(len(rts)), key=lambda i: -best[i][3][i][0] / best[i][4])
    for rank, i in enumerate(order):
        gate = TRAVERSAL_GATE if rank == 0 else TRAVERSAL_GATE_OTHER
        r = best[i][3][i][0] / best[i][4]
        print(f"  best AO structure on {heads[i]}: {best[i][1]}, {r:.2f}x Embree, {verdict(r, gate)} ({gate}x; "
              f"goal {TRAVERSAL_GATE}x: {r / TRAVERSAL_GATE:.2f}x)")


#: Bands of the split runs (rtecl.engine.bands) and the figures compared with the exact run's:
#: hit rates in points, the rest in per cent.
SPLIT_PARTS = (2, 4)
SPLIT_POINTS = ("l1_hit_nodes", "l1_hit_vertices", "l2_hit_nodes", "l2_hit_vertices")
SPLIT_PERCENT = ("cycles", "fill_bytes", "latency_cycles", "mem_latency_mean")


def split_check(sc, img, rt, cam, ao, repeat, exact):
    """One frame in bands on the host's cores (``--parts``) against the exact runs just made
    (``exact`` by configuration): the median host time of each and their ratio, and how far
    each figure moved."""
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
            median_run = sorted(runs, key=lambda r: r["host_s"])[len(runs) // 2]
            cut = "/".join(f"{p['host_s']:.1f}" for p in median_run["approximate"]["bands"])
            a, e = runs[0], ref[0]
            diffs = [f"{a[k] - e[k]:+.2f}pt" for k in SPLIT_POINTS]
            diffs += [f"{(a[k] / e[k] - 1) * 100:+.1f}%" if e[k] else "-" for k in SPLIT_PERCENT]
            print(f"{'tail':6} {'on' if tl else 'off':>8} {parts:>5} {host_s:>7.2f} {ref_s / host_s:>6.2f}x "
                  f"{cut:>20}  " + " ".join(f"{d:>16}" for d in diffs), flush=True)


def speed_runtimes(spec):
    """The runtimes timed, as (spec, Runtime): the one named, else the default device first and
    then every other CPU runtime that builds (the others printed with their reason)."""
    import pyopencl as cl

    from rtecl.device import all_devices, usable

    first = runtime(spec)
    if spec is not None:
        return [(spec, first)]
    devs = all_devices()
    first_i = next(i for i, d in enumerate(devs) if d.int_ptr == first.device.int_ptr)
    return [(str(first_i), first)] + [(str(i), runtime(str(i))) for i in usable(report=print)
                                      if i != first_i and devs[i].type & cl.device_type.CPU]
