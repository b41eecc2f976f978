"""The design's claims of SPEC §6, checked on one scene's runs: each is a verdict (holds or not)
with the figures it rests on. The claim that treelets cut total memory traffic is judged three
ways (SPEC §5): on fills alone, on fills plus ray traffic in consistent units, and on the
published accounting (fills per second plus ray GB per frame)."""

from __future__ import annotations

import dataclasses

CONFIGS = (("continuation", False), ("continuation", True), ("tail", False), ("tail", True))

#: The three readings of "treelets cut total memory traffic": (name, record key, unit).
MEMORY_READINGS = (
    ("fills alone", "fill_gb_per_frame", "GB/frame"),
    ("fills plus ray traffic per second", "mem_bw_gbs", "GB/s"),
    ("the published accounting (fills/s + ray GB/frame)", "mem_bw_published_reading", "GB/s"),
    ("the design's accounting (fills/s + 32 B per queue store, GB/frame)", "mem_bw_design_accounting", "GB/s"),
)

#: The two accountings of ray traffic per frame: ours (every record each time it crosses main
#: memory, at its hardware size) and the design's (32 B per store into a queue; issue 13/16).
RAY_ACCOUNTINGS = (("our accounting", "ray_gb_per_frame"), ("the design's accounting", "ray_gb_frame_published_reading"))


@dataclasses.dataclass(frozen=True)
class Verdict:
    claim: str
    holds: bool
    figures: str

    def line(self) -> str:
        return f"{'holds        ' if self.holds else 'does not hold'}  {self.claim}: {self.figures}"


def _label(shader, l2):
    return f"{'cont.' if shader == 'continuation' else shader} L2 {'on' if l2 else 'off'}"


def check(by: dict) -> list[Verdict]:
    """Verdicts on ``by[(shader, l2, treelets)]``: the eight B-KD records of one scene."""
    out = []
    tput = {k: v["throughput_mrays"] for k, v in by.items()}
    ups = {sh: tput[(sh, True, False)] / tput[(sh, False, False)] for sh in ("tail", "continuation")}
    out.append(Verdict("the L2 speeds the scene up 1.3-2.3x without treelets",
                       all(1.3 <= u <= 2.3 for u in ups.values()),
                       ", ".join(f"{sh} {u:.2f}x" for sh, u in ups.items())))
    ok, rows = True, []
    for l2 in (False, True):
        for tl in (False, True):
            t, c = by[("tail", l2, tl)], by[("continuation", l2, tl)]
            fast = t["throughput_mrays"] >= 0.95 * c["throughput_mrays"]
            hits = t["l1_hit_vertices"] > c["l1_hit_vertices"] and t["l1_hit_nodes"] > c["l1_hit_nodes"]
            ok &= fast and hits
            rows.append(f"L2 {'on' if l2 else 'off'} treelets {'on' if tl else 'off'}: "
                        f"{t['throughput_mrays']:.1f} vs {c['throughput_mrays']:.1f} Mrays/s, L1 "
                        f"{t['l1_hit_vertices']:.0f}/{t['l1_hit_nodes']:.0f} vs "
                        f"{c['l1_hit_vertices']:.0f}/{c['l1_hit_nodes']:.0f}%")
    out.append(Verdict("tail is about as fast as continuations or faster, with higher L1 hit rates", ok,
                       "; ".join(rows)))
    pairs = [((sh, l2), by[(sh, l2, False)], by[(sh, l2, True)]) for sh, l2 in CONFIGS]
    out.append(Verdict("treelets raise L1 hit rates",
                       all(b["l1_hit_vertices"] > a["l1_hit_vertices"] and b["l1_hit_nodes"] > a["l1_hit_nodes"]
                           for _, a, b in pairs),
                       "; ".join(f"{_label(*k)}: {a['l1_hit_vertices']:.0f}/{a['l1_hit_nodes']:.0f} -> "
                                 f"{b['l1_hit_vertices']:.0f}/{b['l1_hit_nodes']:.0f}%" for k, a, b in pairs)))
    for reading, key, unit in MEMORY_READINGS:
        if any(r.get(key) is None for _, a, b in pairs for r in (a, b)):
            continue
        out.append(Verdict(f"treelets cut total memory traffic, on {reading}",
                           all(b[key] < a[key] for _, a, b in pairs),
                           "; ".join(f"{_label(*k)}: {a[key]:.3g} -> {b[key]:.3g} {unit}" for k, a, b in pairs)))
    for accounting, key in RAY_ACCOUNTINGS:
        if any(r.get(key) is None for _, a, b in pairs for r in (a, b)):
            continue  # a record from before the design's accounting was reported
        growth = [b[key] / a[key] for _, a, b in pairs]
        out.append(Verdict(f"ray traffic grows about tenfold with treelets (5-20x, bytes per frame), on {accounting}",
                           all(5 <= g <= 20 for g in growth),
                           ", ".join(f"{_label(*k)} x{g:.1f}" for (k, _, _), g in zip(pairs, growth))))
    ok, rows = True, []
    for l2 in (False, True):
        t, c = by[("tail", l2, True)], by[("continuation", l2, True)]
        fewer = c["queue_switches"] / max(t["queue_switches"], 1)
        larger = t["avg_queue_size"] / max(c["avg_queue_size"], 1e-9)
        ok &= 5 <= fewer <= 20 and 5 <= larger <= 20
        rows.append(f"L2 {'on' if l2 else 'off'}: {t['queue_switches']:,} vs {c['queue_switches']:,} switches "
                    f"({fewer:.1f}x fewer), queues {t['avg_queue_size']:.0f} vs {c['avg_queue_size']:.0f} "
                    f"({larger:.1f}x larger)")
    out.append(Verdict("with treelets tail makes about 10x fewer and 10x larger queue switches", ok,
                       "; ".join(rows)))
    lat = [v["latency_cycles"] for v in by.values()]
    out.append(Verdict("per-ray latency is millions of cycles", min(lat) >= 1e6,
                       f"{min(lat) / 1e6:.2f} to {max(lat) / 1e6:.2f} Mcycles"))
    return out
