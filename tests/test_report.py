"""SPEC §5's figures from hand-made counters, each result worked out in the comments."""

import pytest

from rtecl.engine import counters, records
from rtecl.engine.config import EngineConfig
from rtecl.engine.report import figures, format_column


def _counters(**values):
    c = {name: 0 for name in counters.NAMES}
    c.update(rays_submitted=0, launches=1)
    c.update(values)
    return c


# 2,000,000 cycles at 2 GHz: 1 ms.
CYCLES = 2_000_000
SIZES = records.counted_sizes()


def test_rates_and_cache_figures():
    c = _counters(rays_finished=1000, l1_vertex_access=400, l1_vertex_hit=300, l1_node_access=200,
                  l1_node_hit=50, l1_vertex_bytes=4_800_000, l1_node_bytes=1_600_000,
                  l2_vertex_access=100, l2_vertex_hit=90, l2_node_access=40, l2_node_hit=10,
                  l1_vertex_miss=1_000_000, l1_node_miss=250_000)
    f = figures(c, CYCLES, EngineConfig(l2=True), 1.0, SIZES)
    assert f["throughput_mrays"] == pytest.approx(1.0)  # 1000 rays / 1 ms
    assert f["l1_hit_vertices"] == pytest.approx(75.0)  # 300 of 400
    assert f["l1_hit_nodes"] == pytest.approx(25.0)  # 50 of 200
    assert f["l1_bw_vertices_gbs"] == pytest.approx(4.8)  # 4.8 MB in 1 ms
    assert f["l1_bw_nodes_gbs"] == pytest.approx(1.6)
    assert f["l2_hit_vertices"] == pytest.approx(90.0) and f["l2_hit_nodes"] == pytest.approx(25.0)
    # What each L1 asks of the L2: its misses, 16 B lines: 16 MB and 4 MB in 1 ms.
    assert f["l2_bw_vertices_gbs"] == pytest.approx(16.0) and f["l2_bw_nodes_gbs"] == pytest.approx(4.0)
    no_l2 = figures(c, CYCLES, EngineConfig(), 1.0, SIZES)
    assert no_l2["l2_hit_vertices"] is None and no_l2["l2_bw_nodes_gbs"] is None


def test_ray_traffic_every_crossing_at_hardware_size():
    c = _counters(rays_submitted=1000, input_rays_loaded=1000, rays_finished=1000,
                  treelet_rays_stored=500, treelet_entries_stored=700, treelet_rays_loaded=500,
                  treelet_entries_loaded=900, mem_line_bytes=3_000_000, stack_spill_bytes=200_000,
                  queue_pointer_updates=1000 + 250 + 2 * 1000 + 500 + 125)
    f = figures(c, CYCLES, EngineConfig(treelets=True), 1.0, SIZES)
    t = f["ray_traffic"]
    assert t["shader_ray_stores"] == 40_000 and t["io_ray_loads"] == 40_000  # 1000 x 40 B
    assert t["io_result_stores"] == 20_000 and t["shader_result_reads"] == 20_000  # 1000 x 20 B
    assert t["treelet_stores"] == 500 * 60 + 700 * 12 == 38_400
    assert t["treelet_loads"] == 500 * 60 + 900 * 12 == 40_800
    # A 4 B pointer per update: the input queue's tail per store (1000) and head per load of up
    # to 4 rays (250), the result queue's tail and head per result (2 x 1000), a treelet
    # queue's tail per store (500) and head per load (125).
    assert t["queue_pointers"] == 3875 * 4 == 15_500
    assert f["ray_bytes"] == 214_700
    assert f["ray_bw_gbs"] == pytest.approx(0.2147)  # 214,700 B in 1 ms
    assert f["ray_gb_per_frame"] == pytest.approx(0.0002147)
    # Fills: lines plus spills, 3.2 MB in 1 ms; memory: fills and rays together.
    assert f["fill_bytes"] == 3_200_000 and f["fill_bw_gbs"] == pytest.approx(3.2)
    assert f["mem_bw_gbs"] == pytest.approx(3.4147)
    # The published column's reading (SPEC §5): fills per second plus ray GB per frame.
    assert f["mem_bw_published_reading"] == pytest.approx(3.2 + 0.0002147)
    assert f["crossings_per_ray"] == pytest.approx(0.5)  # 500 treelet loads over 1000 rays
    # The design's accounting (issue 13/16): 32 B per store into a queue, 1000 by the shader and
    # 500 at crossings: 48,000 B; beside the fills per second, as the published column.
    assert f["ray_gb_frame_published_reading"] == pytest.approx(48e-6)
    assert f["mem_bw_design_accounting"] == pytest.approx(3.2 + 48e-6)


def test_invariants_per_ray_and_per_thread():
    c = _counters(rays_finished=1000, rays_loaded=1000, threads_loaded=250, node_fetches=6000,
                  l1_node_bytes=96_000, l1_vertex_bytes=140_000, triangle_tests=3500, geom_passes=2000)
    f = figures(c, CYCLES, EngineConfig(), 1.0, SIZES)
    assert f["node_bytes_per_ray"] == pytest.approx(96.0) and f["vertex_bytes_per_ray"] == pytest.approx(140.0)
    assert f["nodes_per_ray"] == pytest.approx(6.0) and f["nodes_per_thread"] == pytest.approx(24.0)
    assert f["triangle_tests_per_ray"] == pytest.approx(3.5) and f["geom_passes_per_thread"] == pytest.approx(8.0)
    assert f["rays_per_thread"] == pytest.approx(4.0)


def test_latency_and_littles_law():
    c = _counters(rays_finished=1000, result_cycle_sum=5_000_000_000, store_cycle_sum=1_000_000_000)
    f = figures(c, CYCLES, EngineConfig(), 1.0, SIZES)
    # 4e9 cycles of latency over 1000 rays: 4e6 each. Rays in flight: 4e6 cycles x 1000 rays
    # per 2e6 cycles = 2000 (latency x throughput / clock).
    assert f["latency_cycles"] == pytest.approx(4e6)
    assert f["rays_in_flight_mean"] == pytest.approx(2000.0)
    assert f["crossings_per_ray"] is None  # no treelets


def test_queue_switches():
    c = _counters(rays_finished=10, queue_switches=10, switch_queue_sum=250)
    f = figures(c, CYCLES, EngineConfig(treelets=True), 1.0, SIZES)
    assert f["queue_switches"] == 10 and f["avg_queue_size"] == pytest.approx(25.0)
    assert figures(c, CYCLES, EngineConfig(), 1.0, SIZES)["queue_switches"] is None


def test_where_the_cycles_went_and_host_speed():
    c = _counters(rays_finished=1000, trav_busy_cycles=500_000, geom_busy_cycles=1_500_000,
                  tc_idle=64 * CYCLES // 4, trav_idle_mem=1_000_000)
    f = figures(c, CYCLES, EngineConfig(), 0.5, SIZES)
    assert f["trav_utilisation"] == pytest.approx(0.25) and f["geom_utilisation"] == pytest.approx(0.75)
    assert f["mean_threads_occupied"] == pytest.approx(48.0)  # 64 threads, a quarter idle
    assert f["trav_idle"]["mem"] == pytest.approx(0.5)
    assert f["sim_rays_per_host_s"] == pytest.approx(2000.0)  # 1000 rays in 0.5 host s
    text = format_column({**f, "rays": 1000})
    assert "throughput [Mrays/s]           1.0" in text and "ray traffic [GB/frame]" in text
