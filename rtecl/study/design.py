"""The design's study (SPEC §6), ``rtecl reproduce`` by default: ``tables.md`` with SPEC §6's tables
per scene and the published figures beside ours (Conference), the design's claims checked under
each accounting of memory traffic, and the plots (matplotlib, PNG): throughput per
configuration, hit rates, memory traffic against throughput, and ray and fill traffic per frame
with and without treelets. Every configuration has one colour of its own; for Conference the
published figures stand beside ours (hatched bars, hollow markers), read as SPEC §5 says."""


from __future__ import annotations

from pathlib import Path

import numpy as np

from rtecl.engine.report import FIGURES
from rtecl.study.spread import figure_spread, seeds_of, verdict_agreement
from rtecl.study.claims import check
from rtecl.study.plotting import colours, save
from rtecl.study.published import COMPARED_WITH, CONFERENCE, consistent

#: The rows of SPEC §6's tables: (record key, format, scale, the unit shown scaled, a note), the
#: labels from rtecl.engine.report.FIGURES.
ROWS = (
    ("l1_hit_vertices", "{:.1f}", 1, None, None), ("l1_hit_nodes", "{:.1f}", 1, None, None),
    ("l1_bw_vertices_gbs", "{:.1f}", 1, None, None), ("l1_bw_nodes_gbs", "{:.1f}", 1, None, None),
    ("l2_hit_vertices", "{:.1f}", 1, None, None), ("l2_hit_nodes", "{:.1f}", 1, None, None),
    ("l2_bw_vertices_gbs", "{:.1f}", 1, None, None), ("l2_bw_nodes_gbs", "{:.1f}", 1, None, None),
    ("ray_gb_per_frame", "{:.3g}", 1, None, "published: ray bandwidth"),
    ("mem_bw_published_reading", "{:.1f}", 1, None, "published: memory bandwidth"),
    ("ray_gb_frame_published_reading", "{:.3g}", 1, None, "published: ray bandwidth"),
    ("mem_bw_design_accounting", "{:.1f}", 1, None, "published: memory bandwidth"),
    ("crossings_per_ray", "{:.2f}", 1, None, None),
    ("ray_bw_gbs", "{:.1f}", 1, None, None), ("fill_bw_gbs", "{:.2f}", 1, None, None),
    ("mem_bw_gbs", "{:.1f}", 1, None, "fills + rays"),
    ("latency_cycles", "{:.2f}", 1e-6, "Mcycles", None), ("rays_in_flight_mean", "{:,.0f}", 1, None, None),
    ("queue_switches", "{:,.0f}", 1, None, None), ("avg_queue_size", "{:.0f}", 1, None, None),
    ("throughput_mrays", "{:.1f}", 1, None, None),
)


def row_label(key: str, unit: str | None, note: str | None) -> str:
    """A row's label: the figure's, its unit as shown, and the note."""
    return FIGURES[key].heading(unit) + (f" ({note})" if note else "")


READING = (
    "Ray traffic counts every queue record each time it crosses main memory, in each direction, at "
    "its hardware size (README). The published \"ray bandwidth\" behaves as GB per frame (SPEC §5), "
    "so it stands beside our GB per frame; the published \"memory bandwidth\" is per-second fills "
    "plus that column, so it stands beside ours computed the same way. The design's accounting (issue "
    "13/16: a 32 B record counted once per store into a queue, the one reading that gives the column "
    "without treelets exactly) stands beside the same columns. Consistent units (fills and rays per "
    "second) are in the rows below them.")

ACCELS = ("bkd", "nbvh", "cbvh")


def tree(rec) -> str:
    """The structure a run's study asked for: under a preset (``rtecl reproduce --preset``) the
    design's B-KD tree may be laid out as the preset says (bkd16), and is still the design's."""
    return rec.get("study_accel", rec["accel"])


def area_aware(rec) -> bool:
    """The run charges node tests by plane tests (the area-aware variant)."""
    return bool(rec.get("config", {}).get("trav_planes_per_cycle"))


def table_order(rec) -> tuple:
    """Where a run's column goes: by structure, treelets, node cost, shader, L2."""
    return (ACCELS.index(tree(rec)), rec["treelets"], area_aware(rec), rec["shader"] != "continuation", rec["l2"])


TABLES = (
    ("Table 1: B-KD tree, no treelets", lambda r: tree(r) == "bkd" and not r["treelets"] and not area_aware(r)),
    ("Table 2: B-KD tree, treelets and the lazy scheduler",
     lambda r: tree(r) == "bkd" and r["treelets"] and not area_aware(r)),
    ("Table 3: structures compared, tail shaders with treelets (one cycle per node test, and "
     "area-aware: 4 plane tests per cycle)", lambda r: r["shader"] == "tail" and r["treelets"]),
)


#: The published column each of our figures stands beside: its own, or for the design's accounting
#: of ray traffic the column it is compared with.
_PUBLISHED_KEY = {ours: theirs for theirs, ours in COMPARED_WITH.items()}


def _cell(rec, key, fmt, scale, published):
    v = rec.get(key)
    ours = "-" if v is None else fmt.format(v * scale) + figure_spread(rec, key, fmt, scale)
    pub_key = _PUBLISHED_KEY.get(key, key)
    if published and pub_key in published:
        return f"{ours} ({fmt.format(published[pub_key] * scale)})"
    return ours


def column(rec) -> str:
    """A run's column heading."""
    shader = "cont." if rec["shader"] == "continuation" else rec["shader"]
    return (f"{rec['accel']} {shader} L2 {'on' if rec['l2'] else 'off'}" + (" area-aware" if area_aware(rec) else "")
            + (" †" if rec.get("stale") else ""))


def _published(scene, rec):
    if scene != "conference" or tree(rec) != "bkd" or area_aware(rec):
        return None
    return CONFERENCE.get((rec["shader"], rec["l2"], rec["treelets"]))


def design_records(recs: list[dict]) -> dict | None:
    """The eight B-KD runs of the design's study by (shader, l2, treelets), if all are there."""
    by = {(r["shader"], r["l2"], r["treelets"]): r for r in recs if tree(r) == "bkd" and not area_aware(r)}
    return by if len(by) == 8 else None


def format_tables(records: list[dict]) -> str:
    """Markdown: per scene, Tables 1-3 with one column per configuration, then the claims."""
    lines = ["# rtecl reproduce", "",
             "Figures as defined in SPEC §5. For Conference, the published figures of SPEC §6 are in "
             "parentheses (the study's mesh differs slightly: see SPEC §6).", "", READING, ""]
    k = max(seeds_of(r) for r in records)
    if k > 1:
        lines += [f"Each figure is the mean of {k} exact frames with seeds 0 to {k - 1}, ± their standard "
                  "deviation; each claim says whether every seed gives its verdict (rtecl.study.spread).", ""]
    for scene in dict.fromkeys(r["scene"] for r in records):
        recs = [r for r in records if r["scene"] == scene]
        r0 = recs[0]
        lines += [f"## {scene}", "", f"{r0['triangles']:,} triangles, {r0['width']}x{r0['height']}, "
                  f"{r0['spp']} AO rays per pixel, on {r0['device']}", ""]
        for title, keep in TABLES:
            cols = sorted((r for r in recs if keep(r)), key=table_order)
            if not cols:
                continue
            lines += [f"### {title}", "", "| | " + " | ".join(column(r) for r in cols) + " |",
                      "|---|" + "---|" * len(cols)]
            pub = [_published(scene, r) for r in cols]
            for key, fmt, scale, unit, note in ROWS:
                if all(r.get(key) is None for r in cols):
                    continue
                lines.append(f"| {row_label(key, unit, note)} | "
                             + " | ".join(_cell(r, key, fmt, scale, p) for r, p in zip(cols, pub)) + " |")
            lines.append("")
        by = design_records(recs)
        if by:
            lines += ["### The design's claims (SPEC §6)", ""]
            agree = verdict_agreement(check, by)
            lines += [f"- **{'holds' if v.holds else 'does not hold'}**: {v.claim} ({v.figures})"
                      + (f"; {agree[j]}" if agree else "") for j, v in enumerate(check(by))]
            lines.append("")
    return "\n".join(lines)


def write_tables(records: list[dict], path: Path) -> None:
    """Write ``format_tables(records)`` to ``path``."""
    Path(path).write_text(format_tables(records))


MARKERS = "osD^vP*Xhp<>"


def _published_figures(rec):
    """The published figures of a record's configuration (Conference, B-KD), with the values
    SPEC §5's reading implies in consistent units."""
    if rec["scene"] != "conference" or tree(rec) != "bkd" or area_aware(rec):
        return None
    pub = CONFERENCE.get((rec["shader"], rec["l2"], rec["treelets"]))
    return {**pub, **consistent(pub)} if pub else None


def write_plots(records: list[dict], out: Path) -> list[Path]:
    """Write throughput.png, hit_rates.png, bandwidth_vs_throughput.png and
    traffic_per_frame.png into ``out``."""
    if not records:
        return []
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    scenes = list(dict.fromkeys(r["scene"] for r in records))
    first = {}
    for r in records:
        first.setdefault(r["label"], r)
    configs = sorted(first, key=lambda c: table_order(first[c]))
    colour = dict(zip(configs, colours(len(configs))))
    by = {(r["scene"], r["label"]): r for r in records}
    published_legend = Patch(facecolor="white", edgecolor="black", hatch="///", label="published (SPEC §6)")
    paths = []

    # Throughput: one panel per scene, one bar per configuration, the published one hatched beside it.
    fig, axes = plt.subplots(len(scenes), 1, figsize=(max(8, 0.6 * len(configs) + 3), 2.8 * len(scenes)),
                             squeeze=False)
    x = np.arange(len(configs))
    for ax, s in zip(axes[:, 0], scenes):
        for k, c in enumerate(configs):
            r = by.get((s, c))
            if r is None:
                continue
            pub = _published_figures(r)
            ax.bar(k - (0.2 if pub else 0), r["throughput_mrays"], 0.4 if pub else 0.7, color=colour[c])
            if pub:
                ax.bar(k + 0.2, pub["throughput_mrays"], 0.4, facecolor="white", edgecolor=colour[c], hatch="///")
        ax.set_xticks(x, [])
        ax.set_ylabel("Mrays/s")
        ax.set_title(f"{s}: simulated throughput")
    handles = [Patch(color=colour[c], label=c) for c in configs] + [published_legend]
    fig.legend(handles=handles, fontsize=7, loc="center right", title="configuration")
    fig.subplots_adjust(right=0.72)
    paths.append(out / "throughput.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Hit rates: per scene, the four rates of each configuration; published values as hollow markers.
    keys = [("l1_hit_vertices", "L1 vertices"), ("l1_hit_nodes", "L1 nodes"),
            ("l2_hit_vertices", "L2 vertices"), ("l2_hit_nodes", "L2 nodes")]
    rate_colour = colours(len(keys) * 2)[::2]
    fig, axes = plt.subplots(len(scenes), 1, figsize=(max(10, 0.8 * len(configs) + 2), 3.4 * len(scenes)),
                             squeeze=False)
    for ax, s in zip(axes[:, 0], scenes):
        for k, (key, name) in enumerate(keys):
            for j, c in enumerate(configs):
                r = by.get((s, c))
                if r is None or r.get(key) is None:
                    continue
                ax.bar(j + (k - 1.5) * 0.2, r[key], 0.2, color=rate_colour[k])
                pub = _published_figures(r)
                if pub and key in pub:
                    ax.scatter(j + (k - 1.5) * 0.2, pub[key], marker="D", facecolors="none",
                               edgecolors="black", zorder=3)
        ax.set_xticks(np.arange(len(configs)), configs, rotation=30, ha="right", fontsize=7)
        ax.set_ylim(0, 100)
        ax.set_ylabel("hit rate [%]")
        ax.set_title(s)
        ax.legend(handles=[Patch(color=rate_colour[k], label=n) for k, (_, n) in enumerate(keys)]
                  + [Line2D([], [], marker="D", ls="", mfc="none", mec="black", label="published (SPEC §6)")],
                  fontsize=7, ncol=5)
    paths.append(save(fig, out / "hit_rates.png"))

    # Memory traffic (fills plus rays, per second) against throughput: colour the configuration,
    # marker the scene, hollow the published figures in the same units.
    fig, ax = plt.subplots(figsize=(10, 6.5))
    marker = {s: MARKERS[i % len(MARKERS)] for i, s in enumerate(scenes)}
    for (s, c), r in by.items():
        ax.scatter(r["mem_bw_gbs"], r["throughput_mrays"], marker=marker[s], color=colour[c])
        pub = _published_figures(r)
        if pub:
            ax.scatter(pub["mem_bw_gbs"], pub["throughput_mrays"], marker=marker[s], facecolors="none",
                       edgecolors=colour[c])
    ax.set_xscale("log")
    ax.set_xlabel("memory traffic, fills + rays [GB/s]")
    ax.set_ylabel("throughput [Mrays/s]")
    ax.set_title("Memory traffic against throughput (published figures read as SPEC §5 says)")
    config_legend = ax.legend(handles=[Patch(color=colour[c], label=c) for c in configs], fontsize=7,
                              title="configuration (colour)", loc="upper left", bbox_to_anchor=(1.01, 1))
    ax.add_artist(config_legend)
    ax.legend(handles=[Line2D([], [], marker=marker[s], ls="", color="grey", label=s) for s in scenes]
              + [Line2D([], [], marker="o", ls="", mfc="none", mec="grey", label="published (hollow)")],
              fontsize=7, title="scene (marker)", loc="lower left", bbox_to_anchor=(1.01, 0))
    paths.append(save(fig, out / "bandwidth_vs_throughput.png"))

    paths.append(_traffic_per_frame(records, scenes, out, plt, Patch))
    return paths


def _traffic_per_frame(records, scenes, out, plt, Patch):
    """Ray and fill GB per frame, without and with treelets, per B-KD configuration; for
    Conference the published ray column and the fills it implies (hatched)."""
    kinds = [("fill_gb_per_frame", "fills", 0), ("ray_gb_per_frame", "rays", 2)]
    shade = colours(4)  # tab20 pairs: dark and light of one hue per kind
    fig, axes = plt.subplots(len(scenes), 1, figsize=(11, 3.2 * len(scenes)), squeeze=False)
    groups = [("continuation", False), ("continuation", True), ("tail", False), ("tail", True)]
    for ax, s in zip(axes[:, 0], scenes):
        recs = {(r["shader"], r["l2"], r["treelets"]): r for r in records
                if r["scene"] == s and tree(r) == "bkd" and not area_aware(r)}
        for g, (sh, l2) in enumerate(groups):
            slot = 0
            for key, _, hue in kinds:
                for tl in (False, True):
                    r = recs.get((sh, l2, tl))
                    if r is None:
                        continue
                    pub = _published_figures(r)
                    xpos = g + (slot - 3.5) * 0.1
                    ax.bar(xpos, r[key], 0.1, color=shade[hue + tl])
                    if pub:
                        ax.bar(xpos + 0.05, pub[key], 0.05, facecolor="white", edgecolor=shade[hue + tl], hatch="///")
                    slot += 1
        ax.set_yscale("log")
        ax.set_xticks(np.arange(len(groups)), [f"{sh} L2 {'on' if l2 else 'off'}" for sh, l2 in groups])
        ax.set_ylabel("GB per frame")
        ax.set_title(f"{s}: traffic per frame, without and with treelets")
        ax.legend(handles=[Patch(color=shade[hue + tl], label=f"{name}, treelets {'on' if tl else 'off'}")
                           for _, name, hue in kinds for tl in (False, True)]
                  + [Patch(facecolor="white", edgecolor="black", hatch="///",
                           label="published, read as SPEC §5 says")], fontsize=7, ncol=3)
    return save(fig, out / "traffic_per_frame.png")
