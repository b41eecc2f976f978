"""The engine kernel's line profile, counted rather than sampled: one frame simulated under
Valgrind's cachegrind on PoCL with line tables (``-g``), its instructions (Ir), first-level
data-cache read misses (D1mr) and mispredicted conditional branches (Bcm) per kernel source line,
and its last-level data-cache misses (reads and writes, DLmr + DLmw) per ray.

    python benchmarks/kernel_profile.py [SCENE] [--size 128] [--spp 16] [--units 1] [--treelets]
                                        [--no-l2] [--shader tail|continuation] [--accel bkd]
                                        [--top 30] [--keep FILE] [--host-caches D1,LL]

Why counted: on a shared 2-core virtual machine the same frame's wall time moved up to 40%
between runs minutes apart, more than most kernel changes move it, while the instructions a
frame executes under Valgrind are the same every run. Why PoCL: Intel's CPU runtime gives a
profiler no symbols for its kernels; PoCL loads its kernel as a shared object with line
tables. PoCL runs under Valgrind even where it builds nothing natively (AMD family 26, whose
CPU its LLVM does not know): Valgrind shows the program a virtual CPU that it does.

Prints the kernel's instructions per simulated ray (compare two versions by it), its share by
source file and its top lines. Valgrind (the Debian package ``valgrind``) must be installed.
The frame runs about 100 times slower than natively: keep it small. Cachegrind models two data
caches; ``--host-caches 48,1024`` makes them a core's own (first level 48 KiB 12-way, second
1 MiB 16-way, as on Zen 5), so that its last-level misses are those that leave the core's L2
(default: Valgrind's guess of the host's, whose last level is the shared L3). PoCL inlines
everything into the kernel, so a line's count is that line's own, wherever it was inlined; line
0 is code the compiler attributes to no line (register moves and spills, mostly).
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from rtecl.kernels import KERNEL_DIR

#: PoCL compiles the kernel from a copy of its main source in its cache, one line below the
#: original: rtecl.device prefixes a comment naming the headers' hash.
POCL_COPY = "/pocl/kcache/"


def frame_runner(args):
    """The profiled frame's runtime, its camera, and a function simulating a frame of the
    configuration through a camera (default that one): its result (also intel_profile's)."""
    import dataclasses

    from rtecl.accel import build
    from rtecl.camera import camera_for
    from rtecl.catalog import load_scene
    from rtecl.device import runtime
    from rtecl.engine import EngineConfig, simulate
    from rtecl.host.ao import AOParams

    sc = load_scene(args.scene)
    img = build(sc, args.accel)
    rt = runtime(args.device)
    cam = dataclasses.replace(camera_for(sc), width=args.size, height=args.size)
    cfg = EngineConfig(l2=not args.no_l2, treelets=args.treelets, units=args.units)

    def frame(camera=cam):
        return simulate(sc, img, rt, camera, AOParams(spp=args.spp), cfg, shader=args.shader)

    return rt, cam, frame


def child(args) -> None:
    """Simulate the frame (under Valgrind) and print its record's rays and cycles."""
    rec = frame_runner(args)[2]().record
    print(json.dumps({"rays": rec["rays"], "cycles": rec["cycles"], "device": rec["device"]}))


def kernel_lines(path: Path) -> tuple[collections.Counter, ...]:
    """Ir, D1mr, mispredicted conditional branches (Bcm) and last-level data misses (DLmr +
    DLmw) per (kernel source file, line) of a cachegrind output file."""
    ir, d1, bcm, last = collections.Counter(), collections.Counter(), collections.Counter(), collections.Counter()
    events, where = [], None
    for line in path.read_text().splitlines():
        if line.startswith("events:"):
            events = line.split()[1:]
        elif line.startswith("fl="):
            name = line[3:].strip()
            where = ("engine.cl", -1) if POCL_COPY in name else (Path(name).name, 0) if str(KERNEL_DIR) in name else None
        elif where and line[:1].isdigit():
            fields = line.split()
            number = int(fields[0])
            key = (where[0], number + where[1] if number else 0)
            counts = dict(zip(events, map(int, fields[1:])))
            ir[key] += counts.get("Ir", 0)
            d1[key] += counts.get("D1mr", 0)
            bcm[key] += counts.get("Bcm", 0)
            last[key] += counts.get("DLmr", 0) + counts.get("DLmw", 0)
    return ir, d1, bcm, last


@functools.cache
def _lines(name: str) -> list[str]:
    path = KERNEL_DIR / name
    return path.read_text().splitlines() if path.exists() else []


def source_line(name: str, number: int) -> str:
    if number <= 0:
        return "(no line: the compiler's own moves and spills)"
    lines = _lines(name)
    return lines[number - 1].strip()[:80] if number <= len(lines) else ""


def frame_arguments(ap: argparse.ArgumentParser, size: int, device: tuple[str, str]) -> None:
    """The frame a profile simulates, its device (``device``: the default and its name), the
    lines to print (also benchmarks/intel_profile.py's)."""
    ap.add_argument("scene", nargs="?", default="conference")
    ap.add_argument("--size", type=int, default=size, help=f"frame width and height (default {size})")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--units", type=int, default=1)
    ap.add_argument("--treelets", action="store_true")
    ap.add_argument("--no-l2", action="store_true")
    ap.add_argument("--shader", default="tail", choices=("tail", "continuation"))
    ap.add_argument("--accel", default="bkd")
    ap.add_argument("--device", default=device[0], help=f"the device (default: {device[1]})")
    ap.add_argument("--top", type=int, default=30, help="lines to print (default 30)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)


def host_caches(text: str) -> list[str]:
    """``--host-caches D1,LL`` (KiB) as cachegrind's cache options."""
    try:
        d1, last = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected two sizes in KiB, e.g. 48,1024") from None
    return [f"--D1={d1 * 1024},12,64", f"--LL={last * 1024},16,64"]


def frame_title(args, device: str) -> str:
    """The profiled frame in words."""
    return (f"{args.scene} {args.size}x{args.size}x{args.spp}, {args.accel}, {args.shader}, "
            f"L2 {'off' if args.no_l2 else 'on'}, treelets {'on' if args.treelets else 'off'}, {args.units} unit(s) "
            f"on {device}")


def by_file(counts: collections.Counter) -> str:
    """The shares of (file, line) ``counts`` by file."""
    files = collections.Counter()
    for (name, _), v in counts.items():
        files[name] += v
    total = sum(files.values())
    return "by file: " + ", ".join(f"{name} {v / total:.1%}" for name, v in files.most_common())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    frame_arguments(ap, size=128, device=("Portable", "PoCL's"))
    ap.add_argument("--keep", help="keep cachegrind's output file here")
    ap.add_argument("--host-caches", type=host_caches, default=[],
                    help="KiB of the first and last level data caches to model, e.g. 48,1024 (a Zen 5 core's "
                         "L1 and L2; 12- and 16-way, 64 B lines)")
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    if not shutil.which("valgrind"):
        sys.exit("kernel_profile: valgrind not found (Debian: apt-get install valgrind)")
    env = dict(os.environ, RTECL_KERNEL_OPTIONS=(os.environ.get("RTECL_KERNEL_OPTIONS", "") + " -g").strip(),
               OPENBLAS_NUM_THREADS="1", POCL_CPU_MAX_CU_NUM="1", POCL_MAX_PTHREAD_COUNT="1")
    cmd = [sys.executable, __file__, "--child", *sys.argv[1:]]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.keep or Path(tmp) / "cachegrind.out")
        counted = ["--tool=cachegrind", "--cache-sim=yes", "--branch-sim=yes", *args.host_caches,
                   f"--cachegrind-out-file={out}"]
        # A first run compiles the kernel for Valgrind's CPU into PoCL's cache, so that the
        # counted run's compile is a cache hit (compiler code is not kernel code either way).
        for tool in (["--tool=none"], counted):
            run = subprocess.run(["valgrind", *tool, *cmd], env=env, capture_output=True, text=True)
            if run.returncode:
                said = [line for line in run.stderr.splitlines() if line and not line.startswith("==")]
                sys.exit(f"kernel_profile: the frame failed under valgrind: {said[-1] if said else run.returncode}")
        frame = json.loads(run.stdout.strip().splitlines()[-1])
        ir, d1, bcm, last = kernel_lines(out)
    total = sum(ir.values())
    if not total:
        sys.exit(f"kernel_profile: no kernel lines in the profile (device {frame['device']}: PoCL's is needed)")
    print(f"{frame_title(args, frame['device'])}: {frame['rays']:,} rays, {frame['cycles']:,} cycles")
    print(f"kernel: {total:,} instructions, {total / frame['rays']:,.0f} per ray, "
          f"{sum(d1.values()) / frame['rays']:.1f} first-level data-cache read misses and "
          f"{sum(bcm.values()) / frame['rays']:.1f} mispredicted branches per ray, "
          f"{sum(last.values()) / frame['rays']:.2f} last-level data misses per ray (cachegrind's models"
          + (f": {', '.join(args.host_caches)}" if args.host_caches else "") + ")")
    print(by_file(ir))
    print(f"{'Ir':>6} {'D1mr/ray':>8} {'Bcm/ray':>7}  line")
    for (name, number), v in ir.most_common(args.top):
        print(f"{v / total:6.1%} {d1[name, number] / frame['rays']:8.2f} {bcm[name, number] / frame['rays']:7.2f}  "
              f"{name}:{number}  {source_line(name, number)}")


if __name__ == "__main__":
    main()
