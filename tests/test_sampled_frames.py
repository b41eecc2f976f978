"""Sampled frames (rtecl.engine.tiles, ``--sample-tiles``) and exact frames with several seeds
(``--seeds``): which pixels a sample takes, that their rays are the full frame's, what the record
estimates, and the refusals. The reference model's agreement on sampled frames is in the
reference matrix (``sampled-tiles`` cases)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from rtecl.engine import EngineConfig, simulate
from rtecl.engine.tiles import (TILE, SampleParams, intervals, mean_of, sample_pixels, strata, t_quantile,
                                tile_grid)
from rtecl.errors import InputError
from rtecl.refmodel.compare import Case, frame_inputs
from rtecl.trace import Tracer
from test_cli import one_line_error, run


def _tiles_of(pixels, width):
    tx, _ = tile_grid(width, 1)
    y, x = np.divmod(pixels, width)
    return np.unique((y // TILE) * tx + x // TILE)


def test_strata_partition_the_tiles_and_a_replicate_takes_one_of_each():
    w, h = 70, 45  # partial tiles along both edges
    tx, ty = tile_grid(w, h)
    assert (tx, ty) == (9, 6)
    groups = strata(w, h, 0.1)
    assert len(groups) == round(0.1 * tx * ty) == 5
    assert np.array_equal(np.sort(np.concatenate(groups)), np.arange(tx * ty))
    assert max(map(len, groups)) - min(map(len, groups)) <= 1
    picks = []
    for r in range(3):
        px = sample_pixels(w, h, 0.1, seed=7, replicate=r)
        assert np.all(np.diff(px) > 0)  # the full frame's scan order, no pixel twice
        tiles = _tiles_of(px, w)
        assert sorted(next(i for i, g in enumerate(groups) if t in g) for t in tiles) == list(range(len(groups)))
        # Each chosen tile whole, clipped to the frame.
        whole = sum(min(TILE, w - (t % tx) * TILE) * min(TILE, h - (t // tx) * TILE) for t in tiles)
        assert len(px) == whole
        assert np.array_equal(px, sample_pixels(w, h, 0.1, seed=7, replicate=r))
        picks.append(tuple(tiles))
    assert len(set(picks)) > 1  # replicates are different samples
    assert tuple(_tiles_of(sample_pixels(w, h, 0.1, seed=8, replicate=0), w)) != picks[0] or \
        tuple(_tiles_of(sample_pixels(w, h, 0.1, seed=9, replicate=0), w)) != picks[0]


def test_each_tile_of_a_stratum_is_picked_about_equally():
    groups = strata(64, 64, 0.25)  # 16 strata of 4 tiles
    counts = np.zeros(64, int)
    for r in range(400):
        counts[_tiles_of(sample_pixels(64, 64, 0.25, seed=3, replicate=r), 64)] += 1
    assert counts.sum() == 400 * len(groups)
    assert counts.min() >= 60 and counts.max() <= 140  # 100 expected each; 4 standard deviations


def test_a_fraction_outside_the_range_or_a_frame_too_small_is_refused():
    for bad in (0, 1.5, -0.1, math.nan):
        with pytest.raises(InputError, match="--sample-tiles"):
            SampleParams(bad)
    with pytest.raises(InputError, match="--replicates"):
        SampleParams(0.5, 0)
    with pytest.raises(InputError, match=r"--sample-tiles 0.05: a 16x16 frame has 4 tiles of 8x8, fewer than one "
                                         r"stratum's 20"):
        strata(16, 16, 0.05)


def test_intervals_are_student_t_intervals_of_the_mean():
    assert t_quantile(0.95, 1) == 12.706 and t_quantile(0.95, 4) == 2.776 and t_quantile(0.95, 100) == 1.96
    got = intervals([{"a": 1.0, "b": None}, {"a": 2.0, "b": 1.0}, {"a": 3.0, "b": 1.0}], ["a", "b"], SampleParams())
    assert set(got) == {"a"}
    half = 4.303 / math.sqrt(3)
    assert got["a"]["sd"] == pytest.approx(1.0) and got["a"]["interval"] == pytest.approx([2 - half, 2 + half])
    assert mean_of([{"n": 3, "x": 1.0, "s": "tail"}, {"n": 3, "x": 2.0, "s": "tail"}]) == {"n": 3, "x": 1.5, "s": "tail"}


@pytest.fixture(scope="module")
def room():
    sc, img, cam, ao = frame_inputs(Case("room", size=32, spp=2))
    return sc, img, cam, ao


@pytest.mark.parametrize("shader,cfg", [("tail", {}), ("continuation", {"l2": True, "treelets": True})])
def test_a_sampled_frame_traces_the_full_frames_rays_of_its_pixels(rt, room, shader, cfg):
    sc, img, cam, ao = room
    config = EngineConfig(**cfg)
    full = simulate(sc, img, rt, cam, ao, config, shader=shader)
    s = simulate(sc, img, rt, cam, ao, config, shader=shader, sample=SampleParams(0.25, 3))
    hit = Tracer(img, rt).trace(cam.rays()).prim >= 0  # the functional kernel's primary hits
    approx = s.record["approximate"]
    assert approx["method"] == "tiles" and approx["replicates"] == 3 and approx["strata"] == 4
    for r, frame in enumerate(s.replicates):
        px = sample_pixels(cam.width, cam.height, 0.25, ao.seed, r)
        assert approx["sampled_pixels"][r] == len(px)
        # Every ray of the sampled pixels and no other: a primary ray each, spp AO rays per hit.
        assert frame.counters["rays_finished"] == frame.counters["rays_submitted"] == len(px) + ao.spp * hit[px].sum()
        assert np.array_equal(np.asarray(frame.image)[px], np.asarray(full.image).ravel()[px])
    covered = np.zeros(cam.width * cam.height, bool)
    for r in range(3):
        covered[sample_pixels(cam.width, cam.height, 0.25, ao.seed, r)] = True
    assert np.array_equal(s.image.ravel()[covered], full.image.ravel()[covered])
    assert np.all(s.image.ravel()[~covered] == ao.background)
    if hit.all():  # every pixel's rays are 1 + spp: each replicate's estimate is the full frame's count
        assert s.record["rays"] == full.record["rays"]
    fig = approx["figures"]["node_bytes_per_ray"]
    assert fig["interval"][0] <= s.record["node_bytes_per_ray"] <= fig["interval"][1]
    assert s.record["node_bytes_per_ray"] == pytest.approx(np.mean(fig["values"]))


def test_a_scaled_queue_holds_the_sampled_share_of_the_configured_one(rt, room):
    sc, img, cam, ao = room
    s = simulate(sc, img, rt, cam, ao, EngineConfig(queue_capacity=400), sample=SampleParams(0.5, 2, "scaled"))
    approx = s.record["approximate"]
    assert approx["queue_capacity"] == [round(400 * p / (cam.width * cam.height)) for p in approx["sampled_pixels"]]
    assert s.record["config"]["queue_capacity"] == 400


def test_seeds_report_the_mean_of_exact_frames_with_each_seed(rt, room):
    sc, img, cam, ao = room
    many = simulate(sc, img, rt, cam, ao, EngineConfig(), seeds=3)
    alone = [simulate(sc, img, rt, cam, dataclasses.replace(ao, seed=k), EngineConfig()).record for k in range(3)]
    spread = many.record["seeds"]
    assert spread["seeds"] == [0, 1, 2] and many.record["approximate"] is None
    for k in ("cycles", "l1_hit_nodes", "node_bytes_per_ray", "latency_cycles"):
        values = [a[k] for a in alone]
        assert spread["figures"][k]["values"] == pytest.approx(values, rel=0, abs=0)
        assert many.record[k] == pytest.approx(np.mean(values))
        assert spread["figures"][k]["sd"] == pytest.approx(np.std(values, ddof=1))
    assert np.array_equal(many.image, simulate(sc, img, rt, cam, ao, EngineConfig()).image)


def test_cli_sampled_record_and_refusals(capsys, tmp_path):
    js = tmp_path / "s.json"
    code, out, err = run(capsys, "simulate", "--scene", "room:0.02", "--spp", "2", "--width", "32", "--height", "32",
                         "--sample-tiles", "0.25", "--replicates", "2", "--json", str(js))
    assert code == 0, err
    assert "APPROXIMATE: 2 replicates of 4 of the frame's 16 tiles" in out and " ± " in out
    rec = json.loads(js.read_text())
    assert rec["approximate"]["method"] == "tiles" and rec["approximate"]["fraction"] == 0.25
    small = ("simulate", "--scene", "tiny", "--spp", "1", "--width", "16", "--height", "16")
    for args, needle in (
            (("--sample-tiles", "0"), "--sample-tiles"), (("--sample-tiles", "1.5"), "--sample-tiles"),
            (("--sample-tiles", "0.05"), "fewer than one stratum's 20"),
            (("--seeds", "0"), "--seeds"),
            (("--sample-tiles", "0.5", "--parts", "2"), "two approximations at once"),
            (("--sample-tiles", "0.5", "--seeds", "2"), "--seeds 2: exact frames"),
            (("--seeds", "2", "--parts", "2"), "not with --parts")):
        line = one_line_error(*run(capsys, *small, *args)[:3:2])
        assert needle in line, line


def _seeded(values: dict) -> dict:
    """A record that is the mean of seeds with ``values`` per figure (as rtecl.engine.replicates)."""
    k = len(next(iter(values.values())))
    return {**{n: float(np.mean(v)) for n, v in values.items()},
            "seeds": {"seeds": list(range(k)), "figures": {n: {"values": v, "sd": float(np.std(v, ddof=1))}
                                                           for n, v in values.items()}}}


def test_a_verdict_exceeds_the_spread_only_when_every_seed_gives_it():
    from rtecl.study.claims import Verdict
    from rtecl.study.spread import ratio_spread, verdict_agreement

    def check(by):
        return [Verdict("a is faster", by["a"]["x"] > by["b"]["x"], ""),
                Verdict("a is much faster", by["a"]["x"] > 1.5 * by["b"]["x"], "")]

    by = {"a": _seeded({"x": [2.0, 2.2, 1.4]}), "b": _seeded({"x": [1.0, 1.0, 1.0]})}
    agree = verdict_agreement(check, by)
    assert agree == ["exceeds the spread: the same in all 3 seeds", "within the spread: the same in 2 of 3 seeds"]
    assert verdict_agreement(check, {"a": {"x": 2.0}, "b": {"x": 1.0}}) is None
    # 2.0, 2.2, 1.4 over 1: mean 1.87, sd 0.42, more than twice the sd from 1.
    assert ratio_spread(by["a"], by["b"], "x") == " ±0.42"
    near = _seeded({"x": [1.1, 0.9, 1.3]})
    assert ratio_spread(near, by["b"], "x").endswith(" ~")


def test_one_seed_keeps_a_runs_key_and_several_change_it():
    from rtecl.study.campaign import run_inputs, run_key
    from rtecl.study.runs import Run

    run = Run("room", "bkd", "tail")
    sc, img, cam, ao = frame_inputs(Case("room", size=8))
    args = (run, "hash", cam, ao, run.build_params, EngineConfig().as_dict())
    assert run_inputs(*args) == run_inputs(*args, 1) and "seeds" not in run_inputs(*args)
    assert run_key(run_inputs(*args, 3)) != run_key(run_inputs(*args))
