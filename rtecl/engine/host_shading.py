"""The host's shading beside the engine: each launch's results are shaded on a thread of their
own while the engine runs on, and the rays they spawn reach the engine at points that only the
engine's stops decide.

A result's rays count as coming until the host hands them over (``Engine.shaded``), and the
engine stops wherever they could change what it does, so every machine counter is the same
whenever they are handed over (tests/test_engine.py, tests/test_shading_ahead.py). Handing them
over only where the engine asks for them lets it run on while the host is behind: at the start
of a 512x512 frame the first launches return tens of thousands of primary hits each, whose AO
rays take the host longer to make than the engine takes for the next launch, yet the engine
needs none of them until the primary rays in front of them in the input queue are gone.

When results are handed over depends on the stops alone, never on how fast the host shades, so
the host-side counts (launches, stops) are as deterministic as the machine's.
"""

from __future__ import annotations

import collections
import concurrent.futures
from typing import Callable

import numpy as np

from rtecl import queues as Q
from rtecl.engine import records as R


#: How the host's shader makes its rays (``simulate``): ahead from the functional primary hits
#: where it can (rtecl.engine.shading_ahead), or online as each result comes back; the figures
#: are the same either way.
SHADING = ("ahead", "online")

#: What shading one launch's results gives: (queue records, or the ids of rays the engine
#: stored itself; the cycle each was stored; whether the engine stored them) groups, to hand
#: over in order.
Spawned = list[tuple[np.ndarray, np.ndarray, bool]]


class HostShading:
    """Results shaded in order on one worker thread (``put``), handed over in order on the
    caller's thread, between launches (``hand_over``)."""

    def __init__(self, shade: Callable[[np.ndarray, bool], Spawned],
                 hand_over: Callable[[np.ndarray, tuple[int, int], Spawned], int]):
        """``shade(results, prepared)`` runs on the worker; ``hand_over(results, owed,
        spawned)`` (``owed``: the results' ``SpawnWord.owed``) submits what it gave and returns
        how many rays the host submitted."""
        self._shade, self._hand_over = shade, hand_over
        self._worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="rtecl-host-shading")
        self._jobs: collections.deque = collections.deque()
        #: Stores the results not yet handed over make the host owe (``SpawnWord.owed``).
        self.owed = 0

    def __len__(self) -> int:
        return len(self._jobs)

    def put(self, results: np.ndarray, prepared: bool, owed: tuple[int, int] | None = None) -> None:
        """Shade ``results`` of a launch that had prepared rays or not on the worker, after
        those put before (``owed``: their ``SpawnWord.owed``, if the caller has it)."""
        if len(results):
            owed = Q.SpawnWord.owed(results) if owed is None else owed
            self._jobs.append((results, owed, self._worker.submit(self._shade, results, prepared)))
            self.owed += sum(owed)

    def settle(self, results: np.ndarray, prepared: bool, owed: tuple[int, int], need: str) -> None:
        """Hand over what the next launch ``needed``, with ``results`` of the last one:
        ``"all"``, everything (these shaded on this thread, rather than waited for);
        ``"rays"``, the oldest results until some gave the host rays to submit, these too
        if none did; ``""``, nothing (these go to the worker)."""
        gave = False
        if need == "all":
            self.all()
        elif need == "rays":
            while self._jobs and not gave:
                gave = self._next() > 0
        if need == "all" or (need == "rays" and not gave):
            if len(results):
                self._hand_over(results, owed, self._shade(results, prepared))
        else:
            self.put(results, prepared, owed)

    def _next(self) -> int:
        results, owed, job = self._jobs.popleft()
        self.owed -= sum(owed)
        return self._hand_over(results, owed, job.result())

    def all(self) -> None:
        """Hand over everything put, waiting for its shading."""
        while self._jobs:
            self._next()

    def close(self) -> None:
        """Stop the worker (after a failure: what it had left is dropped)."""
        self._worker.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> HostShading:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def needed(stop: int, cause: int | None) -> str:
    """What a launch that stopped for ``stop`` (and ShadeCause ``cause``) needs handed over
    before the next: ``"all"`` for a decision or a store that the rays still coming could
    change (a scheduler's choice, a store under finite bandwidth), ``"rays"`` for an engine
    with threads and no rays to give them, ``""`` for a launch that ran its cycles or filled
    its result buffer."""
    if stop == R.EngineStop.SHADE and cause in (R.ShadeCause.DECISION, R.ShadeCause.STORE):
        return "all"
    if stop in (R.EngineStop.SHADE, R.EngineStop.IDLE):
        return "rays"
    return ""
