"""The diffuse workload (rtecl.host.diffuse, ``--workload diffuse``): the engine under both shader
models traces the paths ``rtecl render`` traces with the functional kernels, bit for bit; the
pixel values follow from how paths end. The reference model's agreement is in the reference
matrix (``diffuse`` cases)."""

from __future__ import annotations

import numpy as np
import pytest

from rtecl.engine import EngineConfig, simulate
from rtecl.errors import InputError
from rtecl.host.diffuse import DiffuseParams, diffuse_image
from rtecl.refmodel.compare import Case, frame_inputs
from rtecl.render import render_diffuse
from rtecl.trace import Tracer
from test_cli import one_line_error, run


@pytest.mark.parametrize("scene,shader,in_flight,cfg", [
    # The city is open and has no emitters: paths escape to the sky, some primary rays miss.
    ("city", "tail", 1, {}),
    ("city", "continuation", 1, {"l2": True}),
    ("city", "continuation", 3, {"treelets": True}),
    # The room is closed and its lamps emit: next-event rays at every vertex.
    ("room", "tail", 1, {"l2": True}),
    ("room", "continuation", 1, {}),
    ("room", "continuation", 2, {"treelets": True}),
])
def test_the_engine_traces_the_functional_paths(rt, scene, shader, in_flight, cfg):
    sc, img, cam, _ = frame_inputs(Case(scene, scene=scene, size=24 if scene == "city" else 20))
    assert (sc.lights is not None) == (scene == "room")
    params = DiffuseParams(spp=3, depth=3, seed=5)
    functional = render_diffuse(sc, Tracer(img, rt), cam, params)
    run_ = simulate(sc, img, rt, cam, params, EngineConfig(**cfg), shader=shader, in_flight=in_flight)
    assert np.array_equal(run_.image, functional.image)
    c = run_.frame.counters
    # Every ray the functional kernels traced, and no other: primaries and every path's bounces.
    assert c["rays_finished"] == c["rays_submitted"] == functional.primary_rays + functional.ao_rays
    assert run_.record["workload"] == "diffuse" and run_.record["depth"] == 3
    assert len(np.unique(functional.image)) > 3  # not a flat picture


def test_next_event_rays_estimate_the_light_an_emitter_sends():
    from rtecl.host.diffuse import SHADOW_SHORT, light_rays
    from rtecl.scene import Scene

    # A floor point at the origin facing +z under a square emitter of side 2a at height h.
    a, h, le = 0.5, 1.0, 3.0
    tris = np.array([[[-a, -a, h], [a, -a, h], [a, a, h]], [[-a, -a, h], [a, a, h], [-a, a, h]],
                     [[-5, -5, 0], [5, -5, 0], [0, 5, 0]]], np.float32)
    sc = Scene("lamp", "test", tris, np.arange(3, dtype=np.int32), 3, 0, emission=np.array([le, le, 0], np.float32))
    p = DiffuseParams(spp=1, albedo=0.6, offset=0.0)
    m = 200_000
    ray = np.zeros((m, 8), np.float32)
    ray[:, 2], ray[:, 6] = 1.0, -1.0  # coming down onto the floor, hitting at t = 1
    shadow, w = light_rays(ray, np.ones(m, np.float32), np.tile([0.0, 0.0, 1.0], (m, 1)), np.arange(m),
                           np.zeros(m, np.int64), 0, p, sc)
    # Reflected radiance: albedo / pi x Le x the integral of cos cos' / r^2 over the emitter, here
    # by a fine midpoint rule.
    g = (np.arange(2000) + 0.5) / 2000 * 2 * a - a
    x, y = np.meshgrid(g, g)
    integral = (h * h / (x * x + y * y + h * h) ** 2).sum() * (2 * a / 2000) ** 2
    assert w.mean() == pytest.approx(0.6 / np.pi * le * integral, rel=0.01)
    # Each ray ends just short of a point on the emitter, inside the square.
    end = shadow[:, 0:3] + shadow[:, 4:7] * (shadow[:, 7] / (1 - SHADOW_SHORT))[:, None]
    assert np.allclose(end[:, 2], h, atol=1e-5) and np.all(np.abs(end[:, :2]) <= a + 1e-5)
    assert np.all(shadow[:, 7] < h * (1 - 0.5 * SHADOW_SHORT) / shadow[:, 6])


def test_pixel_values_follow_from_how_paths_end():
    p = DiffuseParams(spp=4, depth=2, albedo=0.5, sky=2.0, ambient=1.0)
    # Pixel 0: 1 path escaped at bounce 1, 2 at bounce 2, 1 still hitting after the last.
    escapes = np.array([[1, 1, 2], [0, 0, 0]])
    got = diffuse_image(escapes, np.array([True, False]), p)
    assert got[0] == pytest.approx((2.0 * 0.5 + 2 * 2.0 * 0.25 + 1.0 * 0.125) / 4)
    assert got[1] == 2.0  # a primary miss sees the sky


def test_diffuse_parameters_are_checked():
    for bad in (0, 64, 1.5, True):
        with pytest.raises(InputError, match="--depth"):
            DiffuseParams(depth=bad)
    with pytest.raises(InputError, match="albedo"):
        DiffuseParams(albedo=1.5)
    with pytest.raises(InputError, match="--ao-pattern stratified"):
        DiffuseParams(spp=4, pattern="stratified")


def test_cli_diffuse(capsys, tmp_path):
    js = tmp_path / "d.json"
    args = ("--scene", "city:0.02", "--spp", "2", "--width", "16", "--height", "12", "--workload", "diffuse")
    code, out, err = run(capsys, "simulate", *args, "--depth", "3", "--json", str(js))
    assert code == 0, err
    assert "diffuse paths of 3 bounces" in out
    code, out, err = run(capsys, "render", *args, "--out", str(tmp_path / "d.png"))
    assert code == 0, err
    assert "--depth 0" in one_line_error(*run(capsys, "simulate", *args, "--depth", "0")[:3:2])
    assert "--depth 2: a diffuse path's setting" in one_line_error(
        *run(capsys, "simulate", "--scene", "tiny", "--width", "4", "--height", "4", "--depth", "2")[:3:2])
