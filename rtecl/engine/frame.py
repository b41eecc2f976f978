"""A frame on the engine: the host's loop of launch, shade, submit, with conservation checks."""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time

import numpy as np
from tqdm import tqdm

from rtecl import queues as Q
from rtecl.engine import counters
from rtecl.engine import records as R
from rtecl.engine.engine import Engine
from rtecl.engine.host_shading import HostShading, Spawned, needed
from rtecl.engine.shading_ahead import ShadingAhead
from rtecl.errors import InputError, InternalError


class ConservationError(InternalError):
    """Rays were lost or duplicated: the frame's statistics would be wrong (a bug, whatever the
    input)."""


#: Counts of the host's side of a frame (frame.run_frame): its launches, its stops for shading
#: by cause, and the prepared rays the engine stored itself (shading ahead). They follow when
#: the host shades; no other count may.
HOST_SIDE_PREFIXES = ("launches", "shade_stops_", "stored_ahead")


def machine_counters(counts: dict) -> dict:
    """``counts`` without the host-side counts: what neither the launch length, the batching
    nor the device may change."""
    return {k: v for k, v in counts.items() if not k.startswith(HOST_SIDE_PREFIXES)}


@dataclasses.dataclass
class FrameResult:
    """What a frame produced: the image, the engine's raw counters, and host-side counts."""

    image: np.ndarray  # flat, one value per pixel
    counters: dict[str, int]  # engine counters plus the host's: rays_submitted, launches
    cycles: int
    host_s: float
    unit_counters: list[dict[str, int]]  # each unit's engine counters
    latency_histogram: np.ndarray  # fills per memory latency bin, all units
    channel_bytes: np.ndarray  # bytes each memory channel moved (where channels are modelled)
    parts: list[dict] = dataclasses.field(default_factory=list)  # a split frame's bands (rtecl.engine.bands)


def most_rays(shader, pixels: int) -> int:
    """The most rays ``pixels`` of the shader's frame can trace: a primary ray and every AO
    sample each."""
    return pixels * (shader.id_count // shader.n_pixels)


#: How a frame on a reused engine starts (``run_frame(caches=...)``).
FRAME_CACHES = ("warm", "cold")


def run_frame(engine: Engine, shader, batch: int | None = None, progress: bool | tqdm = False,
              ahead: bool = True, ahead_after: int | None = None,
              pixels: np.ndarray | None = None, caches: str = "warm") -> FrameResult:
    """Trace a whole frame: primary rays of each batch of pixels, then whatever the shader
    emits, until no queue holds a ray and the engine is idle. ``pixels``: the frame's pixels,
    in the order they are submitted (default: all, in order); ``progress``: show a bar, or
    count the rays done on one the caller shows.

    The shader handles a result at the cycle it left the engine: the rays it emits are stored
    then (or, while the input queue is full, when room frees), and the engine stops wherever a
    decision could depend on them, so their timing does not depend on when the host shades.
    The results shade on a thread of their own while the engine runs on, handed over where the
    engine's stops say (rtecl.engine.host_shading), so no count depends on the host's speed.
    With ``ahead`` (where the shader ``can_prepare``), at a batch's ``ahead_after``-th stop for
    shading (default: rtecl.engine.shading_ahead.stops_before_preparing, by treelets or not) the
    shader makes the batch's rays still to come, from its primary hits as the
    functional kernel finds them (rtecl.engine.shading_ahead), and the engine stores each at its
    parent's result cycle itself: the same stores at the same cycles, without stopping for the
    host. Every id the shader submitted must come back exactly once. The counters are this
    frame's, and its cycles run from its first store to its last result. On a reused engine a
    frame starts with the caches (and the channels' open rows) the last one left (``caches``
    "warm", as frames follow each other on a real machine) or empties them first ("cold": it
    then counts exactly as on a new engine, its time shifted).
    """
    if caches not in FRAME_CACHES:
        raise InputError(f"caches={caches!r}: expected one of {', '.join(FRAME_CACHES)}")
    if caches == "cold":
        engine.reset_memory()
    engine.reset_maxima()
    began = time.perf_counter()
    first_store, last_result = engine.now, engine.now
    # An engine may run several frames: report this one's counts.
    before_rows, before_hist, before_channels = engine.counter_rows(), engine.latency_histogram(), engine.channel_bytes()
    before_launches, before_stops = engine.launches, engine.shade_stops.copy()
    pixels = np.arange(shader.n_pixels) if pixels is None else np.asarray(pixels, np.int64)
    n_pix = len(pixels)
    batch = batch or n_pix
    cycles = engine.launch_cycles
    submitted_at = np.full(shader.id_count, -1, np.int64)
    returned = np.zeros(shader.id_count, np.uint8)
    submitted = stored_ahead = results_seen = 0
    ahead = ShadingAhead(engine, shader, ahead_after) if ahead and getattr(shader, "can_prepare", False) else None

    def submit(records, cycles, by_engine=False):
        """Count rays stored at ``cycles``: QUEUE_RAY records to hand to the engine, or the ids
        of rays it stored itself."""
        nonlocal submitted
        ids = (records if by_engine else records["id"]).astype(np.int64)
        if np.any(submitted_at[ids] >= 0):
            raise ConservationError(f"ray id {int(ids[submitted_at[ids] >= 0][0])} submitted twice")
        submitted_at[ids] = cycles
        submitted += len(records)
        if not by_engine:
            records["cycle"] = cycles
            engine.submit(records)

    def start(after=None):
        """Queue a launch (the last one stopped for ``after``); whether it has the batch's
        prepared rays."""
        if ahead is not None and after == R.EngineStop.SHADE:
            if ahead.prepares_at_next_stop():
                shading.all()  # the shader's state must be settled to prepare from it
            ahead.stopped(submitted_at)
        engine.start(cycles)
        return ahead is not None and ahead.live

    def shade(results, prepared) -> Spawned:
        """On the shading thread: account for the results and make the rays they spawn."""
        nonlocal results_seen, last_result
        if len(results):
            last_result = max(last_result, int(results["cycle"].max()))
        # A duplicate within one batch counts once here: results_seen counts every return.
        returned[results["id"].astype(np.int64)] += 1
        results_seen += len(results)
        if prepared:
            shader.shade(results, ahead=True)
            (ids, at_engine), (rays, at_host) = ahead.spawned(results)
            return [(ids, at_engine, True), (rays, at_host, False)]
        spawned, stored_at = shader.shade(results)
        return [(spawned, stored_at, False)]

    def hand_over(results, owed, spawned: Spawned) -> int:
        """Between launches: submit what shading ``results`` gave; the rays the host submitted."""
        nonlocal stored_ahead
        by_host = 0
        for rays, at, by_engine in spawned:
            if len(rays):
                submit(rays, at, by_engine)
            if by_engine:
                stored_ahead += len(rays)
            else:
                by_host += len(rays)
        engine.shaded(results, owed)
        bar.update(len(results))
        return by_host

    # Progress in rays against the most a frame can have (misses spawn none: it may end early).
    own_bar = not isinstance(progress, tqdm)
    with (tqdm(total=most_rays(shader, n_pix), desc=f"simulate {shader.name}", unit="ray", file=sys.stderr,
               disable=not progress, leave=False) if own_bar else contextlib.nullcontext(progress)) as bar, \
            HostShading(shade, hand_over) as shading:
        for first in range(0, n_pix, batch):
            these = pixels[first:first + batch]
            if ahead is not None:
                ahead.begin(these)
            submit(shader.begin(these), engine.now)
            prepared = start()
            while True:
                # The results shade while the engine runs on; the rays they spawn count as
                # coming until they are handed over, and the engine stops wherever it needs
                # them, so every counter is as if the host had shaded each result at once.
                results, stop = engine.finish()
                need = needed(stop, engine.shade_cause)
                if not need and not prepared and not engine.books_stores:
                    prepared = start(stop)  # it needs nothing from them: it goes first
                    shading.put(results, False)
                    continue
                owed = Q.SpawnWord.owed(results)
                total = shading.owed + sum(owed)
                # With rays prepared, results that leave the host rays to store are handed over
                # at once where the input queue's ring has room for them: until then the engine
                # can store none of the prepared rays itself. Under finite bandwidth, stores the
                # queue has room for would stop the next launch at once.
                if engine.stops_for_stores(total) or (prepared and engine.room_for(total)):
                    need = "all"
                shading.settle(results, prepared, owed, need)
                if stop == R.EngineStop.IDLE and engine.queued == 0 and not len(shading):
                    break
                prepared = start(stop)
    rows = engine.counter_rows()
    maxima = np.array([counters.is_maximum(n) for n in counters.NAMES])
    rows = np.where(maxima, rows, rows - before_rows)
    counts = counters.totals(rows)
    finished = int(np.count_nonzero(returned))
    twice = results_seen - finished
    if finished != submitted or counts["rays_finished"] != submitted or twice:
        missing = np.flatnonzero((submitted_at >= 0) & (returned == 0))
        raise ConservationError(
            f"{submitted} rays submitted, {finished} came back, {counts['rays_finished']} finished in "
            f"the engine ({len(missing)} missing{', first id ' + str(int(missing[0])) if len(missing) else ''}; "
            f"{twice} returned twice)"
        )
    # Host-side counts: they depend on when the host shades, the others do not.
    stops = engine.shade_stops - before_stops
    counts.update(rays_submitted=submitted, launches=engine.launches - before_launches,
                  stored_ahead=stored_ahead, **{f"shade_stops_{c.name.lower()}": stops[c.name.lower()] for c in R.ShadeCause})
    hist = (engine.latency_histogram() - before_hist).sum(axis=0)
    return FrameResult(shader.image(), counts, last_result - first_store, time.perf_counter() - began,
                       [counters.as_dict(r) for r in rows[1:]], hist, engine.channel_bytes() - before_channels)
