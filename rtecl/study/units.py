"""Tables and plots of the units study (``rtecl reproduce --study units``, SPEC §7): throughput,
DRAM traffic and L2 hit rate against the number of units, and the schedulers side by side."""

from __future__ import annotations

from pathlib import Path

from rtecl.study.spread import ratio_spread

import numpy as np

from rtecl.study.plotting import colours
from rtecl.study.runs import UNITS_PER_L2_BANK


def _opts(rec) -> dict:
    return rec.get("study_options", {})


def _memory(rec) -> str:
    o = _opts(rec)
    gbs = o.get("mem_gbs")
    text = f"{gbs:g} GB/s, {o.get('mem_channels', 1)} channels" if gbs else "unlimited bandwidth"
    if o.get("l1_ports"):
        text += f", {o['l1_ports']} port per L1, 1 L2 bank per {UNITS_PER_L2_BANK} units"
    return text


def _setup(rec) -> str:
    """What a line of the study varies besides the units: L2 and treelets (scheduler)."""
    o = _opts(rec)
    l2 = f"L2 {o['l2_kb'] // 1024} MB" if o.get("l2") else "no L2"
    return f"{l2}, " + (f"treelets, {o['scheduler']}" if o.get("treelets") else "no treelets")


def l2_hit_rate(rec) -> float | None:
    """Hits of the L2 over its requests, nodes and vertices together [%]."""
    c = rec["counters"]
    access = c["l2_node_access"] + c["l2_vertex_access"]
    return 100.0 * (c["l2_node_hit"] + c["l2_vertex_hit"]) / access if rec["l2"] and access else None


def _series(records):
    """{(scene, memory): {setup: {units: record}}}"""
    out: dict = {}
    for r in records:
        out.setdefault((r["scene"], _memory(r)), {}).setdefault(_setup(r), {})[r["units"]] = r
    return out


def _busiest(rec) -> str:
    """The part that bounds a run: the busier unit kind, or memory when it is nearly saturated."""
    dram = rec.get("dram_utilisation")
    parts = {"traversal": rec["trav_utilisation"], "geometry": rec["geom_utilisation"]}
    if dram is not None:
        parts["DRAM"] = dram
    name = max(parts, key=parts.get)
    return f"{name} {parts[name]:.0%}"


def format_unit_tables(records: list[dict]) -> str:
    """Markdown: per scene and memory, one row per setup, one column per unit count."""
    lines = ["# rtecl reproduce --study units", "",
             "Tail shaders on the B-KD tree, SPEC §5's figures. Throughput in Mrays/s with the speedup "
             "over one unit (ideal: the unit count); DRAM: memory traffic (fills and rays) per second and, "
             "at finite bandwidth, its utilisation; the busiest part of the largest machine. Run with several "
             "seeds, a speedup shows ± its seed-to-seed standard deviation, and ~ where it is within twice of "
             "that from 1 (rtecl.study.spread).", ""]
    for (scene, memory), setups in _series(records).items():
        counts = sorted({n for s in setups.values() for n in s})
        r0 = next(iter(next(iter(setups.values())).values()))
        lines += [f"## {scene}, {memory}", "", f"{r0['width']}x{r0['height']}, {r0['spp']} AO rays per pixel", ""]
        for title, cell in (
            ("throughput Mrays/s (speedup)", lambda r, one: f"{r['throughput_mrays']:.1f} ({r['throughput_mrays'] / one['throughput_mrays']:.2f}x"
             f"{ratio_spread(r, one, 'throughput_mrays') if r is not one else ''})"),
            ("DRAM GB/s (utilisation; of the busiest channel)", lambda r, one: f"{r['mem_bw_gbs']:.1f}" + (
                f" ({r['dram_utilisation']:.0%}; {r['dram_channel_utilisation_max']:.0%})"
                if r.get("dram_utilisation") is not None else "")),
            ("L2 hit rate %", lambda r, one: "-" if l2_hit_rate(r) is None else f"{l2_hit_rate(r):.1f}"),
            ("queue switches per unit", lambda r, one: "-" if r["queue_switches"] is None else f"{r['queue_switches'] / r['units']:,.0f}"),
        ):
            lines += [f"### {title}", "", "| | " + " | ".join(f"{n} unit{'s' if n > 1 else ''}" for n in counts) + " | busiest at the most units |",
                      "|---|" + "---|" * (len(counts) + 1)]
            for setup, by_n in setups.items():
                one = by_n.get(1)
                cells = [cell(by_n[n], one) + (" †" if by_n[n].get("stale") else "") if n in by_n and one else "-"
                         for n in counts]
                lines.append(f"| {setup} | " + " | ".join(cells) + f" | {_busiest(by_n[max(by_n)])} |")
            lines.append("")
    return "\n".join(lines)


def write_unit_tables(records: list[dict], path: Path) -> None:
    Path(path).write_text(format_unit_tables(records))


def write_unit_plots(records: list[dict], out: Path) -> list[Path]:
    """units_throughput.png (with the ideal scaling of each setup), units_dram.png,
    units_l2.png and units_schedulers.png."""
    if not records:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    series = _series(records)
    panels = list(series)
    setups = list(dict.fromkeys(s for v in series.values() for s in v))
    colour = dict(zip(setups, colours(len(setups))))
    paths = []

    def figure(title, ylabel, value, ideal=False, log=False):
        fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 5), squeeze=False)
        for ax, key in zip(axes[0], panels):
            for setup, by_n in series[key].items():
                n = np.array(sorted(by_n))
                y = [value(by_n[k]) for k in n]
                if all(v is None for v in y):
                    continue
                ax.plot(n, [np.nan if v is None else v for v in y], "o-", color=colour[setup])
                if ideal and 1 in by_n:
                    ax.plot(n, value(by_n[1]) * n, ":", color=colour[setup])
            ax.set_xscale("log", base=2)
            if log:
                ax.set_yscale("log")
            ax.set_xlabel("units")
            ax.set_ylabel(ylabel)
            ax.set_title(f"{key[0]}, {key[1]}")
        handles = [Line2D([], [], color=colour[s], marker="o", label=s) for s in setups]
        if ideal:
            handles.append(Line2D([], [], color="grey", ls=":", label="ideal scaling (each setup's)"))
        fig.legend(handles=handles, fontsize=7, loc="center right", title="setup")
        fig.suptitle(title)
        fig.subplots_adjust(right=0.8)
        return fig

    for name, args in (
        ("units_throughput.png", ("Throughput against units", "throughput [Mrays/s]", lambda r: r["throughput_mrays"], True, True)),
        ("units_dram.png", ("DRAM traffic against units (dashed: utilisation, right axis)", "memory traffic [GB/s]",
                            lambda r: r["mem_bw_gbs"], False, True)),
        ("units_l2.png", ("L2 hit rate against units", "L2 hit rate [%]", l2_hit_rate, False, False)),
    ):
        fig = figure(*args)
        if name == "units_dram.png":
            for ax, key in zip(fig.axes, panels):
                twin = ax.twinx()
                for setup, by_n in series[key].items():
                    n = sorted(by_n)
                    u = [by_n[k].get("dram_utilisation") for k in n]
                    if any(v is not None for v in u):
                        twin.plot(n, [100 * (v or 0) for v in u], "--", color=colour[setup])
                twin.set_ylim(0, 100)
                twin.set_ylabel("DRAM utilisation [%]")
        paths.append(out / name)
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    # The schedulers side by side: throughput per unit count, one bar per scheduler.
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 5), squeeze=False)
    for ax, key in zip(axes[0], panels):
        with_treelets = {s: v for s, v in series[key].items() if "treelets," in s}
        counts = sorted({n for v in with_treelets.values() for n in v})
        width = 0.8 / max(len(with_treelets), 1)
        for k, (setup, by_n) in enumerate(with_treelets.items()):
            ax.bar(np.arange(len(counts)) + k * width, [by_n[n]["throughput_mrays"] if n in by_n else 0 for n in counts],
                   width, color=colour[setup], label=setup)
        ax.set_xticks(np.arange(len(counts)) + 0.4 - width / 2, [str(n) for n in counts])
        ax.set_xlabel("units")
        ax.set_ylabel("throughput [Mrays/s]")
        ax.set_title(f"{key[0]}, {key[1]}: schedulers")
        ax.legend(fontsize=6)
    paths.append(out / "units_schedulers.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
