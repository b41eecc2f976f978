"""A tree's lower levels grown in forked processes: once a level's nodes can be cut into as many
contiguous parts of about equal triangle counts as there are processes, each part's subtrees
grow in a process of its own (nodes of a level split independently), and the parts' levels are
merged back in node order, so that the tree is the same for any number of processes."""

from __future__ import annotations

import contextlib
import functools
import os

import numpy as np

from rtecl.accel import forked
from rtecl.errors import InputError

#: Environment variable: how many processes a large build splits its lower levels over.
PROCESSES_ENV = "RTECL_BUILD_PROCESSES"
#: Builds of fewer triangles stay in one process: a fork would cost more than it saves.
FORK_MIN_TRIANGLES = 1 << 15
#: A level is cut into parts once the largest part holds at most (1 + this) times its fair share
#: of the level's triangles still to split (a part's work is about proportional to them).
_IMBALANCE = 1 / 8


def build_processes() -> int:
    """Processes per build: ``$RTECL_BUILD_PROCESSES``, else 2 where this process may run on
    two or more CPUs, else 1 (``build_tree`` stays in one where the platform cannot fork)."""
    env = os.environ.get(PROCESSES_ENV)
    if env:
        try:
            value = int(env)
        except ValueError:
            value = 0
        if value < 1:
            raise InputError(f"{PROCESSES_ENV}={env!r}: expected a whole number of processes, 1 or more")
        return value
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return 2 if cpus >= 2 else 1


def grow(split_level, prims, model, bins, front, order, on_level=None, processes: int = 1) -> list[list[dict]]:
    """The finished levels of ``front``'s subtrees (``split_level``, rtecl.accel.sah's), down to their leaves, each
    level as the list of its pieces (one, or one per part of a cut front, in node order); over
    ``processes`` processes from the first level that ``_parts`` can cut."""
    levels = []
    while front is not None:
        parts = _parts(front, processes) if processes > 1 else None
        if parts:
            return levels + _grow_parts(split_level, prims, model, bins, parts, order, on_level)
        lvl, front = split_level(prims, model, bins, front, order)
        levels.append([lvl])
        _notify(on_level, lvl)
    return levels


def _parts(front, n: int) -> list | None:
    """``front`` cut into ``n`` fronts of contiguous nodes with about equal numbers of triangles
    left to split, or None while its nodes are too few or too uneven for that."""
    count = front.nodes["count"]
    ends = np.cumsum(np.where(count >= 2, count, 0))
    total = int(ends[-1])
    # Each cut goes after the node whose running total is nearest its share.
    share = total * np.arange(1, n) / n
    after = np.searchsorted(ends, share)
    before = np.maximum(after - 1, 0)
    cuts = 1 + np.where(np.abs(ends[before] - share) < np.abs(ends[after] - share), before, after)
    bounds = np.concatenate([[0], ends[cuts - 1], [total]])
    sizes = np.diff(bounds)
    if sizes.min() <= 0 or sizes.max() > (1 + _IMBALANCE) * total / n:
        return None
    node_bounds = np.concatenate([[0], cuts, [len(count)]])
    return [type(front)({k: v[a:b] for k, v in front.nodes.items()}, front.depth, front.tri[t:u])
            for a, b, t, u in zip(node_bounds[:-1], node_bounds[1:], bounds[:-1], bounds[1:])]


def _grow_parts(split_level, prims, model, bins, parts, order, on_level) -> list[list[dict]]:
    """The finished levels of ``parts`` (``_parts``), the first grown here, each other one in a
    forked child, merged level by level; the children's ranges of ``order`` are copied back."""
    def grown(part, lo, hi):
        return grow(split_level, prims, model, bins, part, order), order[lo:hi]

    ranges = [(int(p.nodes["first"][0]), int(p.nodes["first"][-1] + p.nodes["count"][-1]))
              for p in parts[1:]]
    with contextlib.ExitStack() as stack:
        children = [stack.enter_context(forked.Forked(functools.partial(grown, p, *r)))
                    for p, r in zip(parts[1:], ranges)]
        grown_parts = [grow(split_level, prims, model, bins, parts[0], order, on_level)]
        for child, (lo, hi) in zip(children, ranges):
            levels, order[lo:hi] = child.result()
            for (lvl,) in levels:
                _notify(on_level, lvl)
            grown_parts.append(levels)
    return _merged(grown_parts)


def _merged(parts: list[list[list[dict]]]) -> list[list[dict]]:
    """Finished levels of contiguous parts of one front as the levels of the whole: level by
    level, each part's pieces after the previous parts', its child numbers shifted past theirs
    (``_tree`` concatenates the pieces once, for all levels)."""
    merged = []
    for d in range(max(map(len, parts))):
        pieces, shift = [], 0
        for levels in parts:
            for lvl in levels[d] if d < len(levels) else ():
                if shift:
                    lvl = {**lvl, **{side: np.where(lvl[side] >= 0, lvl[side] + shift, -1)
                                     for side in ("left", "right")}}
                pieces.append(lvl)
            if d + 1 < len(levels):
                shift += sum(len(lvl["count"]) for lvl in levels[d + 1])
        merged.append(pieces)
    return merged


def _notify(on_level, lvl: dict) -> None:
    """Report the triangles that reached a leaf in a finished level."""
    if on_level is not None:
        on_level(int(lvl["count"][lvl["left"] < 0].sum()))
