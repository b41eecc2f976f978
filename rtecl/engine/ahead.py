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

from rtecl.engine import records as R
from rtecl.engine.machine import Engine
from rtecl.errors import RteclError
from rtecl.trace import Tracer


#: Stops for shading of a batch after which its rays are prepared: each stop is a round trip
#: to the host (1.4-3 ms of host time on Conference 512x512x16 with treelets), preparing its
#: rays 0.2 s at the 256th stop and 0.7 s at the 16th (more pixels are left; 16 and 64 made
#: that frame 15-25% slower), so a batch that stops only now and then is shaded online.
STOPS_BEFORE_PREPARING = 256


class ShadingAhead:
    """The rays a shader prepares for a batch of pixels, made once the batch has stopped
    ``after_stops`` times for shading (before, the engine rarely waits for the host, and most
    frames without treelets never stop until their last rays: preparing would only cost), and
    handed to the engine then, between launches."""

    def __init__(self, engine: Engine, shader, after_stops: int = STOPS_BEFORE_PREPARING):
        self.engine, self.shader, self.after_stops = engine, shader, max(1, after_stops)
        self.tracer = None  # made when first needed: most frames need none
        self.records = np.zeros(0, R.QUEUE_RAY)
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
        keep = submitted_at[self.records["id"][first].astype(np.int64)] < 0
        self.engine.prepare(self.shader.id_count, parents[keep], first[keep], self.records)
        self.live = True

    def spawned(self, results: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The prepared rays of ``results`` from launches that had them, in the order of their
        results: (records, the cycle each was stored, whether the engine stored it)."""
        ids = results["id"].astype(np.int64)
        first = self.engine.spawn_first[ids]
        n = R.SpawnWord.spawned(results)
        missing = (first == R.LIST_END) & (n > 0)
        if np.any(missing):
            raise RteclError(f"ray {int(ids[missing][0])}: its result spawns rays that were not prepared")
        total = int(n.sum())
        idx = np.repeat(first.astype(np.int64), n) + np.arange(total) - np.repeat(np.cumsum(n) - n, n)
        by_engine = np.repeat((results["spawn"] & R.SpawnWord.STORED) != 0, n)
        return self.records[idx], np.repeat(results["cycle"].astype(np.int64), n), by_engine
