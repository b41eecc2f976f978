"""Several frames of one configuration as one record, each on a fresh engine, as many at once as
the host has cores: a sampled frame's replicates (``rtecl simulate --sample-tiles F``; which
tiles, and how their figures estimate the full frame's: rtecl.engine.tiles), or exact frames
with several seeds (``--seeds K``). Each figure is the frames' mean, with their spread and an
interval of the mean."""

from __future__ import annotations

import concurrent.futures
import sys
import time

import numpy as np
from tqdm import tqdm

from rtecl.engine.frame import most_rays, run_frame
from rtecl.engine.report import FIGURES
from rtecl.engine.tiles import (TILE, SampleParams, estimated, intervals, mean_of, queue_capacity, sample_pixels,
                                strata, tile_grid, unbounded)

#: Figures that time the host, not the machine (a sampled run reports its own), and the seed.
HOST_TIMING = ("host_s", "sim_rays_per_host_s", "sim_cycles_per_host_s", "seed")


def _replicates_opencl(image, rt, plans, make_shader, batch, progress, ahead):
    from rtecl.engine.bands import host_threads
    from rtecl.engine.engine import Engine

    first, first_shader = Engine(image, rt.with_own_queue(), plans[0][2]), make_shader(plans[0][3])

    def one(k, bar):
        pixels, _, cfg, ao = plans[k]
        # Replicates share the first's treelets (only the queue's capacity may differ).
        engine = first if k == 0 else Engine(first.image, rt.with_own_queue(), cfg, treelets=first.treelets)
        shader = first_shader if k == 0 else make_shader(ao)
        return run_frame(engine, shader, batch, bar, ahead, pixels=pixels), engine.counted_sizes(), shader

    total = sum(most_rays(first_shader, len(p)) for p, _, _, _ in plans)
    with tqdm(total=total, desc=f"simulate {first_shader.name}, {len(plans)} frames", unit="ray",
              file=sys.stderr, disable=not progress, leave=False) as bar, \
            concurrent.futures.ThreadPoolExecutor(host_threads(rt, len(plans)), thread_name_prefix="rtecl-sample") as pool:
        runs = [pool.submit(one, k, bar if progress else False) for k in range(len(plans))]
        try:
            out = [r.result() for r in runs]
        except BaseException:
            for r in runs:
                r.cancel()
            raise
    return out, first.treelets, rt.name, rt.provenance()


def _replicates_reference(image, plans, make_shader):
    from rtecl.refmodel.engine import ReferenceEngine

    out, treelets = [], None
    for pixels, _, cfg, ao in plans:
        shader, engine = make_shader(ao), ReferenceEngine(image, cfg)
        with np.errstate(all="ignore"):  # as the kernel's IEEE arithmetic: infinities are expected
            out.append((engine.run(shader, pixels), engine.sizes, shader))
        treelets = engine.treelets
    return out, treelets, "reference", {"model": "reference (rtecl.refmodel, plain Python)"}


def sampled_plans(camera, ao, config, sample: SampleParams) -> list[tuple]:
    """Per replicate of a sampled frame: its pixels, their share of the frame, its engine
    configuration and its AO parameters (the frame's: each pixel keeps its rays)."""
    n = camera.width * camera.height
    plans = []
    for r in range(sample.replicates):
        pixels = sample_pixels(camera.width, camera.height, sample.fraction, ao.seed, r)
        share = len(pixels) / n
        plans.append((pixels, share, config.replace(queue_capacity=queue_capacity(config.queue_capacity, share, sample)),
                      ao))
    return plans


def seed_plans(camera, ao, config, seeds: int) -> list[tuple]:
    """Per frame of ``--seeds K``: the whole frame with seed ``ao.seed + k`` (mod 2^64)."""
    import dataclasses

    pixels = np.arange(camera.width * camera.height)
    return [(pixels, 1.0, config, dataclasses.replace(ao, seed=(ao.seed + k) % (1 << 64))) for k in range(seeds)]


def run_replicates(scene, image, rt, camera, ao, config, shader_name, make_shader, plans, batch, progress,
                   shading, model, make_record, sample: SampleParams | None = None):
    """Simulate the frames ``plans`` (``sampled_plans`` or ``seed_plans``) of the shaders
    ``make_shader(ao)`` makes, on the OpenCL engine or the reference model (``model``), and
    merge their records (``make_record``: rtecl.engine.simulation's) into one: each figure the
    frames' mean; with ``sample`` under ``approximate`` the method, the replicates and each
    figure's interval, else under ``seeds`` the seeds and the same. Returns the record, the
    image (H, W) and the frames."""
    began = time.perf_counter()
    width, height = camera.width, camera.height
    n = width * height
    if model == "reference":
        runs, treelets, device, provenance = _replicates_reference(image, plans, make_shader)
    else:
        runs, treelets, device, provenance = _replicates_opencl(image, rt, plans, make_shader, batch, progress,
                                                               shading == "ahead")
    host_s = time.perf_counter() - began
    records = []
    for (frame, sizes, _), (_, share, cfg, p_ao) in zip(runs, plans):
        guess = estimated(frame, share)
        records.append(make_record(scene, image, camera, p_ao, cfg, shader_name, guess, sizes, device, provenance,
                                   treelets))
        records[-1]["counters"] = guess.counters
    rec = mean_of(records)
    rec["counters"] = {k: int(round(v)) for k, v in rec["counters"].items()}
    shader = runs[0][2]
    frames = [f for f, _, _ in runs]
    simulated_rays = sum(f.counters["rays_finished"] for f in frames)
    rec.update(host_s=host_s, sim_rays_per_host_s=simulated_rays / host_s,
               sim_cycles_per_host_s=sum(f.cycles for f in frames) / host_s,
               in_flight=shader.in_flight if shader_name == "continuation" else None,
               shading="ahead" if model == "opencl" and shading == "ahead" and shader.can_prepare else "online",
               batch=batch if model == "opencl" else None, config=config.as_dict(), seed=ao.seed)
    # Every figure the frames give numbers for (the report's and the record's others).
    keys = [k for k in dict.fromkeys([*FIGURES, *records[0]]) if k not in HOST_TIMING]
    spread = intervals(records, keys, sample or SampleParams())
    if sample is None:
        rec["approximate"] = None
        rec["seeds"] = {"seeds": [p[3].seed for p in plans], "confidence": SampleParams().confidence,
                        "figures": spread}
        return rec, np.asarray(frames[0].image).reshape(height, width), frames
    validated, loose = unbounded(sample.fraction, config.treelets)
    tx, ty = tile_grid(width, height)
    rec["approximate"] = {
        "method": "tiles", "fraction": sample.fraction, "replicates": sample.replicates, "tile": TILE,
        "tiles": tx * ty, "strata": len(strata(width, height, sample.fraction)), "queue": sample.queue,
        "confidence": sample.confidence,
        "sampled_pixels": [len(p) for p, _, _, _ in plans],
        "queue_capacity": [cfg.queue_capacity for _, _, cfg, _ in plans],
        "simulated_rays": simulated_rays,
        "figures": spread,
        # What benchmarks/sampling.py found: the validated fraction that vouches for this one
        # and the figures whose error it did not find bounded there (None: none validated).
        "validated_at": validated, "unbounded": loose,
    }
    # The image of every sampled pixel (each keeps its full-frame rays); the rest background.
    image_flat = np.full(n, ao.background, np.float32)
    for (frame, _, _), (pixels, _, _, _) in zip(runs, plans):
        image_flat[pixels] = np.asarray(frame.image)[pixels]
    return rec, image_flat.reshape(height, width), frames
