"""One frame on the OpenCL engine and on the reference model (rtecl.refmodel), figure for figure:

    python tests/refmodel_compare.py [--shader tail] [--size 12] [--spp 2] [--accel bkd]
        [--vertex-layout copies] [--scene room] [--leaf-size N] [KEY=VALUE ...]

prints every figure that differs (counters, per-unit counters, cycles, image, latency
histogram, channel bytes); KEY=VALUE are EngineConfig fields. Exit status 1 if any differs."""

from __future__ import annotations

import argparse
import sys


def _value(v):
    for conv in (int, float):
        try:
            return conv(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v.lower(), v)


def main(argv=None):
    from rtecl.device import runtime
    from rtecl.refmodel.compare import Case, compare

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shader", default="tail")
    ap.add_argument("--in-flight", type=int, default=1)
    ap.add_argument("--size", type=int, default=12)
    ap.add_argument("--spp", type=int, default=2)
    ap.add_argument("--accel", default="bkd")
    ap.add_argument("--vertex-layout", default="copies")
    ap.add_argument("--scene", default="room")
    ap.add_argument("--leaf-size", type=int, default=None)
    ap.add_argument("overrides", nargs="*", help="engine config KEY=VALUE")
    a = ap.parse_args(argv)
    engine = {k: _value(v) for k, v in (o.split("=", 1) for o in a.overrides)}
    case = Case("command line", engine, a.accel, a.vertex_layout, a.scene, a.shader, a.in_flight, a.spp, a.size,
                a.leaf_size)
    c = compare(case, runtime(None))
    k, r = c.kernel, c.reference
    print(f"kernel {c.kernel_s:.2f} s, reference {c.reference_s:.2f} s; cycles {k.cycles} / {r.cycles}; "
          f"rays {k.counters['rays_finished']} / {r.counters['rays_finished']}; {c.compared} figures compared")
    for name, kv, rv in c.diffs:
        print(f"  DIFF {name}: kernel {kv}  reference {rv}")
    if not c.diffs:
        print("  every figure equal")
    return 1 if c.diffs else 0


if __name__ == "__main__":
    sys.exit(main())
