"""One frame in bands on several host cores (rtecl.engine.bands): approximate figures, but the
image and the rays exact, every ray accounted for, and the same figures however many host
threads run the bands."""

import dataclasses

import numpy as np
import pytest

from rtecl.accel import build
from rtecl.camera import camera_for
from rtecl.engine import EngineConfig, simulate
from rtecl.engine.frame import machine_counters, run_frame
from rtecl.engine.engine import Engine
from rtecl.engine.launches import EngineStackOverflow
from rtecl.engine.bands import cut_bands, run_split_frame
from rtecl.errors import InputError
from rtecl.host.ao import AOParams
from rtecl.host.shaders import SHADERS
from rtecl.procedural import BUILTIN_SCENES
from rtecl.trace import Tracer

#: Counts that depend on the rays alone when they form their packets in the input queue.
RAY_COUNTS = ("rays_finished", "rays_submitted", "input_rays_loaded", "node_fetches", "triangle_tests",
              "l1_node_access", "l1_vertex_access", "geom_passes", "threads_loaded")


@pytest.fixture(scope="module")
def room():
    sc = BUILTIN_SCENES["room"](0.02)
    return sc, dataclasses.replace(camera_for(sc), width=32, height=24), build(sc, "bkd")


@pytest.mark.parametrize("shader, cfg", [
    ("tail", dict(l2=True)),
    ("continuation", dict()),
    ("tail", dict(treelets=True)),
    ("tail", dict(treelets=True, treelet_crossing="defer", units=2)),
])
def test_bands_keep_the_image_and_the_rays_exact(rt, room, shader, cfg):
    sc, cam, img = room
    config, ao = EngineConfig(**cfg), AOParams(spp=4)
    exact = simulate(sc, img, rt, cam, ao, config, shader=shader)
    split = simulate(sc, img, rt, cam, ao, config, shader=shader, parts=3)
    assert exact.record["approximate"] is None
    assert split.record["approximate"]["method"] == "bands" and split.record["approximate"]["parts"] == 3
    assert np.array_equal(split.image, exact.image)
    same = ("rays_finished", "rays_submitted") if config.treelets else RAY_COUNTS
    assert {k: split.frame.counters[k] for k in same} == {k: exact.frame.counters[k] for k in same}
    # The bands are the frame, in order, each at a packet boundary; their cycles and rays add up.
    detail = split.record["approximate"]["bands"]
    assert [p["first_pixel"] for p in detail] == [0] + list(np.cumsum([p["pixels"] for p in detail[:-1]]))
    assert sum(p["pixels"] for p in detail) == cam.width * cam.height
    assert all(p["first_pixel"] % EngineConfig.PACKET == 0 for p in detail)
    assert sum(p["cycles"] for p in detail) == split.record["cycles"]
    assert sum(p["rays"] for p in detail) == split.record["rays"] == exact.record["rays"]
    # Per unit counters merge as the totals do.
    assert sum(u["rays"] for u in split.record["units_detail"]) == split.record["rays"]


def test_figures_do_not_depend_on_how_many_bands_run_at_once(rt, room):
    sc, cam, img = room
    cfg = EngineConfig(l2=True, treelets=True)

    def frame(threads):
        make = lambda: SHADERS["tail"](sc, cam.rays(), AOParams(spp=4))  # noqa: E731
        return run_split_frame(img, rt, cfg, make, 4, threads=threads)[0]

    one, three = frame(1), frame(3)
    assert machine_counters(one.counters) == machine_counters(three.counters)
    assert one.cycles == three.cycles and np.array_equal(one.image, three.image)
    assert np.array_equal(one.latency_histogram, three.latency_histogram)
    assert [(p["pixels"], p["cycles"]) for p in one.parts] == [(p["pixels"], p["cycles"]) for p in three.parts]


def test_a_band_that_fails_fails_the_frame(rt, room):
    sc, cam, img = room
    with pytest.raises(EngineStackOverflow, match="engine stack overflow"):
        simulate(sc, img, rt, cam, AOParams(spp=2), EngineConfig(stack_entries=1), parts=2)


def test_bands_cut_at_packets_into_equal_costs():
    bands = cut_bands(np.ones(1000), 7)
    assert np.array_equal(np.concatenate(bands), np.arange(1000))
    assert all(b[0] % 4 == 0 for b in bands) and max(map(len, bands)) - min(map(len, bands)) <= 4
    # The costly pixels go to smaller bands.
    costs = np.r_[np.full(400, 9.0), np.ones(600)]
    first, second = cut_bands(costs, 2)
    assert abs(costs[first].sum() - costs[second].sum()) <= 4 * 9 and len(first) < 400
    # Every band a packet at least, even where one pixel holds all the cost.
    assert [len(b) for b in cut_bands(np.r_[1e9, np.zeros(11)], 3)] == [4, 4, 4]
    assert [len(b) for b in cut_bands(np.ones(13), 4)] == [4, 4, 4, 1]
    with pytest.raises(InputError, match=r"--parts 5: expected 1 to 4 \(a band is at least one packet"):
        cut_bands(np.ones(13), 5)


def test_engines_on_one_runtime_keep_their_own_kernel_arguments(rt, room):
    sc, cam, img = room
    other = build(BUILTIN_SCENES["tiny"](), "bkd")
    cfg = EngineConfig()

    def shader():
        return SHADERS["tail"](sc, cam.rays(), AOParams(spp=2))

    alone = run_frame(Engine(img, rt, cfg), shader())
    first = Engine(img, rt, cfg)
    Engine(other, rt, cfg)  # the same kernel build, with other buffers
    beside = run_frame(first, shader())
    assert machine_counters(beside.counters) == machine_counters(alone.counters)
    assert np.array_equal(beside.image, alone.image)


def test_runtimes_with_own_queues_share_programs_not_kernels(rt, room):
    other = rt.with_own_queue()
    assert other.queue is not rt.queue and other.context is rt.context
    defines = Tracer(room[2], rt).defines + (("ANY_HIT", "0"),)
    assert other.program("trace.cl", defines) is rt.program("trace.cl", defines)
    assert other.kernel("trace.cl", "trace", defines) is not rt.kernel("trace.cl", "trace", defines)
    assert rt.kernel("trace.cl", "trace", defines) is rt.kernel("trace.cl", "trace", defines)
