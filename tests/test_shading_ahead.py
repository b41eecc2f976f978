"""Shading ahead (rtecl.engine.shading_ahead): the engine stores rays the shader prepared from the
functional primary hits, and every counter and the image stay those of a shader that makes each
ray when its parent's result comes back."""

import dataclasses

import numpy as np
import pytest

from rtecl.accel import build
from rtecl.camera import camera_for
from rtecl.engine import EngineConfig
from rtecl.engine.frame import machine_counters, run_frame
from rtecl.engine.engine import Engine
from rtecl.errors import RteclError
from rtecl.host.ao import AOParams, ao_sample_rays, pixel_sample_rays
from rtecl.host.shaders import SHADERS, TailShader
from rtecl.procedural import BUILTIN_SCENES


def _frames(rt, shader, batch=None, **cfg):
    sc = BUILTIN_SCENES["room"](0.02)
    cam = dataclasses.replace(camera_for(sc), width=24, height=16)
    img = build(sc, "bkd")
    out = {}
    for ahead in (True, False):
        sh = SHADERS[shader](sc, cam.rays(), AOParams(spp=4))
        # Prepared at the first stop, so that even these small frames run mostly ahead.
        out[ahead] = run_frame(Engine(img, rt, EngineConfig(**cfg)), sh, batch=batch, ahead=ahead, ahead_after=1)
    return out[True], out[False]


@pytest.mark.parametrize("shader", ["tail", "continuation"])
@pytest.mark.parametrize("cfg", [
    dict(),
    dict(treelets=True),
    # A small ring: stores wait on the host, and the engine leaves them to it meanwhile.
    dict(queue_capacity=64, staging_records=4),
    dict(treelets=True, queue_capacity=64, staging_records=4, units=2),
    dict(treelets=True, l2=True, launch_cycles=2_000),
], ids=["plain", "treelets", "small-ring", "small-ring-treelets-2-units", "treelets-l2-short-launches"])
def test_ahead_changes_no_counter_and_no_pixel(rt, shader, cfg):
    ahead, online = _frames(rt, shader, **cfg)
    assert machine_counters(ahead.counters) == machine_counters(online.counters)
    np.testing.assert_array_equal(ahead.image, online.image)
    assert ahead.cycles == online.cycles
    assert online.counters["stored_ahead"] == 0
    if cfg.get("treelets"):
        # With treelets the online frame stops for the host again and again: ahead, the engine
        # stores the prepared rays itself and stops far less often.
        assert ahead.counters["stored_ahead"] > 0
        assert ahead.counters["launches"] < online.counters["launches"]
        assert sum(v for k, v in ahead.counters.items() if k.startswith("shade_stops_")) < \
            sum(v for k, v in online.counters.items() if k.startswith("shade_stops_"))


@pytest.mark.parametrize("shader", ["tail", "continuation"])
@pytest.mark.parametrize("cfg", [dict(), dict(treelets=True), dict(queue_capacity=64, staging_records=4)],
                         ids=["plain", "treelets", "small-ring"])
def test_ahead_changes_no_counter_under_finite_bandwidth(rt, shader, cfg):
    # The engine books a prepared ray's store at once; a store the host makes is booked first
    # thing in the launch after the stop the engine made for it, at the same point.
    ahead, online = _frames(rt, shader, l2=True, mem_gbs=177.4, mem_channels=6, **cfg)
    assert machine_counters(ahead.counters) == machine_counters(online.counters)
    np.testing.assert_array_equal(ahead.image, online.image)
    assert ahead.counters["stored_ahead"] > 0


def test_ahead_in_batches(rt):
    ahead, online = _frames(rt, "continuation", batch=100, treelets=True)
    assert machine_counters(ahead.counters) == machine_counters(online.counters)
    np.testing.assert_array_equal(ahead.image, online.image)
    assert ahead.counters["stored_ahead"] > 0


def test_several_rays_in_flight_are_shaded_online(rt):
    # Which return emits a sample depends on the order results come back in: nothing to prepare.
    sc = BUILTIN_SCENES["room"](0.02)
    cam = dataclasses.replace(camera_for(sc), width=12, height=8)
    sh = SHADERS["continuation"](sc, cam.rays(), AOParams(spp=4), in_flight=2)
    assert not sh.can_prepare
    frame = run_frame(Engine(build(sc, "bkd"), rt, EngineConfig(treelets=True)), sh)
    assert frame.counters["stored_ahead"] == 0


def test_all_samples_of_a_pixel_equal_the_samples_one_by_one():
    rng = np.random.default_rng(3)
    n = rng.normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n[::7] = [0.0, 0.0, -1.0]  # the basis's sign branch, both ways
    n[::11] = [0.0, 0.0, 1.0]
    o = rng.normal(size=(500, 3))
    pixels = rng.permutation(5000)[:500]
    params = AOParams(spp=5, seed=99)
    every = pixel_sample_rays(o, n, pixels, params, 2.5, chunk=64)
    one_by_one = ao_sample_rays(np.repeat(o, 5, axis=0), np.repeat(n, 5, axis=0), np.repeat(pixels, 5),
                                np.tile(np.arange(5), 500), params, 2.5)
    np.testing.assert_array_equal(every.view(np.uint32), one_by_one.view(np.uint32))


class _WrongHits(TailShader):
    """Prepares its rays from primary hits the engine will not find."""

    def prepare(self, pixels, t, prim):
        return super().prepare(pixels, t * np.float32(1.5), prim)


class _Unprepared(TailShader):
    """Prepares nothing for half its primary hits."""

    def prepare(self, pixels, t, prim):
        parents, first, records = super().prepare(pixels, t, prim)
        return parents[::2], first[::2], records


@pytest.mark.parametrize("shader, message", [
    (_WrongHits, r"ray \d+: the engine's hit \(t=.*\) differs from the functional kernel's"),
    (_Unprepared, r"ray \d+: its result spawns rays that were not prepared"),
])
def test_prepared_rays_that_do_not_fit_the_frame_fail_loudly(rt, shader, message):
    sc = BUILTIN_SCENES["room"](0.02)
    cam = dataclasses.replace(camera_for(sc), width=24, height=16)
    # Treelets: the frame stops for shading early, and so prepares its rays.
    eng = Engine(build(sc, "bkd"), rt, EngineConfig(treelets=True))
    with pytest.raises(RteclError, match=message):
        run_frame(eng, shader(sc, cam.rays(), AOParams(spp=4)), ahead_after=1)


def test_rays_are_prepared_only_for_batches_that_stop_often(rt):
    # A batch is shaded online until it has stopped STOPS_BEFORE_PREPARING times for shading:
    # tail shaders without treelets stop a few dozen times here, continuations with treelets
    # hundreds.
    from rtecl.engine.shading_ahead import STOPS_BEFORE_PREPARING

    sc = BUILTIN_SCENES["room"](0.02)
    cam = dataclasses.replace(camera_for(sc), width=24, height=16)
    img = build(sc, "bkd")
    counts = {}
    for shader, treelets in (("tail", False), ("continuation", True)):
        sh = SHADERS[shader](sc, cam.rays(), AOParams(spp=4))
        counts[shader] = run_frame(Engine(img, rt, EngineConfig(treelets=treelets)), sh).counters
    stops = {k: sum(v for n, v in c.items() if n.startswith("shade_stops_")) for k, c in counts.items()}
    assert stops["tail"] < STOPS_BEFORE_PREPARING and counts["tail"]["stored_ahead"] == 0
    assert counts["continuation"]["stored_ahead"] > 0


@pytest.mark.parametrize("shader", ["tail", "continuation"])
def test_sample_records_are_the_records_of_each_sample(shader):
    # Written chunk by chunk and split between the cores, byte for byte the queue records of
    # each (pixel, sample) made one by one.
    from rtecl.host import shaders as S

    sc = BUILTIN_SCENES["room"](0.02)
    cam = dataclasses.replace(camera_for(sc), width=64, height=64)
    sh = SHADERS[shader](sc, cam.rays(), AOParams(spp=5))
    rng = np.random.default_rng(5)
    pixels = rng.integers(0, 64 * 64, 3 * S.PARALLEL_PIXELS + 7)
    n = rng.normal(size=(len(pixels), 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    o = rng.normal(size=(len(pixels), 3))
    made = S.sample_records(sh, o, n, pixels, chunk=100)
    k, px = np.tile(np.arange(5), len(pixels)), np.repeat(pixels, 5)
    rays = ao_sample_rays(np.repeat(o, 5, axis=0), np.repeat(n, 5, axis=0), px, k, sh.params, sc.diagonal)
    each = S.queue_records(rays, (sh.n_pixels + px * 5 + k).astype(np.uint32), any_hit=True, spawn=sh._ao_spawn(k))
    assert made.tobytes() == each.tobytes()
