"""The engine kernel's line profile on Intel's CPU runtime, sampled: ``perf`` samples of a
process that simulates one frame after another, mapped onto kernel source lines through the
DWARF line table of the kernel's own object code, taken from its program binary built with
``-g``. With ``--trace``, the functional kernel's instead (kernels/trace.cl, any hit): the
process traces the frame's AO rays (``--spp`` a pixel, from its primary rays' hits) on
``--accel`` again and again, as benchmarks/traversal.py times them.

    python benchmarks/intel_profile.py [SCENE] [--size 256] [--spp 16] [--units 1] [--treelets]
                                       [--no-l2] [--shader tail|continuation] [--accel bkd]
                                       [--seconds 30] [--top 30] [--trace]

benchmarks/kernel_profile.py counts PoCL's code under Valgrind (deterministic, but PoCL's code
for Valgrind's CPU); this samples the code Intel's runtime runs, as it runs (a sample's share
moves by a few tenths of a percent between runs). Intel's runtime gives ``perf`` no symbols
for its kernels: the kernel is machine code in an anonymous mapping. Built with ``-g`` its
program binary holds an ELF object (``.ocl.obj``) with the code and its line table; the code is
found in the process's memory by its first bytes, and each sample's offset into it names a
line. A sample lands on the instruction after the one that stalled, so a line's share is the
time spent on it or just before it. Needs ``perf`` (Debian ``linux-perf``) with permission to
attach to the process, and ``objdump`` (binutils).
"""

from __future__ import annotations

import argparse
import bisect
import collections
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from kernel_profile import by_file, frame_arguments, frame_runner, frame_title, source_line  # noqa: E402

#: Bytes at the start of the kernel's code that find it in the process's memory.
PROBE_BYTES = 48


def code_section(obj: Path) -> tuple[int, int]:
    """(file offset, size) of the object's code: Intel's compiler puts it in ``.ltext``."""
    heads = subprocess.run(["objdump", "-h", str(obj)], capture_output=True, text=True, check=True).stdout
    for name in (".ltext", ".text"):
        m = re.search(rf"\s{re.escape(name)}\s+([0-9a-f]+)\s+[0-9a-f]+\s+[0-9a-f]+\s+([0-9a-f]+)", heads)
        if m and int(m.group(1), 16):
            return int(m.group(2), 16), int(m.group(1), 16)
    raise SystemExit(f"intel_profile: no code section in the kernel's object {obj}")


def find_in_memory(code: bytes) -> int:
    """The address of ``code`` in this process's executable anonymous mappings."""
    with open("/proc/self/maps") as maps, open("/proc/self/mem", "rb") as mem:
        for line in maps:
            parts = line.split()
            if "x" not in parts[1] or (len(parts) > 5 and parts[5].startswith("/")):
                continue
            lo, hi = (int(x, 16) for x in parts[0].split("-"))
            try:
                mem.seek(lo)
                at = mem.read(hi - lo).find(code[:PROBE_BYTES])
            except OSError:
                continue
            if at >= 0:
                return lo + at
    raise SystemExit("intel_profile: the kernel's code is not in the process's memory (not Intel's runtime?)")


def engine_program(args):
    """Build and run the engine once: its runtime, its program's binary and the frame to repeat."""
    import dataclasses

    rt, cam, frame = frame_runner(args)
    frame(dataclasses.replace(cam, width=16, height=16))
    binary = next(p.binaries[0] for (source, _), p in rt._programs.items() if source == "engine.cl")
    return rt, binary, frame


def trace_program(args):
    """Trace the frame's AO rays once on ``--accel``: the runtime, the any-hit program's binary and
    the trace to repeat."""
    import dataclasses

    import numpy as np

    from rtecl.accel import build
    from rtecl.camera import camera_for
    from rtecl.catalog import load_scene
    from rtecl.device import runtime
    from rtecl.host.ao import AOParams, ao_rays
    from rtecl.trace import Tracer

    sc = load_scene(args.scene)
    rt = runtime(args.device)
    tracer = Tracer(build(sc, args.accel), rt)
    primary = dataclasses.replace(camera_for(sc), width=args.size, height=args.size).rays()
    first = tracer.trace(primary)
    ao, _ = ao_rays(sc, primary, first.t, first.prim, np.arange(len(primary)), AOParams(spp=args.spp))
    tracer.trace(ao[:4096], any_hit=True)
    binary = next(p.binaries[0] for (source, defines), p in rt._programs.items()
                  if source == "trace.cl" and ("ANY_HIT", "1") in defines)
    return rt, binary, lambda: tracer.trace(ao, any_hit=True)


def child(args) -> None:
    """Build and run the kernel once, print where its code is, then run it again and again."""
    rt, binary, again = (trace_program if args.trace else engine_program)(args)
    elf = binary.find(b"\x7fELF", 64)  # the object inside the runtime's own container
    if elf < 0:
        raise SystemExit(f"intel_profile: no object code in the program binary ({rt.label})")
    obj = Path(args.obj)
    obj.write_bytes(binary[elf:])
    offset, size = code_section(obj)
    base = find_in_memory(binary[elf + offset: elf + offset + size])
    print(json.dumps({"base": base, "size": size, "device": rt.device.name}), flush=True)
    began = time.perf_counter()
    while time.perf_counter() - began < args.seconds + 30:  # until the parent stops it
        again()


def line_table(decoded: str, main: str = "engine.cl") -> list[tuple[int, tuple[str, int]]]:
    """(address, (file, line)) rows, by address, of ``objdump --dwarf=decodedline``: the main
    source, ``main``, was given as a string, so the table names it by a number (1 in the
    engine's, 2 in trace.cl's)."""
    rows = []
    for line in decoded.splitlines():
        m = re.match(r"^(\S+)\s+(\d+)\s+(0x[0-9a-f]+|0)\b", line)
        if m:
            name = main if m.group(1).isdigit() else Path(m.group(1)).name
            rows.append((int(m.group(3), 16), (name, int(m.group(2)))))
    return sorted(rows)


def attribute(ips, base: int, size: int, table) -> tuple[collections.Counter, int]:
    """Samples per (file, line) of the instruction addresses ``ips`` inside the kernel's code
    (at ``base``, ``size`` bytes), and how many samples there were in all."""
    addrs = [a for a, _ in table]
    lines, total = collections.Counter(), 0
    for ip in ips:
        total += 1
        if base <= ip < base + size:
            i = bisect.bisect_right(addrs, ip - base) - 1
            lines[table[i][1] if i >= 0 else ("?", 0)] += 1
    return lines, total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    frame_arguments(ap, size=256, device=("Intel", "Intel's CPU runtime"))
    ap.add_argument("--seconds", type=float, default=30, help="seconds to sample (default 30)")
    ap.add_argument("--trace", action="store_true",
                    help="the functional kernel (trace.cl, any hit) on the frame's AO rays on --accel, instead of the "
                         "engine (whose options --units, --treelets, --no-l2 and --shader it ignores)")
    ap.add_argument("--obj", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    for tool in ("perf", "objdump"):
        if not shutil.which(tool):
            sys.exit(f"intel_profile: {tool} not found (Debian: linux-perf, binutils)")
    source = "trace.cl" if args.trace else "engine.cl"
    env = dict(os.environ, RTECL_KERNEL_OPTIONS=(os.environ.get("RTECL_KERNEL_OPTIONS", "") + " -g").strip())
    with tempfile.TemporaryDirectory() as tmp:
        obj, data = Path(tmp) / "kernel.obj", Path(tmp) / "perf.data"
        proc = subprocess.Popen([sys.executable, __file__, "--child", "--obj", str(obj), *sys.argv[1:]],
                                env=env, stdout=subprocess.PIPE, text=True)
        try:
            where = json.loads(proc.stdout.readline() or "null")
            if where is None:
                sys.exit(f"intel_profile: the frame failed (exit {proc.wait()})")
            rec = subprocess.run(["perf", "record", "-e", "cpu-clock", "-p", str(proc.pid), "-o", str(data),
                                  "--", "sleep", str(args.seconds)], capture_output=True, text=True)
            if rec.returncode:
                sys.exit(f"intel_profile: perf record failed: {rec.stderr.strip().splitlines()[-1:]}")
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait()
        script = subprocess.run(["perf", "script", "-i", str(data), "-F", "ip"], capture_output=True, text=True)
        ips = (int(x, 16) for x in script.stdout.split())
        decoded = subprocess.run(["objdump", "--dwarf=decodedline", str(obj)], capture_output=True, text=True).stdout
        lines, total = attribute(ips, where["base"], where["size"], line_table(decoded, source))
    inside = sum(lines.values())
    if not inside:
        sys.exit("intel_profile: no sample in the kernel")
    title = (f"{args.scene} {args.size}x{args.size}, its AO rays ({args.spp} a pixel, any hit) on {args.accel} "
             f"on {where['device']}" if args.trace else frame_title(args, where["device"]))
    print(f"{title}: {total:,} samples in {args.seconds:g} s, "
          f"{inside / total:.1%} in the kernel")
    print(by_file(lines))
    for (name, number), v in lines.most_common(args.top):
        print(f"{v / inside:6.1%}  {name}:{number}  {source_line(name, number)}")


if __name__ == "__main__":
    main()
