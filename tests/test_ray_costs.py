"""Per-ray costs (kernels/engine_costs.h, ``Engine(costs=...)``) and the heat maps of ``rtecl
simulate --heatmap`` (rtecl.engine.heat). The costs are checked against the machine's own
counters (every shared cost adds up to its counter, exactly), against the reference model ray by
ray (the reference matrix compares them for every exact case: rule 54), and the energy per pixel
against the frame's energy components."""

from __future__ import annotations

import numpy as np
import pytest

from rtecl.engine import EngineConfig, simulate
from rtecl.engine import energy, heat
from rtecl.engine.engine import PLANE_TESTS
from rtecl.engine.records import COST_SHARE, RayCost
from rtecl.heatmap import read_heatmap_scale
from rtecl.host.diffuse import DiffuseParams
from rtecl.refmodel.compare import CASES, Case, compare, frame_inputs
from test_cli import one_line_error, run

CONFIGS = [
    ("room", "bkd", "tail", {}),
    ("room", "bkd", "continuation", {"l2": True}),
    ("room", "bvh4", "tail", {"treelets": True, "l2": True, "units": 2}),
    ("city", "bkd2", "tail", {"l2": True}),
]


@pytest.mark.parametrize("scene,accel,shader,cfg", CONFIGS)
def test_every_shared_cost_adds_up_to_its_counter(rt, scene, accel, shader, cfg):
    sc, img, cam, ao = frame_inputs(Case("x", scene=scene, accel=accel, size=20, spp=3))
    config = EngineConfig(**cfg)
    with_costs = simulate(sc, img, rt, cam, ao, config, shader=shader, costs=True)
    plain = simulate(sc, img, rt, cam, ao, config, shader=shader)
    assert with_costs.frame.counters == plain.frame.counters  # keeping costs changes no counter
    c, k = with_costs.frame.counters, with_costs.costs.astype(np.int64).sum(axis=0)
    assert k[RayCost.NODE_BYTES] == COST_SHARE * c["l1_node_bytes"]
    assert k[RayCost.VERTEX_BYTES] == COST_SHARE * c["l1_vertex_bytes"]
    assert k[RayCost.L1_REQUESTS] == COST_SHARE * (c["l1_node_access"] + c["l1_vertex_access"])
    assert k[RayCost.L1_NODE_MISSES] == COST_SHARE * c["l1_node_miss"]
    assert k[RayCost.L1_VERTEX_MISSES] == COST_SHARE * c["l1_vertex_miss"]
    assert k[RayCost.L2_MISSES] == COST_SHARE * (c["l2_node_miss"] + c["l2_vertex_miss"])
    assert k[RayCost.L1_MERGED] == COST_SHARE * (c["l1_node_merged"] + c["l1_vertex_merged"])
    assert k[RayCost.NODE_FETCHES] == COST_SHARE * c["node_fetches"]
    assert k[RayCost.TRIANGLE_TESTS] == COST_SHARE * c["triangle_tests"]
    assert k[RayCost.LATENCY] == c["result_cycle_sum"] - c["store_cycle_sum"]


def test_pixel_energy_is_the_frames_dynamic_energy_of_caches_fills_and_tests(rt):
    sc, img, cam, ao = frame_inputs(Case("x", size=20, spp=3))
    for cfg in (EngineConfig(), EngineConfig(l2=True)):
        r = simulate(sc, img, rt, cam, ao, cfg, costs=True)
        for name, e in energy.PRESETS.items():
            per_ray = heat.ray_values(r.costs, "energy", cfg, PLANE_TESTS[img.layout], e)
            parts = r.record["energy"][name]["components_j"]
            attributed = sum(parts[k] for k in ("l1_nodes", "l1_vertices", "l2", "traversal", "geometry", "dram_fills"))
            assert per_ray.sum() * 1e-9 == pytest.approx(attributed, rel=1e-9)


def test_a_ray_id_belongs_to_its_pixel(rt):
    sc, img, cam, ao = frame_inputs(Case("x", size=12, spp=3))
    n = cam.width * cam.height
    assert sc.lights is not None  # the room's lamps: a diffuse path has 2 bounces and 3 next-event rays
    for params, per in ((ao, 3), (DiffuseParams(spp=3, depth=2), 3 * 5)):
        r = simulate(sc, img, rt, cam, params, EngineConfig(), costs=True)
        ids = np.arange(len(r.pixel_of))
        assert len(ids) == n * (1 + per)
        assert np.array_equal(r.pixel_of[:n], np.arange(n))
        assert np.array_equal(r.pixel_of[n:], np.repeat(np.arange(n), per))


def test_the_reference_model_attributes_the_same_costs(rt):
    for name in ("default", "diffuse-continuation-depth-3", "treelets-defer-l2"):
        c = compare(CASES[name], rt)
        assert not c.diffs, c.diffs


def test_cli_heatmap(capsys, tmp_path):
    out = tmp_path / "h.png"
    args = ("simulate", "--scene", "room:0.02", "--spp", "2", "--width", "16", "--height", "12")
    code, text, err = run(capsys, *args, "--heatmap", str(out), "--heatmap-of", "latency")
    assert code == 0, err
    assert f"{out}: heat map of latency (cycles per pixel)" in text
    assert read_heatmap_scale(out)["quantity"] == "latency" and read_heatmap_scale(out)["scale_max"] > 0
    code, text, err = run(capsys, *args, "--heatmap", str(out), "--heatmap-of", "energy")
    assert code == 0 and "of the frame's energy" in text, err
    for extra, needle in ((("--heatmap", str(tmp_path / "no" / "h.png")), "--heatmap"),
                          (("--heatmap-of", "misses"), "expected --heatmap F.png"),
                          (("--heatmap", str(out), "--parts", "2"), "an exact frame's pixels")):
        line = one_line_error(*run(capsys, *args, *extra)[:3:2])
        assert needle in line, line
