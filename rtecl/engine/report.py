"""Every figure a run reports, derived from the raw counters in this one place (SPEC §5).

Hit rates are percent of requests; bandwidths are GB/s (1e9 B/s) at the configured clock.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rtecl.engine.config import EngineConfig


def _pct(num: int, den: int):
    return 100.0 * num / den if den else None


def fill_bytes(c: dict[str, int]) -> int:
    """Bytes filled from main memory: cache lines and stack spills."""
    return c["mem_line_bytes"] + c["stack_spill_bytes"]


def ray_transfers(c: dict[str, int]) -> dict[str, int]:
    """Records that crossed main memory through a queue (SPEC §5), by crossing: a ray or result
    record each (a treelet record with its stack entries), a queue pointer each update."""
    return {
        "shader_ray_stores": c["rays_submitted"],
        "io_ray_loads": c["input_rays_loaded"],
        "io_result_stores": c["rays_finished"],
        "shader_result_reads": c["rays_finished"],
        "treelet_stores": c["treelet_rays_stored"],
        "treelet_loads": c["treelet_rays_loaded"],
        "queue_pointers": c["queue_pointer_updates"],
    }


def ray_traffic(c: dict[str, int], sizes: dict[str, int]) -> dict[str, int]:
    """Bytes of ``ray_transfers``, by crossing: each record at its counted size
    (``records.counted_sizes``), a treelet record's stack entries added."""
    size = {"shader_ray_stores": sizes["queue_ray"], "io_ray_loads": sizes["queue_ray"], "io_result_stores": sizes["result"],
            "shader_result_reads": sizes["result"], "treelet_stores": sizes["treelet_ray"],
            "treelet_loads": sizes["treelet_ray"], "queue_pointers": sizes["queue_pointer"]}
    out = {k: n * size[k] for k, n in ray_transfers(c).items()}
    out["treelet_stores"] += c["treelet_entries_stored"] * sizes["treelet_entry"]
    out["treelet_loads"] += c["treelet_entries_loaded"] * sizes["treelet_entry"]
    return out


#: The design's accounting of ray traffic (issue 13/16): every ray record is 32 B, and a move is
#: counted when a ray is written into a queue (by the shader into the input queue, by the engine
#: into a treelet queue at a crossing). It is the one reading that gives the published ray column
#: without treelets exactly (0.14 GB = 4,456,448 rays x 32 B x 1 move); a load, a result or a
#: queue pointer counted too would double it or more.
DESIGN_RECORD_BYTES = 32


def design_ray_moves(c: dict[str, int]) -> int:
    """Ray-record moves the design's accounting counts: stores into any queue."""
    return c["rays_submitted"] + c["treelet_rays_stored"]


def prefetch_figures(c: dict[str, int], cfg: EngineConfig) -> dict:
    """Treelet prefetching's figures (None where it is off): accuracy (lines used before their
    eviction over lines filled), coverage (demand misses avoided: used lines over those and the
    demand misses left in the target cache), the share of used lines that came late (first
    used while in flight), and the bytes its fills took from main memory."""
    mode = cfg.treelet_prefetch
    if mode == "off":
        return dict.fromkeys(("prefetch_accuracy", "prefetch_coverage", "prefetch_late_share", "prefetch_fill_bytes"))
    used, fills = c["prefetch_used"], c["prefetch_fills"]
    if mode == "l1":
        left = c["l1_node_miss"] + (c["l1_vertex_miss"] if cfg.treelet_prefetch_vertices else 0)
    else:
        left = c["l2_node_miss"] + (c["l2_vertex_miss"] if cfg.treelet_prefetch_vertices else 0)
    if mode == "l2":
        from_memory = fills * cfg.l2_line
    elif cfg.l2:
        from_memory = c["l2_prefetch_miss"] * cfg.l2_line
    elif not cfg.treelet_prefetch_vertices or cfg.l1_vertex_line == cfg.l1_node_line:
        from_memory = fills * cfg.l1_node_line
    else:  # fills of two line sizes, which the counters do not tell apart
        from_memory = None
    return {"prefetch_accuracy": _pct(used, fills), "prefetch_coverage": _pct(used, used + left),
            "prefetch_late_share": _pct(c["prefetch_late"], used), "prefetch_fill_bytes": from_memory}


def figures(c: dict[str, int], cycles: int, cfg: EngineConfig, host_s: float,
            sizes: dict[str, int]) -> dict:
    """The SPEC §5 figures and the where-the-cycles-went breakdown, from counters ``c`` and the
    counted record sizes ``sizes``."""
    seconds = cycles / (cfg.clock_ghz * 1e9) if cycles else 0.0

    def gbs(nbytes):
        return nbytes / seconds / 1e9 if seconds else None

    l2 = cfg.l2
    rays = c["rays_finished"]
    traffic = ray_traffic(c, sizes)
    ray_bytes = sum(traffic.values())
    filled = fill_bytes(c)
    latency_sum = c["result_cycle_sum"] - c["store_cycle_sum"]
    thread_cycles = cfg.threads * cfg.units * cycles
    peak_bytes = cfg.mem_gbs * 1e9 * seconds
    out = {
        "rays": rays,
        "cycles": cycles,
        "clock_ghz": cfg.clock_ghz,
        "throughput_mrays": rays / seconds / 1e6 if seconds else None,
        "l1_hit_vertices": _pct(c["l1_vertex_hit"], c["l1_vertex_access"]),
        "l1_hit_nodes": _pct(c["l1_node_hit"], c["l1_node_access"]),
        "l1_bw_vertices_gbs": gbs(c["l1_vertex_bytes"]),
        "l1_bw_nodes_gbs": gbs(c["l1_node_bytes"]),
        "l2_hit_vertices": _pct(c["l2_vertex_hit"], c["l2_vertex_access"]) if l2 else None,
        "l2_hit_nodes": _pct(c["l2_node_hit"], c["l2_node_access"]) if l2 else None,
        # What each L1 asks of the L2: its misses, one L1 line each.
        "l2_bw_vertices_gbs": gbs(c["l1_vertex_miss"] * cfg.l1_vertex_line) if l2 else None,
        "l2_bw_nodes_gbs": gbs(c["l1_node_miss"] * cfg.l1_node_line) if l2 else None,
        "ray_bytes": ray_bytes,
        "ray_traffic": traffic,
        "ray_bw_gbs": gbs(ray_bytes),
        "ray_gb_per_frame": ray_bytes / 1e9,
        "fill_bytes": filled,
        "fill_bw_gbs": gbs(filled),
        "fill_gb_per_frame": filled / 1e9,
        "mem_bw_gbs": gbs(filled + ray_bytes),
        # The design's accounting of the same traffic (DESIGN_RECORD_BYTES), beside ours.
        "ray_gb_frame_published_reading": DESIGN_RECORD_BYTES * design_ray_moves(c) / 1e9,
        "mem_bw_design_accounting": gbs(filled) + DESIGN_RECORD_BYTES * design_ray_moves(c) / 1e9
        if seconds else None,
        # Invariants of the workload and the tree (issue 13/16): what a ray and a thread fetch.
        "node_bytes_per_ray": c["l1_node_bytes"] / rays if rays else None,
        "vertex_bytes_per_ray": c["l1_vertex_bytes"] / rays if rays else None,
        "nodes_per_ray": c["node_fetches"] / rays if rays else None,
        "nodes_per_thread": c["node_fetches"] / c["threads_loaded"] if c["threads_loaded"] else None,
        "triangle_tests_per_ray": c["triangle_tests"] / rays if rays else None,
        "geom_passes_per_thread": c["geom_passes"] / c["threads_loaded"] if c["threads_loaded"] else None,
        "rays_per_thread": c["rays_loaded"] / c["threads_loaded"] if c["threads_loaded"] else None,
        # SPEC §5's reading of the published memory column: fills per second plus ray GB per frame.
        "mem_bw_published_reading": gbs(filled) + ray_bytes / 1e9 if seconds else None,
        "latency_cycles": latency_sum / rays if rays else None,
        # Little's law: rays in the system on average = latency x throughput.
        "rays_in_flight_mean": latency_sum / cycles if cycles else None,
        "crossings_per_ray": c["treelet_rays_loaded"] / rays if rays and cfg.treelets else None,
        **prefetch_figures(c, cfg),
        "units": cfg.units,
        # Main memory (SPEC §7): what it moved against its peak, and what a fill waited.
        "dram_utilisation": (filled + ray_bytes) / peak_bytes if peak_bytes else None,
        "mem_latency_mean": c["mem_latency_sum"] / c["mem_lines"] if c["mem_lines"] else None,
        "mem_queue_cycles": c["mem_queue_cycles"],
        "mem_queue_mean": c["mem_queue_cycles"] / c["mem_lines"] if c["mem_lines"] else None,
        "queue_switches": c["queue_switches"] if cfg.treelets else None,
        "avg_queue_size": (c["switch_queue_sum"] / c["queue_switches"] if c["queue_switches"] else None)
        if cfg.treelets else None,
        "host_s": host_s,
        "sim_rays_per_host_s": rays / host_s if host_s else None,
        "sim_cycles_per_host_s": cycles / host_s if host_s else None,
        # Where the cycles went.
        "trav_utilisation": c["trav_busy_cycles"] / cycles / cfg.units if cycles else None,
        "geom_utilisation": c["geom_busy_cycles"] / cycles / cfg.units if cycles else None,
        "mean_threads_occupied": (thread_cycles - c["tc_idle"]) / cycles if cycles else None,
        "trav_idle": {k: c[f"trav_idle_{k}"] / cycles / cfg.units if cycles else None
                      for k in ("mem", "norays", "other")},
        "geom_idle": {k: c[f"geom_idle_{k}"] / cycles / cfg.units if cycles else None
                      for k in ("mem", "norays", "other")},
        "thread_time": {
            k: c[f"tc_{k}"] / thread_cycles if thread_cycles else None
            for k in ("idle", "trav_pipe", "geom_pipe", "trav_mem", "geom_mem", "trav_wait", "geom_wait")
        },
    }
    return out


def channel_figures(channel_bytes, cycles: int, cfg) -> dict:
    """Each memory channel's bytes and the busiest one's utilisation (None at unlimited
    bandwidth, where channels keep no time): a busiest channel near 100% against a lower mean
    is an imbalance of the interleaving; both well below it, bursts the machine cannot hide."""
    seconds = cycles / (cfg.clock_ghz * 1e9) if cycles else 0.0
    per_channel_peak = cfg.mem_gbs * 1e9 * seconds / max(cfg.mem_channels, 1)
    nbytes = [int(b) for b in channel_bytes]
    return {"channel_bytes": nbytes,
            "dram_channel_utilisation_max": max(nbytes) / per_channel_peak if per_channel_peak else None}


def latency_percentile(histogram: np.ndarray, q: float) -> float | None:
    """The q-th percentile (0-100) of the memory latency from its histogram: the upper edge of
    the bin holding it (exact in the 1-cycle bins below 8192 cycles, within 1/64 of an octave
    above)."""
    from rtecl.engine.memory import latency_bin_edges

    total = int(histogram.sum())
    if not total:
        return None
    k = int(np.searchsorted(np.cumsum(histogram, dtype=np.float64), q / 100 * total))
    return float(latency_bin_edges()[k + 1] - 1)


def units_detail(rows: list[dict[str, int]], cycles: int) -> list[dict]:
    """Per unit: its rays, how busy its traversal and geometry units were, its L1 hit rates and
    L2 requests, and its queue switches."""
    return [{
        "unit": u, "rays": c["rays_finished"],
        "trav_utilisation": c["trav_busy_cycles"] / cycles if cycles else None,
        "geom_utilisation": c["geom_busy_cycles"] / cycles if cycles else None,
        "l1_hit_vertices": _pct(c["l1_vertex_hit"], c["l1_vertex_access"]),
        "l1_hit_nodes": _pct(c["l1_node_hit"], c["l1_node_access"]),
        "l2_requests": c["l2_node_access"] + c["l2_vertex_access"],
        "mem_lines": c["mem_lines"], "queue_switches": c["queue_switches"],
    } for u, c in enumerate(rows)]


@dataclasses.dataclass(frozen=True)
class Figure:
    """How a derived figure is shown: its label, its unit ("" for a count) and its format."""

    label: str
    unit: str
    fmt: str

    def heading(self, unit: str | None = None) -> str:
        """``label [unit]``; ``unit`` where a table shows it scaled."""
        u = self.unit if unit is None else unit
        return f"{self.label} [{u}]" if u else self.label


#: Every figure a report shows, by record key: the one table of labels that ``format_column``
#: and the studies' tables (rtecl.study) print.
FIGURES = {
    "rays": Figure("rays", "", "{:,}"),
    "cycles": Figure("cycles", "", "{:,}"),
    "throughput_mrays": Figure("throughput", "Mrays/s", "{:.1f}"),
    "l1_hit_vertices": Figure("L1 hit rate vertices", "%", "{:.1f}"),
    "l1_hit_nodes": Figure("L1 hit rate nodes", "%", "{:.1f}"),
    "l1_bw_vertices_gbs": Figure("L1 bandwidth vertices", "GB/s", "{:.2f}"),
    "l1_bw_nodes_gbs": Figure("L1 bandwidth nodes", "GB/s", "{:.2f}"),
    "l2_hit_vertices": Figure("L2 hit rate vertices", "%", "{:.1f}"),
    "l2_hit_nodes": Figure("L2 hit rate nodes", "%", "{:.1f}"),
    "l2_bw_vertices_gbs": Figure("L2 bandwidth vertices", "GB/s", "{:.2f}"),
    "l2_bw_nodes_gbs": Figure("L2 bandwidth nodes", "GB/s", "{:.2f}"),
    "ray_bw_gbs": Figure("ray bandwidth", "GB/s", "{:.2f}"),
    "ray_gb_per_frame": Figure("ray traffic", "GB/frame", "{:.3f}"),
    "fill_bw_gbs": Figure("fill bandwidth", "GB/s", "{:.2f}"),
    "mem_bw_gbs": Figure("memory bandwidth", "GB/s", "{:.2f}"),
    "mem_bw_published_reading": Figure("fills/s + ray GB/frame", "GB/s + GB", "{:.1f}"),
    "ray_gb_frame_published_reading": Figure("ray traffic, the design's accounting", "GB/frame", "{:.3f}"),
    "mem_bw_design_accounting": Figure("fills/s + ray GB/frame, the design's accounting", "GB/s + GB", "{:.1f}"),
    "node_bytes_per_ray": Figure("L1 node bytes per ray", "B", "{:.1f}"),
    "vertex_bytes_per_ray": Figure("L1 vertex bytes per ray", "B", "{:.1f}"),
    "nodes_per_ray": Figure("node fetches per ray", "", "{:.2f}"),
    "nodes_per_thread": Figure("node fetches per thread load", "", "{:.2f}"),
    "triangle_tests_per_ray": Figure("triangle tests per ray", "", "{:.2f}"),
    "geom_passes_per_thread": Figure("geometry passes per thread load", "", "{:.2f}"),
    "rays_per_thread": Figure("rays per thread load", "", "{:.2f}"),
    "latency_cycles": Figure("latency", "cycles", "{:,.0f}"),
    "mem_latency_text": Figure("memory latency mean / p99", "cycles", "{}"),
    "dram_utilisation": Figure("DRAM utilisation", "", "{:.1%}"),
    "rays_in_flight_mean": Figure("rays in flight (mean)", "", "{:,.0f}"),
    "queue_switches": Figure("queue switches", "", "{:,.0f}"),
    "avg_queue_size": Figure("avg. queue size", "", "{:.0f}"),
    "crossings_per_ray": Figure("treelet crossings per ray", "", "{:.2f}"),
    "trav_utilisation": Figure("traversal unit busy", "", "{:.1%}"),
    "geom_utilisation": Figure("geometry unit busy", "", "{:.1%}"),
    "mean_threads_occupied": Figure("mean threads occupied", "", "{:.1f}"),
    "host_s": Figure("host seconds", "", "{:.2f}"),
    "sim_rays_per_host_s": Figure("simulated rays / host s", "", "{:,.0f}"),
    "sim_cycles_per_host_s": Figure("simulated cycles / host s", "", "{:,.0f}"),
    "prefetch_accuracy": Figure("prefetch accuracy", "%", "{:.1f}"),
    "prefetch_coverage": Figure("prefetch coverage", "%", "{:.1f}"),
    "prefetch_late_share": Figure("prefetched lines used late", "%", "{:.1f}"),
}

#: The figures of ``rtecl simulate``'s printed column, in order.
COLUMN = ("rays", "cycles", "throughput_mrays", "l1_hit_vertices", "l1_hit_nodes", "l1_bw_vertices_gbs",
          "l1_bw_nodes_gbs", "l2_hit_vertices", "l2_hit_nodes", "l2_bw_vertices_gbs", "l2_bw_nodes_gbs",
          "ray_bw_gbs", "ray_gb_per_frame", "ray_gb_frame_published_reading", "fill_bw_gbs", "mem_bw_gbs", "latency_cycles", "mem_latency_text",
          "dram_utilisation", "rays_in_flight_mean", "queue_switches", "avg_queue_size", "crossings_per_ray",
          "prefetch_accuracy", "prefetch_coverage", "prefetch_late_share",
          "node_bytes_per_ray", "vertex_bytes_per_ray", "nodes_per_ray", "nodes_per_thread", "triangle_tests_per_ray",
          "trav_utilisation", "geom_utilisation", "mean_threads_occupied", "host_s", "sim_rays_per_host_s",
          "sim_cycles_per_host_s")


def per_ray(rec: dict, what: str) -> float | None:
    """Bytes per finished ray of a record: ``l1_node`` (what the L1 node cache delivered to the
    traversal unit), ``l1_vertex`` (what the L1 vertex cache delivered to the geometry unit:
    index records, vertices, instance matrix rows) or ``fill`` (filled from main memory: lines
    and stack spills); None without finished rays."""
    c = rec["counters"]
    nbytes = {"l1_node": c["l1_node_bytes"], "l1_vertex": c["l1_vertex_bytes"],
              "fill": fill_bytes(c)}[what]
    return nbytes / c["rays_finished"] if c["rays_finished"] else None


def format_column(rec: dict) -> str:
    """The figures as a two-column text table (``-`` where a figure does not apply); where the
    record is the mean of several frames (rtecl.engine.replicates), each with its interval's
    half-width and the frames' standard deviation."""
    lines = []
    spread = (rec.get("approximate") or {}).get("figures") or (rec.get("seeds") or {}).get("figures") or {}
    for key in COLUMN:
        v, f = rec.get(key), FIGURES[key]
        # A count averaged over frames is shown whole.
        fmt = "{:,.0f}" if f.fmt == "{:,}" and isinstance(v, float) or spread.get(key) and f.fmt == "{:,}" else f.fmt
        text = '-' if v is None else fmt.format(v)
        s = spread.get(key)
        if v is not None and s and s["interval"] is not None and s["sd"]:
            half = (s["interval"][1] - s["interval"][0]) / 2
            text += f" ± {fmt.format(half)} (sd {fmt.format(s['sd'])})"
        lines.append(f"{f.heading():30} {text}")
    for unit in ("trav", "geom"):
        idle = rec.get(f"{unit}_idle") or {}
        if idle:
            name = "traversal" if unit == "trav" else "geometry"
            lines.append(f"{name + ' idle: mem/no rays/other':34} "
                         + " / ".join(f"{(idle[k] or 0):.1%}" for k in ("mem", "norays", "other")))
    tt = rec.get("thread_time") or {}
    if tt:
        lines.append("thread time: " + ", ".join(
            f"{label} {(tt[k] or 0):.1%}" for k, label in (
                ("idle", "no ray"), ("trav_pipe", "in traversal"), ("geom_pipe", "in geometry"),
                ("trav_mem", "memory (traversal)"), ("geom_mem", "memory (geometry)"),
                ("trav_wait", "waiting for the busy traversal unit"),
                ("geom_wait", "waiting for the busy geometry unit"))))
    return "\n".join(lines)
