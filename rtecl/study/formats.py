"""Tables and plots of the formats study (``rtecl reproduce --study formats``, issue 10): what each
node format and vertex layout costs in L1 bytes per ray, and what it does to the hit rates, the
memory traffic and the throughput, with L2 and treelets off and on.

Every figure comes from a record's raw counters or from the figures ``rtecl.engine.report``
derived from them; nothing here is stored back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rtecl.accel.params import VERTEX_LAYOUTS
from rtecl.engine.report import per_ray
from rtecl.study.plotting import colours
from rtecl.study.runs import DEFAULT_VERTEX_LAYOUT, FORMAT_ACCELS

#: The study's machine setups, (L2, treelets), in column order.
SETUPS = ((False, False), (True, False), (False, True), (True, True))


def setup_name(setup: tuple[bool, bool]) -> str:
    """A setup's column heading: ``L2 off, treelets on``."""
    l2, treelets = setup
    return f"L2 {'on' if l2 else 'off'}, treelets {'on' if treelets else 'off'}"


def vertex_layout(rec: dict) -> str:
    """The record's vertex layout. A record written before records named it was built with the
    default: its key, which holds the build parameters, is the one a default run has."""
    return rec.get("vertex_layout", DEFAULT_VERTEX_LAYOUT)


def _pair(a, b, fmt="{:.1f}") -> str:
    """Two figures as ``a / b``, ``-`` for one that does not apply."""
    return " / ".join("-" if v is None else fmt.format(v) for v in (a, b))


def _rank(name: str, order: tuple) -> tuple:
    """Where ``name`` goes in ``order``: its place, names not in it last (alphabetically)."""
    return (order.index(name) if name in order else len(order)), name


def _order(key: tuple[str, str]) -> tuple:
    """Where a (structure, vertex layout) row goes: the study's order, unknown names last."""
    accel, layout = key
    return _rank(accel, FORMAT_ACCELS), _rank(layout, VERTEX_LAYOUTS)


def by_scene(records: list[dict]) -> dict:
    """{scene: {(structure, vertex layout): {(l2, treelets): record}}}, rows in table order."""
    out: dict = {}
    for r in records:
        out.setdefault(r["scene"], {}).setdefault((r["accel"], vertex_layout(r)), {})[(r["l2"], r["treelets"])] = r
    return {s: dict(sorted(rows.items(), key=lambda kv: _order(kv[0]))) for s, rows in out.items()}


def _speedup(rec, rows, setup) -> str:
    """Throughput against the B-KD tree with copies in the same setup, where it ran."""
    base = rows.get(("bkd", "copies"), {}).get(setup)
    if base is None or not base["throughput_mrays"] or rec["throughput_mrays"] is None:
        return ""
    return f" ({rec['throughput_mrays'] / base['throughput_mrays']:.2f}x)"


#: The tables of a scene: (title, cell(record, rows, setup)).
TABLES = (
    ("node bytes per ray (L1 node cache to the traversal unit)",
     lambda r, rows, s: f"{per_ray(r, 'l1_node'):.1f}"),
    ("vertex bytes per ray (L1 vertex cache to the geometry unit)",
     lambda r, rows, s: f"{per_ray(r, 'l1_vertex'):.1f}"),
    ("L1 hit rate % nodes / vertices", lambda r, rows, s: _pair(r["l1_hit_nodes"], r["l1_hit_vertices"])),
    ("L2 hit rate % nodes / vertices", lambda r, rows, s: _pair(r["l2_hit_nodes"], r["l2_hit_vertices"])
     if r["l2"] else "-"),
    ("fill bytes per ray (from main memory)", lambda r, rows, s: f"{per_ray(r, 'fill'):,.1f}"),
    ("memory traffic GB/s, fills + rays (fills alone)",
     lambda r, rows, s: f"{r['mem_bw_gbs']:.2f} ({r['fill_bw_gbs']:.2f})"),
    ("throughput Mrays/s (against bkd, copies, in the same setup)",
     lambda r, rows, s: f"{r['throughput_mrays']:.1f}{_speedup(r, rows, s)}"),
)


def format_format_tables(records: list[dict]) -> str:
    """Markdown: per scene and figure, one row per structure and vertex layout, one column per
    L2 x treelets setup."""
    lines = ["# rtecl reproduce --study formats", "",
             "Tail shaders, SPEC §5's figures, per node format and vertex layout (`copies`: 48 B "
             "triangle records with their own vertices; `indexed`: 16 B index records and shared 16 B "
             "vertices). Bytes per ray are what each L1 cache delivered to its unit, over the finished "
             "rays (primary and AO).", ""]
    for scene, rows in by_scene(records).items():
        setups = [s for s in SETUPS if any(s in by_setup for by_setup in rows.values())]
        r0 = next(iter(next(iter(rows.values())).values()))
        lines += [f"## {scene}", "", f"{r0['triangles']:,} triangles, {r0['width']}x{r0['height']}, "
                  f"{r0['spp']} AO rays per pixel, on {r0['device']}", ""]
        for title, cell in TABLES:
            lines += [f"### {title}", "", "| | " + " | ".join(map(setup_name, setups)) + " |",
                      "|---|" + "---|" * len(setups)]
            for (accel, layout), by_setup in rows.items():
                cells = [cell(by_setup[s], rows, s) + (" †" if by_setup[s].get("stale") else "")
                         if s in by_setup else "-" for s in setups]
                lines.append(f"| {accel} {layout} | " + " | ".join(cells) + " |")
            lines.append("")
    return "\n".join(lines)


def write_format_tables(records: list[dict], path: Path) -> None:
    """Write ``format_format_tables(records)`` to ``path``."""
    Path(path).write_text(format_format_tables(records))


def _series(rows: dict) -> list[tuple[tuple[bool, bool], str]]:
    """The bars of a scene's groups: (setup, vertex layout) pairs that ran, setups in column
    order, each setup's layouts side by side."""
    layouts = sorted({layout for _, layout in rows}, key=lambda v: _rank(v, VERTEX_LAYOUTS))
    return [(s, v) for s in SETUPS for v in layouts if any(a_v[1] == v and s in by for a_v, by in rows.items())]


def _bar_colours(series) -> dict:
    """One hue per setup (tab20's pairs), dark for the first vertex layout, light for the next."""
    setups = list(dict.fromkeys(s for s, _ in series))
    layouts = list(dict.fromkeys(v for _, v in series))
    if len(layouts) > 2:  # more than a pair per hue: one colour per bar
        return dict(zip(series, colours(len(series))))
    palette = colours(2 * len(setups))
    return {(s, v): palette[2 * setups.index(s) + layouts.index(v)] for s, v in series}


def _every_setup(setup: tuple[bool, bool]) -> bool:
    """A panel's filter of setups that keeps them all."""
    return True


def _grouped_bars(ax, rows: dict, series, colour, value, keep=_every_setup, stack=None) -> None:
    """Bars of ``value(record)`` grouped by structure, one bar per kept (setup, layout) series;
    ``stack(record)`` goes on top of each, hatched."""
    accels = list(dict.fromkeys(a for a, _ in rows))
    series = [sv for sv in series if keep(sv[0])]
    width = 0.8 / max(len(series), 1)
    for k, (setup, layout) in enumerate(series):
        for j, accel in enumerate(accels):
            r = rows.get((accel, layout), {}).get(setup)
            v = None if r is None else value(r)
            if v is None:
                continue
            x = j + (k - (len(series) - 1) / 2) * width
            ax.bar(x, v, width, color=colour[(setup, layout)])
            if stack is not None and stack(r) is not None:
                ax.bar(x, stack(r), width, bottom=v, facecolor="white", edgecolor=colour[(setup, layout)],
                       hatch="///")
    ax.set_xticks(np.arange(len(accels)), accels)


def write_format_plots(records: list[dict], out: Path) -> list[Path]:
    """formats_bytes.png (node and vertex bytes per ray), formats_hit_rates.png (L1 and L2),
    formats_memory.png (fill bytes per ray) and formats_throughput.png: one row of panels per
    scene, bars grouped by structure, one colour per setup, dark copies and light indexed."""
    if not records:
        return []
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    scenes = by_scene(records)
    all_series = list(dict.fromkeys(sv for rows in scenes.values() for sv in _series(rows)))
    colour = _bar_colours(all_series)
    legend = [Patch(color=colour[sv], label=f"{setup_name(sv[0])}, {sv[1]}") for sv in all_series]
    paths = []

    def figure(name, panels, ylabel, extra_legend=(), columns=1, percent=False):
        """Per scene, ``panels`` (title, value, keep, stack) in rows of ``columns`` panels."""
        legend_width = 2.8  # inches right of the panels
        width, per_scene = 9.0 * columns + legend_width, -(-len(panels) // columns)
        fig, axes = plt.subplots(len(scenes) * per_scene, columns, figsize=(width, 3.6 * len(scenes) * per_scene),
                                 squeeze=False)
        for k, (scene, rows) in enumerate(scenes.items()):
            for ax, (title, value, keep, stack) in zip(axes[k * per_scene:(k + 1) * per_scene].flat, panels):
                _grouped_bars(ax, rows, _series(rows), colour, value, keep, stack)
                if percent:
                    ax.set_ylim(0, 100)
                ax.set_ylabel(ylabel)
                ax.set_title(f"{scene}: {title}", fontsize=9)
        fig.legend(handles=legend + list(extra_legend), fontsize=7, loc="center right", title="setup, vertices")
        fig.tight_layout(rect=(0, 0, 1 - legend_width / width, 1))
        paths.append(out / name)
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    figure("formats_bytes.png", [("L1 bytes per ray: nodes (solid), vertices (hatched, on top)",
                                  lambda r: per_ray(r, "l1_node"), _every_setup,
                                  lambda r: per_ray(r, "l1_vertex"))], "bytes per ray",
           [Patch(facecolor="white", edgecolor="black", hatch="///", label="vertex bytes (on top)")])
    figure("formats_hit_rates.png", [
        ("L1 node hit rate", lambda r: r["l1_hit_nodes"], _every_setup, None),
        ("L1 vertex hit rate", lambda r: r["l1_hit_vertices"], _every_setup, None),
        ("L2 hit rate, nodes", lambda r: r["l2_hit_nodes"], lambda s: s[0], None),
        ("L2 hit rate, vertices", lambda r: r["l2_hit_vertices"], lambda s: s[0], None),
    ], "hit rate [%]", columns=2, percent=True)
    figure("formats_memory.png", [("bytes filled from main memory per ray", lambda r: per_ray(r, "fill"),
                                   _every_setup, None)], "bytes per ray")
    figure("formats_throughput.png", [("throughput", lambda r: r["throughput_mrays"], _every_setup, None)], "Mrays/s")
    return paths + write_format_heatmaps(records, out)


def heat_map_run(run) -> bool:
    """Whether a formats run keeps its per-pixel node bytes for a heat map: L2 and treelets off
    (the bytes a structure's rays fetch do not depend on the L2)."""
    o = dict(run.options)
    return not o.get("l2") and not o.get("treelets")


def write_format_heatmaps(records: list[dict], out: Path) -> list[Path]:
    """Per scene and vertex layout, one heat map per structure of the L1 node bytes each pixel's
    rays fetched (tail, L2 and treelets off), all at one scale, so that a colour is the same
    bytes in every structure's map: heat_nodes_<scene>_<layout>_<accel>.png."""
    from rtecl.heatmap import write_heatmap

    paths = []
    for scene, rows in by_scene(records).items():
        for layout in VERTEX_LAYOUTS:
            maps = {accel: np.load(r["heatmap"]) for (accel, lay), setups in rows.items() if lay == layout
                    for r in [setups.get((False, False))] if r and r.get("heatmap") and Path(r["heatmap"]).exists()}
            if not maps:
                continue
            scale = (0.0, max(float(m.max()) for m in maps.values()) or 1.0)
            for accel, values in sorted(maps.items(), key=lambda kv: _rank(kv[0], FORMAT_ACCELS)):
                paths.append(out / f"heat_nodes_{scene}_{layout}_{accel}.png")
                write_heatmap(paths[-1], values, "nodes", "node bytes", scale=scale,
                              title=f"{scene}, {accel}, {layout} vertices: L1 node bytes per pixel (tail, L2 off)")
    return paths
