"""``tables.md`` of a campaign: SPEC §6's tables per scene, published figures beside ours."""

from __future__ import annotations

from pathlib import Path

from rtecl.published import CONFERENCE

#: (label, record key, format, scale)
ROWS = (
    ("L1 hit rate % vertices", "l1_hit_vertices", "{:.1f}", 1), ("L1 hit rate % nodes", "l1_hit_nodes", "{:.1f}", 1),
    ("L1 bandwidth GB/s vertices", "l1_bw_vertices_gbs", "{:.1f}", 1),
    ("L1 bandwidth GB/s nodes", "l1_bw_nodes_gbs", "{:.1f}", 1),
    ("L2 hit rate % vertices", "l2_hit_vertices", "{:.1f}", 1), ("L2 hit rate % nodes", "l2_hit_nodes", "{:.1f}", 1),
    ("L2 bandwidth GB/s vertices", "l2_bw_vertices_gbs", "{:.1f}", 1),
    ("L2 bandwidth GB/s nodes", "l2_bw_nodes_gbs", "{:.1f}", 1),
    ("ray bandwidth GB/s", "ray_bw_gbs", "{:.2f}", 1), ("memory bandwidth GB/s", "mem_bw_gbs", "{:.1f}", 1),
    ("latency Mcycles", "latency_cycles", "{:.2f}", 1e-6), ("queue switches", "queue_switches", "{:,.0f}", 1),
    ("avg. queue size", "avg_queue_size", "{:.0f}", 1), ("throughput Mrays/s", "throughput_mrays", "{:.1f}", 1),
)

TABLES = (
    ("Table 1: B-KD tree, no treelets", lambda r: r["accel"] == "bkd" and not r["treelets"]),
    ("Table 2: B-KD tree, treelets and the lazy scheduler", lambda r: r["accel"] == "bkd" and r["treelets"]),
    ("Table 3: structures compared, tail shaders with treelets",
     lambda r: r["shader"] == "tail" and r["treelets"]),
)


def _cell(rec, key, fmt, scale, published):
    v = rec.get(key)
    ours = "-" if v is None else fmt.format(v * scale)
    if published and key in published:
        return f"{ours} ({fmt.format(published[key] * scale)})"
    return ours


def _column(rec):
    shader = "cont." if rec["shader"] == "continuation" else rec["shader"]
    return f"{rec['accel']} {shader} L2 {'on' if rec['l2'] else 'off'}"


def format_tables(records: list[dict]) -> str:
    """Markdown: per scene, Tables 1-3 with one column per configuration."""
    lines = ["# rtecl reproduce", "",
             "Figures as defined in SPEC §5. For Conference, the published figures of SPEC §6 are in "
             "parentheses (the study's mesh differs slightly: see SPEC §6).", ""]
    for scene in dict.fromkeys(r["scene"] for r in records):
        recs = [r for r in records if r["scene"] == scene]
        r0 = recs[0]
        lines += [f"## {scene}", "", f"{r0['triangles']:,} triangles, {r0['width']}x{r0['height']}, "
                  f"{r0['spp']} AO rays per pixel, on {r0['device']}", ""]
        for title, keep in TABLES:
            cols = sorted((r for r in recs if keep(r)),
                          key=lambda r: (["bkd", "nbvh", "cbvh"].index(r["accel"]), r["shader"] != "continuation", r["l2"]))
            if not cols:
                continue
            lines += [f"### {title}", "", "| | " + " | ".join(_column(r) for r in cols) + " |",
                      "|---|" + "---|" * len(cols)]
            for label, key, fmt, scale in ROWS:
                if all(r.get(key) is None for r in cols):
                    continue
                pub = [CONFERENCE.get((r["shader"], r["l2"], r["treelets"])) if scene == "conference"
                       and r["accel"] == "bkd" else None for r in cols]
                lines.append(f"| {label} | " + " | ".join(_cell(r, key, fmt, scale, p) for r, p in zip(cols, pub)) + " |")
            lines.append("")
    return "\n".join(lines)


def write_tables(records: list[dict], path: Path) -> None:
    """Write ``format_tables(records)`` to ``path``."""
    Path(path).write_text(format_tables(records))
