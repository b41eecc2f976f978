"""Sampled frames (``rtecl simulate --sample-tiles F``): a stratified random fraction of a frame's
8 x 8-pixel tiles, simulated through the same engine, in independent replicates.

Which tiles: the frame's tiles (the last row and column of tiles may be partial) are put in
Morton (Z) order of their (row, column), and that order is cut into S = round(F x T) runs of
near-equal length, the strata: spatially compact groups of about 1 / F neighbouring tiles. A
replicate takes one tile of each stratum, picked by a counter-based hash of (seed, stratum,
replicate) (``rtecl.host.sampling``), so replicates are independent samples and the same
(seed, replicate) always picks the same tiles. The sampled frame is the full frame with every
other pixel left out: its pixels go in the full frame's scan order (row by row), and each keeps
its own rays, bit for bit (a pixel's rays are a hash of its index in the full frame).

What a replicate reports: every counter (its ``max_`` ones aside), its cycles, its channels'
bytes and its latency histogram divided by the fraction of the frame's pixels it simulated,
rounded: an estimate of the full frame's, from which the figures follow as for any frame
(rtecl.engine.report), so that rates and per-ray figures are the sample's and totals the full
frame's. The record's figures are the replicates' means; error bars come from their spread (a
Student-t interval over R replicates), not from the strata of one run, because tiles interact
through the caches and queues.

What sampling changes: concurrency and locality. A sampled frame has F of the full frame's
rays: fewer in flight at once where the input queue bounds them (tail shaders), and a working
set of scattered tiles. ``queue`` "scaled" scales the input queue's capacity with the sampled
fraction, to keep the share of the frame's rays in flight; "full" keeps the configured one.
``benchmarks/sampling.py`` measures both against the full frame (docs/measurements.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
from importlib import resources
from typing import ClassVar

import numpy as np

from rtecl.engine import counters as C
from rtecl.errors import InputError
from rtecl.host.sampling import keyed_uniform, pixel_keys

#: A tile's side in pixels.
TILE = 8

#: The input queue's capacity in a sampled frame (``SampleParams.queue``).
QUEUES = ("full", "scaled")

#: Mixed into the seed so that tile choices are independent of the AO samples' numbers.
_TILE_SALT = 0x711E5


@dataclasses.dataclass(frozen=True)
class SampleParams:
    """How a frame is sampled (``--sample-tiles``, ``--replicates``, ``--sample-queue``)."""

    fraction: float = 1.0  #: F, the fraction of the frame's tiles simulated (1: the exact frame)
    replicates: int = 4  #: R, independent samples whose spread gives the error bars
    queue: str = "full"  #: the input queue's capacity: the configured one, or scaled by the fraction
    confidence: float = 0.95  #: the intervals' confidence

    QUEUES: ClassVar[tuple[str, ...]] = QUEUES

    def __post_init__(self):
        f = self.fraction
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not math.isfinite(f) or not 0 < f <= 1:
            raise InputError(f"--sample-tiles {f!r}: expected a fraction of the frame's tiles, 0 < F <= 1")
        r = self.replicates
        if isinstance(r, bool) or not isinstance(r, int) or r < 1:
            raise InputError(f"--replicates {r!r}: expected a whole number of samples, at least 1")
        if self.queue not in self.QUEUES:
            raise InputError(f"--sample-queue {self.queue!r}: expected one of {', '.join(self.QUEUES)}")
        if self.confidence not in T_QUANTILES:
            raise InputError(f"confidence={self.confidence!r}: expected one of {', '.join(map(str, T_QUANTILES))}")

    @property
    def exact(self) -> bool:
        """Whether the whole frame is simulated once."""
        return self.fraction == 1


def tile_grid(width: int, height: int) -> tuple[int, int]:
    """Tiles across and down a frame (the last ones partial where a side is not a multiple)."""
    return -(-width // TILE), -(-height // TILE)


def _spread_bits(v: np.ndarray) -> np.ndarray:
    out = np.zeros_like(v)
    for bit in range(int(v.max(initial=0)).bit_length()):
        out |= ((v >> bit) & 1) << (2 * bit)
    return out


def strata(width: int, height: int, fraction: float) -> list[np.ndarray]:
    """The strata of a frame at ``fraction``: runs of tile indices (row * tiles across +
    column) in Morton order, S = round(fraction x tiles) of them, of near-equal length."""
    tx, ty = tile_grid(width, height)
    count = tx * ty
    s = round(fraction * count)
    if s < 1:
        raise InputError(f"--sample-tiles {fraction}: a {width}x{height} frame has {count} tiles of {TILE}x{TILE}, "
                         f"fewer than one stratum's {math.ceil(1 / fraction)} (expected a larger frame or fraction)")
    row, col = np.divmod(np.arange(count, dtype=np.int64), tx)
    order = np.argsort(_spread_bits(row) << 1 | _spread_bits(col), kind="stable")
    return np.array_split(order, s)


def sample_pixels(width: int, height: int, fraction: float, seed: int, replicate: int) -> np.ndarray:
    """The pixels (flat indices, in scan order) of replicate ``replicate``'s tiles: one tile of
    each stratum, picked by a hash of (seed, stratum, replicate)."""
    groups = strata(width, height, fraction)
    with np.errstate(over="ignore"):
        keys = pixel_keys(seed ^ _TILE_SALT, np.arange(len(groups)))
    u = keyed_uniform(keys, np.full(len(groups), replicate, np.int64), 1)[:, 0]
    tiles = np.array([g[int(x * len(g))] for g, x in zip(groups, u)], np.int64)
    tx, _ = tile_grid(width, height)
    ty0, tx0 = np.divmod(tiles, tx)
    yy, xx = np.meshgrid(np.arange(TILE), np.arange(TILE), indexing="ij")
    y, x = ty0[:, None, None] * TILE + yy, tx0[:, None, None] * TILE + xx
    inside = (y < height) & (x < width)
    return np.sort((y * width + x)[inside])


def queue_capacity(configured: int, sampled: float, params: SampleParams) -> int:
    """The input queue's capacity for a replicate that simulates ``sampled`` of the pixels."""
    return configured if params.queue == "full" else max(1, round(configured * sampled))


def estimated(frame, sampled: float):
    """A replicate's frame (``FrameResult``) as an estimate of the full frame's: counts divided
    by the fraction ``sampled`` of the pixels it simulated, rounded (``max_`` counters kept)."""
    def scale(counts):
        return {k: v if C.is_maximum(k) else int(round(v / sampled)) for k, v in counts.items()}

    return dataclasses.replace(
        frame, counters=scale(frame.counters), cycles=int(round(frame.cycles / sampled)),
        unit_counters=[scale(u) for u in frame.unit_counters],
        latency_histogram=np.rint(np.asarray(frame.latency_histogram, np.float64) / sampled).astype(np.uint64),
        channel_bytes=np.rint(np.asarray(frame.channel_bytes, np.float64) / sampled).astype(np.uint64))


#: Student's t quantiles, two-sided, by confidence and degrees of freedom (1 to 30; the normal's
#: beyond): standard table values, for the replicates' intervals.
T_QUANTILES = {0.95: (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
                      2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
                      2.060, 2.056, 2.052, 2.048, 2.045, 2.042, 1.960)}


def t_quantile(confidence: float, dof: int) -> float:
    """The two-sided Student-t quantile for ``dof`` degrees of freedom."""
    table = T_QUANTILES[confidence]
    return table[min(dof, len(table)) - 1]


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def mean_of(values: list):
    """The mean of the replicates' values of one record entry: the value itself where all are
    equal, else numbers averaged, dicts and lists entry by entry, None where any replicate has
    none; anything else is the first's."""
    first = values[0]
    if all(type(v) is type(first) and v == first for v in values):
        return first  # a setting or an identical count keeps its type
    if isinstance(first, dict):
        return {k: mean_of([v[k] for v in values]) for k in first}
    if isinstance(first, list) and all(isinstance(v, list) and len(v) == len(first) for v in values):
        return [mean_of(list(col)) for col in zip(*values)]
    if all(_number(v) for v in values):
        return float(np.mean(values))
    if any(v is None for v in values):
        return None
    return first


def intervals(records: list[dict], keys, params: SampleParams) -> dict:
    """Per figure ``keys`` with numbers in every replicate: the replicates' values, their
    standard deviation and a ``params.confidence`` interval of their mean (None for one
    replicate)."""
    out = {}
    for k in keys:
        vals = [r.get(k) for r in records]
        if not all(_number(v) for v in vals):
            continue
        mean = float(np.mean(vals))
        sd = float(np.std(vals, ddof=1)) if len(vals) > 1 else None
        half = t_quantile(params.confidence, len(vals) - 1) * sd / math.sqrt(len(vals)) if sd is not None else None
        out[k] = {"values": [float(v) for v in vals], "sd": sd,
                  "interval": [mean - half, mean + half] if half is not None else None}
    return out


#: Where ``benchmarks/sampling.py --write-bounds`` keeps, per validated fraction, the figures
#: whose error it did not find bounded.
BOUNDS_FILE = "sampling_bounds.json"


def unbounded(fraction: float, treelets: bool) -> tuple[float | None, list[str] | None]:
    """The validated fraction that vouches for ``fraction`` (the largest at or below it) and the
    figures whose error the validation did not find bounded there, for frames with treelets or
    without; (None, None) below every validated fraction, or with no validation shipped."""
    try:
        table = json.loads(resources.files("rtecl.engine").joinpath(BOUNDS_FILE).read_text())
    except FileNotFoundError:
        return None, None
    at = [float(f) for f in table["fractions"] if float(f) <= fraction + 1e-12]
    if not at:
        return None, None
    f = max(at)
    return f, table["fractions"][f"{f:g}"]["treelets" if treelets else "no treelets"]
