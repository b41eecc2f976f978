"""One frame on several host cores, approximately: ``simulate(parts=K)``, ``rtecl simulate --parts K``.

The exact model is one engine, and its kernel runs on one host core. With ``parts`` > 1 the
frame's pixels are cut into that many bands (runs of consecutive pixels, so rows, of about the
same estimated work: ``pixel_costs``), each band is simulated by an engine of its own (every
part of the configured machine: its caches, queues, threads and clock), as many at once as the
host has cores, each on a host thread and an OpenCL queue of its own, and their results merge
as if one engine had simulated the bands one after another, each from cold caches and empty
queues: counters add (the ``max_`` ones take the largest), cycles add, and so do the memory
latency histograms and the channels' bytes.

Exact, bit for bit: the image and the rays. Without treelets also the packets the rays form
in the input queue, and so the node fetches, triangle tests and cache requests; with treelets
packets form in the treelet queues from the rays that meet there, so these too are
approximate. Approximate: whatever depends on which rays meet in the engine at once. Each band
starts with cold caches (more misses, more memory traffic), ends with a drain (more cycles),
and has only its own rays in its queues (a ray waits behind fewer others: a shorter latency).
So a split pays only on large frames: ``benchmarks/simulate.py --speed`` measures each
figure's difference from the exact run beside the time it saves. Which band a pixel falls in
depends only on the frame and ``parts``, never on the host, so a split run is as
deterministic as the exact one.
"""

from __future__ import annotations

import concurrent.futures
import sys
import time

import numpy as np
from tqdm import tqdm

from rtecl.engine import counters
from rtecl.engine.config import EngineConfig
from rtecl.engine.engine import Engine
from rtecl.engine.frame import ConservationError, FrameResult, most_rays, run_frame
from rtecl.engine.limits import check_parts, host_cores
from rtecl.host.ao import ao_sample_rays, surface_frames
from rtecl.trace import Tracer


#: ``pixel_costs`` traces one pixel in this many: band cuts need only the costs' running sum.
COST_STRIDE = 4


def pixel_costs(tracer: Tracer, shader, stride: int = COST_STRIDE) -> np.ndarray:
    """An estimate of each pixel's work on the engine: the functional kernel's node fetches and
    triangle tests for its primary ray and, where that hits, ``spp`` times those of its first
    AO sample, traced for every ``stride``-th pixel and taken for the pixels up to the next.
    Only the bands' sizes depend on it."""
    n, params = shader.n_pixels, shader.params
    pixels = np.arange(0, n, stride)
    rays = shader.primary[pixels]
    primary = tracer.trace(rays)
    cost = (primary.nodes + primary.tris).astype(np.float64)
    hit = np.flatnonzero(primary.prim >= 0)
    if len(hit):
        origin, normal = surface_frames(shader.scene, rays, primary.t, primary.prim, hit, params)
        first = tracer.trace(ao_sample_rays(origin, normal, pixels[hit], np.zeros(len(hit), np.int64), params,
                                            shader.scene.diagonal), any_hit=True)
        cost[hit] += params.spp * (first.nodes + first.tris)
    return np.repeat(cost, stride)[:n]


def cut_bands(costs: np.ndarray, parts: int, align: int = EngineConfig.PACKET) -> list[np.ndarray]:
    """``parts`` runs of consecutive pixels, none empty, whose summed ``costs`` are as near
    equal as cuts at multiples of ``align`` allow. Cuts fall between the packets the whole
    frame's rays form (the IO unit loads a thread with 4 consecutive queue records): a band
    that began within one would shift every packet after it, and mix two pixels' AO samples in
    a thread, which costs the engine a few per cent more cycles."""
    n = len(costs)
    most = check_parts(n, parts, align)
    total = np.cumsum(np.maximum(costs, 1.0))  # every pixel's ray is loaded and written back
    cuts = np.searchsorted(total, total[-1] * np.arange(1, parts) / parts, side="right")
    edges = [0]
    for k, cut in enumerate(cuts, 1):  # each band a packet at least, and room left for the rest
        edges.append(min(max(int(round(cut / align)) * align, edges[-1] + align), (most - (parts - k)) * align))
    edges.append(n)
    return [np.arange(edges[k], edges[k + 1]) for k in range(parts)]


def host_threads(rt, parts: int) -> int:
    """Bands simulated at once: one per host core, and no more than the device runs kernels
    side by side (its compute units)."""
    return max(1, min(parts, host_cores(), rt.device.max_compute_units))


def merge(frames: list[FrameResult], bands: list[np.ndarray], host_s: float) -> FrameResult:
    """One frame from the bands' frames, as if one engine had run them one after another."""
    image = np.empty_like(frames[0].image)
    for f, band in zip(frames, bands):
        image[band] = f.image[band]
    units = [counters.combine([f.unit_counters[u] for f in frames]) for u in range(len(frames[0].unit_counters))]
    parts = [{"first_pixel": int(b[0]), "pixels": len(b), "rays": f.counters["rays_finished"],
              "cycles": f.cycles, "host_s": f.host_s} for f, b in zip(frames, bands)]
    return FrameResult(image, counters.combine([f.counters for f in frames]), sum(f.cycles for f in frames), host_s, units,
                       sum(f.latency_histogram for f in frames), sum(f.channel_bytes for f in frames), parts)


def run_split_frame(image, rt, config, make_shader, parts: int, batch: int | None = None,
                    progress: bool = False, ahead: bool = True,
                    threads: int | None = None) -> tuple[FrameResult, Engine, object]:
    """The frame of the shaders ``make_shader()`` makes, cut into ``parts`` bands each simulated
    by an engine of its own (this module's docstring says what that changes): the merged frame,
    and the first band's engine and shader (every band's have the same treelets, record sizes
    and settings). ``threads``: bands simulated at once (default ``host_threads``); no figure
    depends on it."""
    began = time.perf_counter()
    shader, first = make_shader(), Engine(image, rt.with_own_queue(), config)
    bands = cut_bands(pixel_costs(Tracer(first.image, rt), shader), parts)
    n = shader.n_pixels

    def band(k, bar):
        # Engines and shaders made as bands begin: only as many live at once as run at once.
        if k == 0:
            return run_frame(first, shader, batch, bar, ahead, pixels=bands[0])
        engine = Engine(first.image, rt.with_own_queue(), config, treelets=first.treelets)
        return run_frame(engine, make_shader(), batch, bar, ahead, pixels=bands[k])

    with tqdm(total=most_rays(shader, n), desc=f"simulate {shader.name} in {parts} parts", unit="ray",
              file=sys.stderr, disable=not progress, leave=False) as bar, \
            concurrent.futures.ThreadPoolExecutor(threads or host_threads(rt, parts),
                                                  thread_name_prefix="rtecl-part") as pool:
        runs = [pool.submit(band, k, bar if progress else False) for k in range(parts)]
        try:
            frames = [r.result() for r in runs]
        except BaseException:
            for r in runs:  # bands not yet begun never begin; those running finish first
                r.cancel()
            raise
    merged = merge(frames, bands, time.perf_counter() - began)
    c = merged.counters
    if sum(len(b) for b in bands) != n or c["rays_finished"] != c["rays_submitted"]:
        raise ConservationError(f"{parts} parts: {sum(len(b) for b in bands):,} of {n:,} pixels in bands, "
                                f"{c['rays_submitted']:,} rays submitted, {c['rays_finished']:,} finished")
    return merged, first, shader
