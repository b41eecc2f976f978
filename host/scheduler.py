"""Treelet schedulers: which treelet queue the engine's IO unit loads rays from (SPEC §3).

This is the reference. The engine runs the same rule inside its kernel (``kernels/engine.cl``,
``load_treelet``), because a host round trip per decision would cost a kernel launch each, and
tests check every decision the kernel made against ``choose`` here on the queue sizes it saw.
A new scheduler is a class here with its rule mirrored in the kernel under its ``kernel_id``;
``EngineConfig.scheduler`` picks one by name.
"""

from __future__ import annotations

import numpy as np


class LazyScheduler:
    """Take the largest queue and run it until it is empty (rays that arrive for it meanwhile
    are processed in the same run), then the now-largest; ties go to the lowest treelet."""

    name = "lazy"
    kernel_id = 0

    def choose(self, sizes: np.ndarray, active: int) -> int:
        """The queue to load from, given every queue's size and the active one (-1: none);
        -1 if all are empty."""
        if active >= 0 and sizes[active] > 0:
            return active
        if not np.any(sizes):
            return -1
        return int(np.argmax(sizes))  # the first maximum: the lowest treelet


SCHEDULERS = {"lazy": LazyScheduler}
