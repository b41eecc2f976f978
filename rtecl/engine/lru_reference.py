"""A plain LRU cache model, the reference the engine's caches are tested against.

It knows nothing of timing: a request finds its line or not. The engine's hits plus its merged
requests (the line was there but still in flight) must equal the hits here, and its misses the
misses here, on the same request trace.
"""

from __future__ import annotations

import collections


def replay(addresses, sets: int, ways: int, line: int) -> tuple[int, int]:
    """(hits, misses) of an LRU cache of ``sets`` x ``ways`` lines of ``line`` bytes."""
    cache = [collections.OrderedDict() for _ in range(sets)]
    hits = misses = 0
    for addr in addresses:
        tag = int(addr) // line
        s = cache[tag % sets]
        if tag in s:
            s.move_to_end(tag)
            hits += 1
        else:
            misses += 1
            if len(s) == ways:
                s.popitem(last=False)
            s[tag] = True
    return hits, misses
