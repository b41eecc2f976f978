"""The engine's raw event counters: one list of names, shared by the kernel and the report.

The kernel sees each name as a macro ``C_<NAME>`` (its index into one ``ulong`` array), passed at
build time from ``NAMES``, so the two sides cannot disagree. Derived figures (hit rates, GB/s)
are computed from these in ``rtecl.engine.report``, never counted separately.
"""

from __future__ import annotations

import numpy as np

_CACHE = ("access", "hit", "merged", "miss")

#: Counter names, in kernel index order.
NAMES = (
    # IO unit and queues: rays loaded into threads (from the input queue among them), results
    # written; the cycles at which rays were stored into the input queue and their results
    # written, summed (their difference is the rays' total latency)
    "rays_loaded", "input_rays_loaded", "rays_finished", "threads_loaded", "store_cycle_sum",
    "result_cycle_sum",
    # treelets: queue records stored and loaded, the stack entries they wrote and read, runs cut
    # at the load limit, switches of the active queue and the sizes of the queues switched to
    "treelet_rays_stored", "treelet_rays_loaded", "treelet_entries_stored", "treelet_entries_loaded",
    "treelet_runs_cut", "queue_switches", "switch_queue_sum",
    # units
    "trav_passes", "trav_busy_cycles", "node_fetches", "geom_passes", "instance_passes",
    "triangle_tests",
    # caches: requests, hits, requests merged into a fill in flight, misses; bytes delivered
    *(f"l1_node_{k}" for k in _CACHE), "l1_node_bytes",
    *(f"l1_vertex_{k}" for k in _CACHE), "l1_vertex_bytes",
    *(f"l2_node_{k}" for k in _CACHE), *(f"l2_vertex_{k}" for k in _CACHE),
    "mem_lines", "mem_line_bytes", "stack_spill_bytes",
    # main memory: cycles fills waited for their channel, and their latency summed
    "mem_queue_cycles", "mem_latency_sum",
    # thread-cycles by state: where the 64 threads' time went (they sum to threads x cycles)
    "tc_idle", "tc_trav_pipe", "tc_geom_pipe", "tc_trav_mem", "tc_geom_mem",
    "tc_trav_wait", "tc_geom_wait",
    # cycles in which a unit issued nothing, by cause (a geometry issue that misses counts as
    # idle waiting for memory: it used the issue cycle but not the unit)
    "trav_idle_mem", "trav_idle_norays", "trav_idle_other",
    "geom_idle_mem", "geom_idle_norays", "geom_idle_other", "geom_busy_cycles",
    "max_stack_depth", "max_record_depth",
)


def defines() -> tuple[tuple[str, str], ...]:
    """Build-time macros ``C_<NAME>=index`` and ``N_COUNTERS``."""
    return tuple((f"C_{n.upper()}", str(i)) for i, n in enumerate(NAMES)) + (("N_COUNTERS", str(len(NAMES))),)


def as_dict(values: np.ndarray) -> dict[str, int]:
    """Counter values by name (plain ints) of one row."""
    return {n: int(values[i]) for i, n in enumerate(NAMES)}


def is_maximum(name: str) -> bool:
    """Whether counter ``name`` holds a largest value (``max_``), which combines by ``max``,
    not by adding."""
    return name.startswith("max_")


def totals(rows: np.ndarray) -> dict[str, int]:
    """The machine's counters from its rows (the shared row, then one per unit): sums, and the
    largest of the ``max_`` ones."""
    out = as_dict(rows.sum(axis=0, dtype=np.uint64))
    for i, n in enumerate(NAMES):
        if is_maximum(n):
            out[n] = int(rows[:, i].max())
    return out


def combine(counts: list[dict[str, int]]) -> dict[str, int]:
    """Counts of several runs as one (by name, host-side counts too): sums, and the largest
    of the ``max_`` ones."""
    return {k: max(c[k] for c in counts) if is_maximum(k) else sum(c[k] for c in counts) for k in counts[0]}
