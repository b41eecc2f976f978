"""The OpenCL engine against the reference model (rtecl.refmodel) on every configuration of the
matrix (rtecl.refmodel.compare.MATRIX): per configuration the figures compared (every machine
counter, each unit's, the cycles, the image, the latency histogram, the channel bytes), how many
differ, each model's seconds, and the counters that show which mechanisms ran. Exit status 1 if
any figure differs. Run it before resolving any issue that touches the engine.

    python benchmarks/reference_matrix.py [--only NAME,NAME] [--device N] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

from tqdm import tqdm

from rtecl.device import runtime
from rtecl.refmodel.compare import CASES, MATRIX, MECHANISMS, compare


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help="comma-separated case names (default: all)")
    ap.add_argument("--device", default=None, help="OpenCL device index (default: rtecl's default)")
    ap.add_argument("--json", dest="json_path", default=None, help="write every comparison as JSON")
    args = ap.parse_args()
    cases = [CASES[n] for n in args.only.split(",")] if args.only else MATRIX
    rt = runtime(args.device)
    rows, failed = [], 0
    for case in tqdm(cases, desc="configurations", unit="config"):
        c = compare(case, rt)
        failed += bool(c.diffs)
        rows.append(c)
        for name, kv, rv in c.diffs:
            tqdm.write(f"{case.name}: {name}: kernel {kv}, reference {rv}")
    print(f"{'configuration':32} {'figures':>7} {'differ':>6} {'rays':>6} {'kernel s':>8} {'ref s':>6}  mechanisms")
    for c in rows:
        ran = ", ".join(f"{m}={c.kernel.counters[m]:,}" for m in MECHANISMS if c.kernel.counters.get(m))
        print(f"{c.case.name:32} {c.compared:7} {len(c.diffs):6} {c.kernel.counters['rays_finished']:6} "
              f"{c.kernel_s:8.2f} {c.reference_s:6.2f}  {ran}")
    ref_s = [c.reference_s for c in rows]
    print(f"{len(rows)} configurations, {sum(c.compared for c in rows):,} figures compared, {failed} with a difference; "
          f"reference seconds per frame: median {statistics.median(ref_s):.2f}, max {max(ref_s):.2f} "
          f"(kernel median {statistics.median(c.kernel_s for c in rows):.2f}) on {rt.label}")
    if args.json_path:
        with open(args.json_path, "w") as f:
            json.dump([{"case": c.case.name, "compared": c.compared, "diffs": [list(map(str, d)) for d in c.diffs],
                        "kernel_s": c.kernel_s, "reference_s": c.reference_s} for c in rows], f, indent=1)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
