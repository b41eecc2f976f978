"""The calibration study (``rtecl reproduce --study calibration``, issue 13/16): which values of the
design's unpublished inputs its machine-independent invariants select.

The objective of a grid point is the sum, over both shader models, of the squared log ratios of
our L1 node and vertex bytes per ray to the published ones (L2 and treelets off:
``rtecl.study.fidelity.published``); only those invariants are read, no validation cell. Inputs
the invariants cannot tell apart stay at their defaults: among the points within ``TIE`` of the
least objective, the one with the most inputs at their defaults wins, then the least objective.
"""

from __future__ import annotations

import math
from pathlib import Path

from rtecl.study.fidelity import inputs, published
from rtecl.study.plotting import colours, save
from rtecl.study.runs import CALIBRATION_GRID, FIDELITY_SHADERS, SWEEP_DEFAULTS

#: Points whose objective is within this factor of the least are not told apart.
TIE = 1.10

INVARIANTS = ("node_bytes_per_ray", "vertex_bytes_per_ray")


def grid_points(records: list[dict]) -> dict[tuple, dict[str, dict]]:
    """{grid point (values in CALIBRATION_GRID's order): {shader: record}}: records whose other
    sweep inputs are at their defaults."""
    names = [n for n, _ in CALIBRATION_GRID]
    out = {}
    for rec in records:
        got = inputs(rec)
        if any(got[k] != v for k, v in SWEEP_DEFAULTS.items() if k not in names):
            continue
        out.setdefault(tuple(got[n] for n in names), {})[rec["shader"]] = rec
    return out


def objective(by_shader: dict[str, dict]) -> float:
    """Sum over shader models of the squared log ratios of the invariants to the published."""
    return sum(math.log(rec[k] / published(sh)[k]) ** 2 for sh, rec in by_shader.items() for k in INVARIANTS)


def ranked(records: list[dict]) -> list[tuple[tuple, float, dict]]:
    """(grid point, objective, {shader: record}) of every point run under both shader models,
    least objective first."""
    pts = [(p, objective(by), by) for p, by in grid_points(records).items() if set(by) == set(FIDELITY_SHADERS)]
    return sorted(pts, key=lambda t: t[1])


def defaults_kept(point: tuple) -> int:
    """How many of a grid point's inputs are at their defaults."""
    return sum(v == SWEEP_DEFAULTS[n] for (n, _), v in zip(CALIBRATION_GRID, point))


def select(records: list[dict]) -> tuple[tuple, float] | None:
    """The selected grid point and its objective (None without a complete point)."""
    pts = ranked(records)
    if not pts:
        return None
    least = pts[0][1]
    tied = [t for t in pts if t[1] <= TIE * least]
    best = max(tied, key=lambda t: (defaults_kept(t[0]), -t[1]))
    return best[0], best[1]


def _v(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def format_calibration_tables(records: list[dict]) -> str:
    """Markdown: every grid point ranked by the objective, and the selection."""
    names = [n for n, _ in CALIBRATION_GRID]
    pts = ranked(records)
    lines = ["# rtecl reproduce --study calibration", "",
             "Every combination of the inputs that move the per-ray bytes, L2 and treelets off. Objective: "
             "the sum over tail and continuation of ln²(ours / published) of the L1 node and vertex bytes per "
             f"ray; points within {TIE:.2f}x of the least are not told apart, and of those the one with the most "
             "inputs at their defaults is selected.", ""]
    pub = {sh: published(sh) for sh in FIDELITY_SHADERS}
    lines += ["published: " + "; ".join(f"{sh} node {p['node_bytes_per_ray']:.0f} B, vertex "
                                       f"{p['vertex_bytes_per_ray']:.0f} B per ray" for sh, p in pub.items()), ""]
    head = " | ".join(f"{sh} node / vertex B, L1 hit n / v %" for sh in FIDELITY_SHADERS)
    lines += [f"| {' | '.join(names)} | {head} | objective |", "|" + "---|" * (len(names) + len(FIDELITY_SHADERS) + 1)]
    for point, j, by in pts:
        cells = [f"{by[sh]['node_bytes_per_ray']:.0f} / {by[sh]['vertex_bytes_per_ray']:.0f}, "
                 f"{by[sh]['l1_hit_nodes']:.0f} / {by[sh]['l1_hit_vertices']:.0f}" for sh in FIDELITY_SHADERS]
        lines.append(f"| {' | '.join(_v(v) for v in point)} | {' | '.join(cells)} | {j:.3f} |")
    chosen = select(records)
    if chosen:
        lines += ["", f"Selected: {', '.join(f'{n} {_v(v)}' for n, v in zip(names, chosen[0]))} "
                      f"(objective {chosen[1]:.3f}; least {pts[0][1]:.3f})", ""]
    return "\n".join(lines)


def write_calibration_tables(records: list[dict], path: Path) -> None:
    """Write ``format_calibration_tables(records)`` to ``path``."""
    Path(path).write_text(format_calibration_tables(records))


def write_calibration_plots(records: list[dict], out: Path) -> list[Path]:
    """``calibration.png``: per shader model, node against vertex bytes per ray of every grid
    point (colour: node and vertex layout; marker size: AO length), the published point a star."""
    pts = ranked(records)
    if not pts:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    layouts = sorted({(p[0], p[1]) for p, _, _ in pts})
    colour = dict(zip(layouts, colours(len(layouts))))
    fig, axes = plt.subplots(1, len(FIDELITY_SHADERS), figsize=(6 * len(FIDELITY_SHADERS), 5), squeeze=False)
    for ax, sh in zip(axes[0], FIDELITY_SHADERS):
        for point, _, by in pts:
            r = by[sh]
            ax.scatter(r["node_bytes_per_ray"], r["vertex_bytes_per_ray"], s=200 * min(point[2], 0.1) / 0.1 + 10,
                       color=colour[(point[0], point[1])], marker="o" if point[3] == "hashed" else "s", alpha=0.8)
        p = published(sh)
        ax.scatter(p["node_bytes_per_ray"], p["vertex_bytes_per_ray"], marker="*", s=250, color="black")
        ax.set_xlabel("L1 node bytes per ray")
        ax.set_ylabel("L1 vertex bytes per ray")
        ax.set_title(f"{sh}: grid points (size: AO length; square: stratified), published ★")
    from matplotlib.patches import Patch

    axes[0, 0].legend(handles=[Patch(color=colour[k], label=f"{k[0]}, {k[1]} vertices") for k in layouts], fontsize=7)
    return [save(fig, out / "calibration.png")]
