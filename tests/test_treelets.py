"""Treelets in the engine: a re-laid image traces identically, and the engine with treelet
queues and the lazy scheduler (same hits, every ray accounted for, the switch sequence of a
hand-built case, every kernel decision equal to the host reference)."""

import numpy as np
import pyopencl as cl
import pytest

import raygen
from rtecl import layouts as L
from rtecl.accel import build
from rtecl.accel.treelets import partition
from rtecl.engine import EngineConfig
from rtecl.engine.frame import run_frame
from rtecl.engine.machine import Engine
from rtecl.host.scheduler import LazyScheduler
from rtecl.procedural import BUILTIN_SCENES
from rtecl.scene import Scene
from rtecl.trace import Tracer
from test_engine import RayList


@pytest.mark.parametrize("accel", ["bkd", "bkd16", "nbvh", "cbvh", "bvh4", "cwbvh", "cwbvh2"])
def test_relaid_image_traces_identically(rt, accel):
    sc = BUILTIN_SCENES["foliage" if accel.endswith("2") else "room"](0.02)
    img = build(sc, accel)
    relaid, _ = partition(img, 1024)
    lo, hi = sc.bounds
    rays = raygen.random_rays(2000, lo, hi, np.random.default_rng(3))
    a, b = Tracer(img, rt).trace(rays), Tracer(relaid, rt).trace(rays)
    for f in ("t", "prim", "u", "v"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


@pytest.mark.parametrize("accel", ["bkd", "nbvh", "cbvh"])
def test_engine_hits_with_treelets_equal_hits_without(rt, accel):
    sc = BUILTIN_SCENES["room"](0.02)
    img = build(sc, accel)
    lo, hi = sc.bounds
    rays = raygen.random_rays(3000, lo, hi, np.random.default_rng(4))
    any_hit = np.zeros(len(rays), bool)
    any_hit[::3] = True
    plain = RayList(rays, any_hit)
    run_frame(Engine(img, rt), plain)
    sh = RayList(rays, any_hit)
    eng = Engine(img, rt, EngineConfig(treelets=True, treelet_kb=1), pool_capacity=len(rays))
    frame = run_frame(eng, sh)
    c = ~any_hit
    for f in ("t", "prim", "u", "v"):
        np.testing.assert_array_equal(sh.results["hit"][f][c], plain.results["hit"][f][c])
    np.testing.assert_array_equal(sh.results["hit"]["prim"][any_hit] >= 0,
                                  plain.results["hit"]["prim"][any_hit] >= 0)
    k = frame.counters
    assert k["queue_switches"] > 10 and k["treelet_rays_stored"] == k["treelet_rays_loaded"] > 0
    # Every ray is accounted for across all queues at the end of the frame.
    tq = np.empty(eng.treelets.count, L.TREELET_QUEUE)
    cl.enqueue_copy(rt.queue, tq, eng.d_tq)
    assert not tq["size"].any() and int(eng.state["pool_queued"][0]) == 0 and eng.queued == 0
    assert k["rays_finished"] == len(rays)


def _four_triangles():
    # Along x: A [0, 1], B [3, 4], C [6, 7], D [9, 10] in the plane z = 0. The B-KD tree: a root
    # splitting {A, B} from {C, D}, and one node above each pair.
    xs = [0.0, 3.0, 6.0, 9.0]
    tris = np.array([[[x, 0, 0], [x + 1, 0, 0], [x, 1, 0]] for x in xs], np.float32)
    return Scene("four", "test", tris, np.arange(4, dtype=np.int32), 4, 0)


def test_switch_sequence_worked_out_by_hand(rt):
    img = build(_four_triangles(), "bkd")
    assert len(img.nodes) == 3
    # One node per treelet: treelet 0 the root, 1 the node above A and B, 2 above C and D.
    relaid, tl = partition(img, 32)
    eng = Engine(relaid, rt, EngineConfig(treelets=True, treelet_kb=1), trace_capacity=4096,
                 treelets=tl, pool_capacity=64)
    assert tl.count == 3
    xs = [0.25, 0.5, 3.5, 6.5, 6.6, 9.5, 9.6, 9.7]
    rays = np.array([[x, 0.25, 1, 0, 0, 0, -1, np.inf] for x in xs], np.float32)
    sh = RayList(rays, np.zeros(len(rays), bool))
    run_frame(eng, sh)
    assert list(sh.results["hit"]["prim"]) == [0, 0, 1, 2, 2, 3, 3, 3]
    trace = eng.trace()
    switches = [tuple(int(v) for v in trace[i:i + 2, 1]) for i in np.flatnonzero(trace[:, 0] == 3)]
    # The 8 new rays fill the root's queue: switch to it (8). The first thread (rays 0-3) leaves
    # the root at cycle 614 (600 memory, 14 traversal), sending 3 rays to treelet 1 and 1 to
    # treelet 2; the IO unit finds the root's queue empty and takes the largest, treelet 1 (3),
    # emptying it. At 615 it switches again, to treelet 2 and its 1 ray, before the second
    # thread's last pass in that cycle sends 4 more there: they join the active queue and run
    # in the same run, without another switch.
    assert switches == [(0, 8), (1, 3), (2, 1)]


def test_every_kernel_decision_equals_the_host_scheduler(rt):
    sc = BUILTIN_SCENES["room"](0.002)
    img = build(sc, "bkd")
    relaid, tl = partition(img, 1024)
    assert 8 < tl.count <= 64
    eng = Engine(relaid, rt, EngineConfig(treelets=True), trace_capacity=1 << 20, treelets=tl,
                 pool_capacity=4000)
    lo, hi = sc.bounds
    rays = raygen.random_rays(4000, lo, hi, np.random.default_rng(5))
    run_frame(eng, RayList(rays, np.zeros(len(rays), bool)))
    trace = eng.trace()
    trace = trace[trace[:, 0] >= 3]
    sched, active, decisions, i = LazyScheduler(), -1, 0, 0
    while i < len(trace):
        assert trace[i, 0] == 5
        sizes = trace[i:i + tl.count, 1].astype(np.int64)
        assert np.all(trace[i:i + tl.count, 0] == 5)
        i += tl.count
        chosen = sched.choose(sizes, active)
        assert trace[i, 0] == 3 and trace[i + 1, 0] == 4
        assert (int(trace[i, 1]), int(trace[i + 1, 1])) == (chosen, int(sizes[chosen]))
        active, i, decisions = chosen, i + 2, decisions + 1
    assert decisions > 10
