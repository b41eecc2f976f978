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


@pytest.fixture(scope="module")
def city():
    # An open scene: paths escape to the sky at every bounce, and some primary rays miss.
    sc, img, cam, _ = frame_inputs(Case("city", scene="city", size=24))
    return sc, img, cam


@pytest.mark.parametrize("shader,in_flight,cfg", [
    ("tail", 1, {}),
    ("continuation", 1, {"l2": True}),
    ("continuation", 3, {"treelets": True}),
])
def test_the_engine_traces_the_functional_paths(rt, city, shader, in_flight, cfg):
    sc, img, cam = city
    params = DiffuseParams(spp=3, depth=3, seed=5)
    functional = render_diffuse(sc, Tracer(img, rt), cam, params)
    run_ = simulate(sc, img, rt, cam, params, EngineConfig(**cfg), shader=shader, in_flight=in_flight)
    assert np.array_equal(run_.image, functional.image)
    c = run_.frame.counters
    # Every ray the functional kernels traced, and no other: primaries and every path's bounces.
    assert c["rays_finished"] == c["rays_submitted"] == functional.primary_rays + functional.ao_rays
    assert run_.record["workload"] == "diffuse" and run_.record["depth"] == 3
    values = np.unique(functional.image)
    assert len(values) > 3  # escapes at several bounces, ambient ends and sky: not a flat picture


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
