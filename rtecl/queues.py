"""The records that cross between the shader cores and the engine (SPEC §4): rays the shader
stores into the input queue, results the IO unit writes to the output queue, and the spawn word
that says what a result makes the shader store. The host's shaders fill and read them; the
engine's kernel mirrors them in ``kernels/engine_layouts.h`` (``rtecl.engine.records`` lists
every engine record, these included). They live here, outside both, so that the shaders and the
engine depend on them and the engine on the shaders, one way only."""

from __future__ import annotations

import numpy as np

from rtecl.layouts import HIT, RAY, U4, U8, record_dtype

#: A ray in the input queue (56 B; counted 40 B: the ray, the shader's id for it, flags with
#: bit 0 an occlusion ray, done at its first hit). ``spawn``: a SpawnWord, how many rays the
#: shader stores when this ray's result comes back (the event loop stops for shading only where
#: those could change what happens); ``cycle``: when the shader submitted it (its parent's
#: result cycle).
QUEUE_RAY = record_dtype([("ray", RAY), ("id", U4), ("flags", U4), ("spawn", U4), ("pad", U4),
                          ("cycle", U8)], 56)
QUEUE_RAY_ANY_HIT = 1

#: A finished ray as the IO unit writes it to the output queue (32 B; counted 20 B: its hit and
#: id). ``cycle``: when it left the engine (the shader runs then, to within one launch).
RESULT = record_dtype([("hit", HIT), ("id", U4), ("spawn", U4), ("cycle", U8)], 32)


class SpawnWord:
    """How many rays a ray's result makes the shader store, packed in one word: bits 0..14 if
    the ray hit something, bits 15..29 if it missed, bit 30 set where these are only bounds
    (the shader decides on the order results come back in). In a RESULT, bit 31 set says the
    engine itself stored the rays, which the host had prepared (Engine.prepare)."""

    BITS = 15
    MAX = (1 << BITS) - 1
    BOUND = 1 << 30
    STORED = 1 << 31

    @classmethod
    def make(cls, on_hit, on_miss, bound: bool = False):
        """Pack counts (scalars or arrays); refuses counts that do not fit 15 bits."""
        on_hit, on_miss = np.asarray(on_hit, np.int64), np.asarray(on_miss, np.int64)
        if min(on_hit.min(initial=0), on_miss.min(initial=0)) < 0 or max(on_hit.max(initial=0), on_miss.max(initial=0)) > cls.MAX:
            raise ValueError(f"spawn counts must be 0 to {cls.MAX}")
        return (on_hit | on_miss << cls.BITS | (cls.BOUND if bound else 0)).astype(np.uint32)

    @classmethod
    def counts(cls, word):
        """(on hit, on miss, is a bound) of packed words."""
        word = np.asarray(word, np.uint32)
        return word & cls.MAX, (word >> cls.BITS) & cls.MAX, (word & cls.BOUND) != 0

    @classmethod
    def owed(cls, results) -> tuple[int, int]:
        """What RESULT records make the shader store, as the engine counted it when it wrote
        them (kernels/engine_io.h write_result): (exact rays, at most this many more)."""
        n = cls.spawned(results)
        word = np.ascontiguousarray(results["spawn"])
        owed = (word & cls.STORED) == 0
        bound = (word & cls.BOUND) != 0
        return (int(n.sum(where=owed & ~bound, dtype=np.int64)),
                int(n.sum(where=owed & bound, dtype=np.int64)))

    @classmethod
    def spawned(cls, results) -> np.ndarray:
        """Rays (int64, per RESULT record) its spawn word says the shader stores for it, or at
        most stores where the word is a bound."""
        on_hit, on_miss, _ = cls.counts(results["spawn"])
        return np.where(results["hit"]["prim"] >= 0, on_hit, on_miss).astype(np.int64)
