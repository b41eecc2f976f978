"""Plots of a campaign (matplotlib, PNG): throughput per configuration and scene, L1/L2 hit
rates, memory bandwidth against throughput."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _configs(records):
    return list(dict.fromkeys(r["label"] for r in records))


def write_plots(records: list[dict], out: Path) -> list[Path]:
    """Write throughput.png, hit_rates.png and bandwidth_vs_throughput.png into ``out``."""
    if not records:
        return []
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    scenes = list(dict.fromkeys(r["scene"] for r in records))
    configs = _configs(records)
    by = {(r["scene"], r["label"]): r for r in records}
    paths = []

    fig, ax = plt.subplots(figsize=(max(8, 1.2 * len(scenes) * len(configs) / 4), 5))
    width = 0.8 / len(configs)
    x = np.arange(len(scenes))
    for k, c in enumerate(configs):
        ax.bar(x + k * width, [by[(s, c)]["throughput_mrays"] if (s, c) in by else 0 for s in scenes],
               width, label=c)
    ax.set_xticks(x + 0.4 - width / 2, scenes)
    ax.set_ylabel("throughput [Mrays/s]")
    ax.set_title("Simulated throughput per configuration")
    ax.legend(fontsize=7, ncol=2)
    paths.append(out / "throughput.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(len(scenes), 1, figsize=(12, 3.2 * len(scenes)), squeeze=False)
    keys = [("l1_hit_vertices", "L1 vertices"), ("l1_hit_nodes", "L1 nodes"),
            ("l2_hit_vertices", "L2 vertices"), ("l2_hit_nodes", "L2 nodes")]
    for ax, s in zip(axes[:, 0], scenes):
        xc = np.arange(len(configs))
        for k, (key, name) in enumerate(keys):
            vals = [by[(s, c)].get(key) if (s, c) in by else None for c in configs]
            ax.bar(xc + k * 0.2, [v if v is not None else 0 for v in vals], 0.2, label=name)
        ax.set_xticks(xc + 0.3, configs, rotation=30, ha="right", fontsize=7)
        ax.set_ylim(0, 100)
        ax.set_ylabel("hit rate [%]")
        ax.set_title(s)
        ax.legend(fontsize=7, ncol=4)
    paths.append(out / "hit_rates.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 6))
    markers = "os^vD<>pP*hX"
    for i, s in enumerate(scenes):
        for k, c in enumerate(configs):
            if (s, c) in by:
                r = by[(s, c)]
                ax.scatter(r["mem_bw_gbs"], r["throughput_mrays"], marker=markers[k % len(markers)],
                           color=f"C{i}", label=f"{s}" if k == 0 else None)
    ax.set_xlabel("memory bandwidth [GB/s]")
    ax.set_ylabel("throughput [Mrays/s]")
    ax.set_title("Memory bandwidth against throughput (marker: configuration)")
    ax.legend(fontsize=8)
    paths.append(out / "bandwidth_vs_throughput.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths
