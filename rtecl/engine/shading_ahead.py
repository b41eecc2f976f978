"""Shading ahead: functional-first simulation of the shader's stores.

A shader that ``can_prepare`` stores, for each result, rays that depend on the result only
through its ray's primary hit. The functional kernel finds those hits before the engine does
(the engine's hits equal its hits exactly), so the shader can make every ray of a batch before
their parents' results come back, and the engine itself stores each prepared ray at its
parent's result cycle (kernels/engine_io.h store_prepared): the same stores at the same cycles
as a shader that sees each result, without stopping the engine for the host. Until a batch's rays are made, and for
any result the engine could not store for (an earlier store still the host's), the frame runs
as without: every counter is the same either way (tests/test_shading_ahead.py). This is the
functional-first split of execution-driven simulators: a functional model runs ahead and the
timing model consumes what it found.
"""

from __future__ import annotations

import numpy as np

from rtecl import queues as Q
from rtecl.engine import records as R
from rtecl.engine.engine import Engine
from rtecl.errors import RteclError
from rtecl.trace import Tracer


#: Stops for shading of a batch after which its rays are prepared. Each stop is a round trip to
#: the host, and preparing costs what shading the rays left would (Conference 512x512x16: 0.2 s
#: at the 256th stop with treelets, 0.7 s at the 16th, where more pixels are left). Without
#: treelets a batch stops only now and then (continuations there: 82 stops in 87 launches, cheap
#: ones; preparing at the 16th stop made that frame 15% slower): 256. With treelets the scheduler
#: empties the root treelet's queue and nearly every launch stops until the host has shaded its
#: primary hits (3-4.5 ms a stop): 16 (the tail frame took 7.6-7.8 s against 8.2-9.1 s at the
#: 256th stop; continuations the same either way).
STOPS_BEFORE_PREPARING = 256
STOPS_BEFORE_PREPARING_TREELETS = 16


def stops_before_preparing(engine: Engine) -> int:
    """The stops for shading after which a batch on ``engine`` is prepared, by default."""
    return STOPS_BEFORE_PREPARING_TREELETS if engine.config.treelets else STOPS_BEFORE_PREPARING


class ShadingAhead:
    """The rays a shader prepares for a batch of pixels, made once the batch has stopped
    ``after_stops`` times for shading (before, the engine rarely waits for the host, and most
    frames without treelets never stop until their last rays: preparing would only cost), and
    handed to the engine then, between launches."""

    def __init__(self, engine: Engine, shader, after_stops: int | None = None):
        self.engine, self.shader = engine, shader
        self.after_stops = max(1, stops_before_preparing(engine) if after_stops is None else after_stops)
        self.tracer = None  # made when first needed: most frames need none
        self.records = np.zeros(0, Q.QUEUE_RAY)
        self.ids = np.zeros(0, np.uint32)  # the records' ids
        self.pixels = np.zeros(0, np.int64)
        self.stops = 0
        #: Whether launches started now find the batch's rays in the engine.
        self.live = False

    def begin(self, pixels: np.ndarray) -> None:
        """A new batch of pixels (the last one is done)."""
        self.pixels, self.live, self.stops = pixels, False, 0

    def prepares_at_next_stop(self) -> bool:
        """Whether ``stopped`` will prepare the batch's rays when next called."""
        return not self.live and self.stops + 1 >= self.after_stops

    def stopped(self, submitted_at: np.ndarray) -> None:
        """The last launch stopped for shading (the engine is idle): at the batch's
        ``after_stops``-th stop, find its primary hits, make its rays and give them to the
        engine, but for the parents whose rays the shader has stored already
        (``submitted_at`` of their first ray >= 0)."""
        self.stops += 1
        if self.live or self.stops < self.after_stops:
            return
        self.tracer = self.tracer or Tracer(self.engine.image, self.engine.rt)
        hits = self.tracer.trace(self.shader.primary[self.pixels])
        parents, first, self.records = self.shader.prepare(self.pixels, hits.t, hits.prim)
        self.ids = np.ascontiguousarray(self.records["id"])
        keep = submitted_at[self.ids[first].astype(np.int64)] < 0
        self.engine.prepare(self.shader.id_count, parents[keep], first[keep], self.records)
        self.live = True

    def spawned(self, results: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """The prepared rays of ``results`` from launches that had them, in the order of their
        results: (the ids of those the engine stored itself, the cycle each was stored), and
        (the records of those the host is to store, their cycles). Only the host's are copied:
        the engine stores most, and their records would only be counted."""
        ids = results["id"].astype(np.int64)
        first = self.engine.spawn_first[ids]
        n = Q.SpawnWord.spawned(results)
        missing = (first == R.LIST_END) & (n > 0)
        if np.any(missing):
            raise RteclError(f"ray {int(ids[missing][0])}: its result spawns rays that were not prepared")
        total = int(n.sum())
        idx = np.repeat(first.astype(np.int64), n) + np.arange(total) - np.repeat(np.cumsum(n) - n, n)
        by_engine = np.repeat((results["spawn"] & Q.SpawnWord.STORED) != 0, n)
        at = np.repeat(results["cycle"].astype(np.int64), n)
        return (self.ids[idx[by_engine]], at[by_engine]), (self.records[idx[~by_engine]], at[~by_engine])
