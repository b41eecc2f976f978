"""Issue 13/16's validation: every published Conference cell beside ours under two configurations
(the defaults and a preset), split into the calibration cells the preset's inputs were read from
and the validation cells, each judged against the tolerance; for a validation cell outside it,
the mechanism, named from the run's own counters beside what the published tables imply.
"""

from __future__ import annotations

from rtecl.study.published import (CONFERENCE, COMPARED_WITH, FRAME_RAYS, calibration, cells, consistent,
                                   implied_crossings, within)

#: The node and vertex records the L1s deliver in 16 B lines (SPEC §1.2).
LINE = 16


def ours(rec: dict, key: str):
    """Our figure that published cell ``key`` is compared with."""
    return rec.get(COMPARED_WITH.get(key, key))


def _per_ray(rec, nbytes):
    return nbytes / rec["counters"]["rays_finished"]


def _published_per_ray(pub, gbs):
    return gbs * 1e9 / (pub["throughput_mrays"] * 1e6)


#: The published key's word for each cache side.
_PLURAL = {"node": "nodes", "vertex": "vertices"}


def _side(a, b) -> str:
    return "too high" if a > b else "too low"


def mechanism(config: tuple, key: str, rec: dict, context: dict) -> str:
    """Why our cell (config, key) of ``rec`` is off the published one, from the run's counters
    beside the figures the published tables imply; ``context``: the structure's ``node_mb`` and
    ``triangle_mb`` and the L2's ``l2_mb``."""
    pub = CONFERENCE[config]
    c = rec["counters"]
    rays = c["rays_finished"]
    got, want = ours(rec, key), pub[key]
    side = _side(got, want)
    if key.startswith("l1_hit"):
        kind = "node" if key.endswith("nodes") else "vertex"
        requests, misses = c[f"l1_{kind}_access"] / rays, c[f"l1_{kind}_miss"] / rays
        p_requests = _published_per_ray(pub, pub[f"l1_bw_{_PLURAL[kind]}_gbs"]) / LINE
        p_misses = p_requests * (1 - want / 100)
        why = ("the extra requests find their lines: re-fetches of lines a thread's rays already brought in"
               if requests > p_requests and misses <= 1.5 * p_misses else
               "misses per ray differ more than requests: the per-ray working set differs")
        return (f"L1 {kind} hit {side}: {requests:.1f} line requests and {misses:.2f} misses per ray against the "
                f"design's {p_requests:.1f} and {p_misses:.2f}; {why}")
    if key.startswith("l2_hit"):
        kind = "node" if key.endswith("nodes") else "vertex"
        accesses, fills = c[f"l2_{kind}_access"] / rays, c[f"l2_{kind}_miss"] / rays
        p_acc = _published_per_ray(pub, pub[f"l2_bw_{_PLURAL[kind]}_gbs"]) / LINE
        size = context["node_mb"] if kind == "node" else context["triangle_mb"]
        return (f"L2 {kind} hit {side}: {accesses:.2f} L2 accesses and {fills:.3f} fills per ray against the design's "
                f"{p_acc:.2f} accesses and {p_acc * (1 - want / 100):.3f} fills; the tree's {kind} records total "
                f"{size:.1f} MB against a {context['l2_mb']:g} MB L2")
    if key.startswith("l2_bw"):
        kind = "node" if key.endswith("nodes_gbs") else "vertex"
        b, bp = c[f"l1_{kind}_miss"] * LINE / rays, _published_per_ray(pub, want)
        t, tp = rec["throughput_mrays"], pub["throughput_mrays"]
        bigger = "bytes per ray" if abs(b / bp - 1) > abs(t / tp - 1) else "throughput"
        return (f"L2 {kind} bandwidth {side}: {b:.1f} B per ray of L1 misses x {t:.1f} Mrays/s against the design's "
                f"{bp:.1f} B x {tp:.1f}: the {bigger} is further off")
    if key == "throughput_mrays":
        tt = rec["thread_time"]
        mem = (tt["trav_mem"] or 0) + (tt["geom_mem"] or 0)
        fills = _per_ray(rec, rec["fill_bytes"])
        p_fills = consistent(pub)["fill_bw_gbs"] * 1e9 / (pub["throughput_mrays"] * 1e6)
        return (f"throughput {side}: threads wait for memory {mem:.0%} of their time, traversal unit busy "
                f"{rec['trav_utilisation']:.0%}, geometry {rec['geom_utilisation']:.0%}; fills {fills:.1f} B per ray "
                f"against the design's {p_fills:.1f}")
    if key == "latency_cycles":
        n, t = rec["rays_in_flight_mean"], rec["throughput_mrays"]
        np_ = want * pub["throughput_mrays"] * 1e6 / 2e9
        return (f"latency {side}: {n:,.0f} rays in flight at {t:.1f} Mrays/s (Little's law) against the design's "
                f"{np_:,.0f} at {pub['throughput_mrays']:.1f}")
    if key == "mem_bw_published_reading":
        f, r = rec["fill_bw_gbs"], rec["ray_gb_frame_published_reading"]
        fp = consistent(pub)["fill_bw_gbs"]
        return (f"memory column {side}: fills {f:.2f} GB/s against the design's {fp:.2f}, ray column {r:.3f} GB "
                f"against {pub['ray_gb_per_frame']:.3g} (the design's accounting)")
    if key in ("queue_switches", "avg_queue_size"):
        loads = c["treelet_rays_loaded"] / rays
        return (f"{key.replace('_', ' ')} {side}: {rec['queue_switches']:,} switches of {rec['avg_queue_size']:.0f} "
                f"rays on average against the design's {pub['queue_switches']:,} of {pub['avg_queue_size']:.0f}; "
                f"{loads:.2f} treelet crossings per ray against the {implied_crossings(pub):.2f} its ray column "
                f"implies")
    return f"{key} {side}"


def judged(by: dict) -> list[dict]:
    """Every published cell with ours from ``by[(shader, l2, treelets)]``: config, key,
    published, ours, calibration, within."""
    out = []
    for config, key, value in cells():
        got = ours(by[config], key) if config in by else None
        out.append({"config": config, "key": key, "published": value, "ours": got,
                    "calibration": calibration(config, key), "within": within(key, got, value)})
    return out


def _closer(a, b, published) -> bool:
    return a is not None and b is not None and abs(b - published) < abs(a - published)


def report(configs: dict[str, dict], context: dict) -> str:
    """Text: the 88 cells under each named configuration (``configs[name][(shader, l2,
    treelets)]`` records; the first is the baseline), the counts within tolerance, the rows that
    moved toward the published value, and the mechanism of every validation cell outside
    tolerance under the last configuration."""
    names = list(configs)
    rows = {n: judged(by) for n, by in configs.items()}
    lines = ["| configuration | figure | cell | published | " + " | ".join(names) + " |",
             "|---|---|---|---|" + "---|" * len(names)]
    for k, base in enumerate(rows[names[0]]):
        sh, l2, tl = base["config"]
        label = f"{'cont.' if sh == 'continuation' else sh} L2 {'on' if l2 else 'off'} treelets {'on' if tl else 'off'}"
        vals = []
        for n in names:
            r = rows[n][k]
            vals.append("-" if r["ours"] is None else f"{r['ours']:.4g}{' ok' if r['within'] else ''}")
        lines.append(f"| {label} | {base['key']} | {'calibration' if base['calibration'] else 'validation'} | "
                     f"{base['published']:.4g} | " + " | ".join(vals) + " |")
    lines.append("")
    for n in names:
        val = [r for r in rows[n] if not r["calibration"]]
        cal = [r for r in rows[n] if r["calibration"]]
        lines.append(f"{n}: {sum(r['within'] for r in rows[n])} of {len(rows[n])} cells within tolerance; "
                     f"validation {sum(r['within'] for r in val)} of {len(val)}, calibration "
                     f"{sum(r['within'] for r in cal)} of {len(cal)}")
    if len(names) > 1:
        a, b = rows[names[0]], rows[names[-1]]
        moved = sum(_closer(x["ours"], y["ours"], x["published"]) for x, y in zip(a, b) if not x["calibration"])
        total = sum(1 for x in a if not x["calibration"])
        lines.append(f"validation cells closer to the published value under {names[-1]} than under {names[0]}: "
                     f"{moved} of {total}")
    last = names[-1]
    lines += ["", f"Validation cells outside tolerance under {last}, and why (measured):", ""]
    for r in rows[last]:
        if not r["calibration"] and not r["within"] and r["ours"] is not None:
            lines.append(f"- {r['config'][0]} L2 {'on' if r['config'][1] else 'off'} treelets "
                         f"{'on' if r['config'][2] else 'off'}, {r['key']} {r['ours']:.4g} vs {r['published']:.4g}: "
                         + mechanism(r["config"], r["key"], configs[last][r["config"]], context))
    return "\n".join(lines)


def frame_rays_match(by: dict) -> bool:
    """Whether every run traced the published frame's rays (512 x 512, 1 + 16 per pixel)."""
    return all(r["rays"] == FRAME_RAYS for r in by.values())
