"""The two shader models of SPEC §4 for ambient occlusion, as the engine's host side.

A shader turns results into new rays. Ray ids: pixel p's primary ray is ``p``; its AO sample k
is ``n_pixels + p * spp + k``. Both models trace exactly the rays ``rtecl render`` traces (same
sampling), so they give its image bit for bit; they differ only in when rays are emitted.
"""

from __future__ import annotations

import concurrent.futures
import functools
import os

import numpy as np

from rtecl import layouts as L
from rtecl import queues as Q
from rtecl.errors import InputError, RteclError
from rtecl.host.ao import AOParams, ao_image, ao_sample_rays, pixel_sample_rays, surface_frames
from rtecl.scene import Scene


def queue_records(rays: np.ndarray, ids: np.ndarray, any_hit: bool, spawn=0) -> np.ndarray:
    """QUEUE_RAY records of float32 (N, 8) rays with their ids; ``spawn``: SpawnWords (per ray
    or one for all), the rays the shader stores when a result comes back."""
    rec = np.zeros(len(ids), Q.QUEUE_RAY)
    rec["ray"] = np.ascontiguousarray(rays, np.float32).view(L.RAY).reshape(-1)
    rec["id"] = ids
    rec["flags"] = Q.QUEUE_RAY_ANY_HIT if any_hit else 0
    rec["spawn"] = spawn
    return rec


def record_rays(records: np.ndarray) -> np.ndarray:
    """The rays of QUEUE_RAY ``records`` as a float32 (N, 8) view, to write in place."""
    return np.ndarray((len(records), 8), np.float32, buffer=records, offset=Q.QUEUE_RAY.fields["ray"][1],
                      strides=(Q.QUEUE_RAY.itemsize, 4))


#: Pixels below which ``sample_records`` makes its rays in one thread.
PARALLEL_PIXELS = 8192


@functools.cache
def _workers() -> concurrent.futures.ThreadPoolExecutor:
    return concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1,
                                                 thread_name_prefix="rtecl-shade")


def sample_records(shader, origin, normal, pixels: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Queue records of every AO sample of ``pixels`` (their frames ``origin``, ``normal``),
    pixel by pixel, with the shader's spawn words. Each chunk of pixels is written whole while
    its records are in cache, and many pixels are split between the cores (numpy releases the
    interpreter in its loops; each part writes its own records): the primary hits of a frame's
    first launches come faster than one core makes their rays, while the engine waits."""
    spp = shader.params.spp
    records = np.empty(len(pixels) * spp, Q.QUEUE_RAY)
    rays = record_rays(records)
    spawn = np.broadcast_to(np.asarray(shader._ao_spawn(np.arange(spp)), np.uint32), (spp,))
    sample_ids = shader.n_pixels + np.arange(spp, dtype=np.int64)

    def part(lo, hi):
        for c in range(lo, hi, chunk):
            e = min(hi, c + chunk)
            pixel_sample_rays(origin[c:e], normal[c:e], pixels[c:e], shader.params, shader.scene.diagonal,
                              out=rays[c * spp:e * spp])
            block = records[c * spp:e * spp].reshape(e - c, spp)
            block["id"] = pixels[c:e, None].astype(np.int64) * spp + sample_ids
            block["flags"] = Q.QUEUE_RAY_ANY_HIT
            block["spawn"] = spawn
            block["pad"] = 0
            block["cycle"] = 0

    parts = min(os.cpu_count() or 1, -(-len(pixels) // PARALLEL_PIXELS))
    cuts = np.linspace(0, len(pixels), parts + 1).astype(int) if parts > 1 else [0, len(pixels)]
    if len(cuts) > 2:
        for f in [_workers().submit(part, lo, hi) for lo, hi in zip(cuts[:-1], cuts[1:])]:
            f.result()
    else:
        part(0, len(pixels))
    return records


class AOShader:
    """What both models share: primary rays, per-pixel primary hits, occlusion counts."""

    def __init__(self, scene: Scene, primary: np.ndarray, params: AOParams):
        self.scene, self.primary, self.params = scene, primary, params
        self.n_pixels = n = len(primary)
        self.t = np.full(n, np.inf, np.float32)
        self.prim = np.full(n, -1, np.int32)
        # The pixels of AO rays that hit something, batch by batch (counted in ``image``).
        self._occluders: list[np.ndarray] = []
        self.id_count = n * (1 + params.spp)
        # Each primary hit's AO frame (origin off the surface, normal), kept for its samples.
        self.origin = np.zeros((n, 3))
        self.normal = np.zeros((n, 3))
        # The functional primary hits rays were prepared from (``prepare``).
        self.ahead_t = np.full(n, np.inf, np.float32)
        self.ahead_prim = np.full(n, -1, np.int32)
        self.primary_done = np.zeros(n, bool)

    def begin(self, pixels: np.ndarray) -> np.ndarray:
        """The primary rays of a batch of pixels, as queue records."""
        return queue_records(self.primary[pixels], pixels.astype(np.uint32), any_hit=False,
                             spawn=self.spawn_primary)

    def pixel_of(self, ids: np.ndarray) -> np.ndarray:
        """The pixel each ray id belongs to (the module's numbering)."""
        ids = np.asarray(ids, np.int64)
        return np.where(ids < self.n_pixels, ids, (ids - self.n_pixels) // self.params.spp)

    #: Whether every ray this shader stores can be made before the results that spawn it come
    #: back (``prepare``): what it stores for a result depends on that result only through its
    #: ray's primary hit, which a functional trace gives ahead.
    can_prepare = True

    def prepare(self, pixels: np.ndarray, t: np.ndarray, prim: np.ndarray):
        """The rays pixels of a batch will yet spawn, made ahead from their primary hits (``t``,
        ``prim`` per pixel of ``pixels``, from the functional kernel, which the engine's hits
        equal exactly): (parent ray ids, index in the records of each parent's first spawned
        ray, QUEUE_RAY records). Pixels whose rays are all stored are left out; the links of
        parents whose rays are stored already (a pixel under way) are the caller's to drop.
        ``shade(results, ahead=True)`` checks the engine's primary hits against these."""
        self.ahead_t[pixels], self.ahead_prim[pixels] = t, prim
        hit_pix = pixels[(prim >= 0) & self._unfinished(pixels)]
        origin, normal = surface_frames(self.scene, self.primary, self.ahead_t, self.ahead_prim, hit_pix,
                                        self.params)
        spp = self.params.spp
        # Every sample of every such pixel, pixel by pixel: pixel j's sample k is record j*spp+k.
        records = sample_records(self, origin, normal, hit_pix)
        parents, first = self._prepared_links(hit_pix, np.arange(len(hit_pix), dtype=np.int64) * spp)
        return parents, first.astype(np.uint32), records

    def shade(self, results: np.ndarray, ahead: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Handle RESULT records; return the queue records of the rays they spawn and, per new
        ray, the cycle its parent's result left the engine (when the shader stored it). With
        ``ahead`` the rays were prepared (``prepare``): it only accounts for the results,
        after checking the primary hits against the prepared ones, and returns none."""
        ids = results["id"].astype(np.int64)
        is_primary = ids < self.n_pixels
        prim_res = results[is_primary]
        pix = ids[is_primary]
        self.t[pix] = prim_res["hit"]["t"]
        self.prim[pix] = prim_res["hit"]["prim"]
        self.primary_done[pix] = True
        cycle = results["cycle"].astype(np.int64)
        ao_ids = ids[~is_primary] - self.n_pixels
        owner = ao_ids // self.params.spp
        hit = results["hit"]["prim"][~is_primary] >= 0
        # A hit subtracts the ray's weight from its pixel's ambient light; kept as a count so
        # that the value does not depend on the order results arrive in.
        self._occluders.append(owner[hit])
        if ahead:
            differ = (self.t[pix] != self.ahead_t[pix]) | (self.prim[pix] != self.ahead_prim[pix])
            if np.any(differ):
                p = int(pix[differ][0])
                raise RteclError(f"ray {p}: the engine's hit (t={self.t[p]}, prim={self.prim[p]}) differs "
                                 f"from the functional kernel's (t={self.ahead_t[p]}, prim={self.ahead_prim[p]}) "
                                 f"that its AO rays were prepared from")
            return np.zeros(0, Q.QUEUE_RAY), np.zeros(0, np.int64)
        hit_first = self.prim[pix] >= 0
        hit_pix = pix[hit_first]
        if len(hit_pix):
            self.origin[hit_pix], self.normal[hit_pix] = surface_frames(
                self.scene, self.primary, self.t, self.prim, hit_pix, self.params)
        # Positions in ``results`` (the order they left the engine): new rays go out in it.
        prim_pos, ao_pos = np.flatnonzero(is_primary)[hit_first], np.flatnonzero(~is_primary)
        return self._spawn(hit_pix, prim_pos, owner, ao_pos, cycle, pix, np.flatnonzero(is_primary))

    def _ao(self, pixels: np.ndarray, samples: np.ndarray, cycles: np.ndarray):
        """Records of AO sample ``samples[k]`` of pixel ``pixels[k]`` (primary hits only), and
        ``cycles`` passed through."""
        rays = ao_sample_rays(self.origin[pixels], self.normal[pixels], pixels, samples, self.params,
                              self.scene.diagonal)
        ids = self.n_pixels + pixels * self.params.spp + samples
        return queue_records(rays, ids.astype(np.uint32), any_hit=True, spawn=self._ao_spawn(samples)), cycles

    def _ao_spawn(self, samples: np.ndarray):
        """SpawnWords of AO samples."""
        return self.spawn_ao

    def image(self) -> np.ndarray:
        """The AO value per pixel (flat), as ``rtecl render`` computes it."""
        occluded = np.bincount(np.concatenate([np.zeros(0, np.int64), *self._occluders]), minlength=self.n_pixels)
        return ao_image(occluded, self.prim >= 0, self.params)


class TailShader(AOShader):
    """Tail recursion: a primary hit fires all its AO rays at once; no shader runs on an AO
    miss, and an AO hit only subtracts its weight. With ``params.packets`` ``interleaved``,
    the 4 neighbouring pixels of a group (``GROUP``) fire theirs together when the last of their
    primary results comes back, sample k of each side by side."""

    name = "tail"

    #: Pixels whose samples an interleaved tail shader stores side by side: a thread's 4 rays.
    GROUP = 4

    def __init__(self, scene, primary, params):
        super().__init__(scene, primary, params)
        # What a result makes the shader store: a primary hit its AO rays, an AO ray nothing.
        self.spawn_primary, self.spawn_ao = Q.SpawnWord.make(params.spp, 0), Q.SpawnWord.make(0, 0)
        if params.packets == "interleaved":
            # Which result completes its group depends on the order results come back in: a
            # primary result makes the shader store the group's rays or none, at most 4 pixels'
            # (3 others' if it missed), so the engine knows a bound, and nothing is prepared.
            g = self.GROUP
            self.spawn_primary = Q.SpawnWord.make(g * params.spp, (g - 1) * params.spp, bound=True)
            self.can_prepare = False

    def _unfinished(self, pixels):
        # Pixels whose primary result the shader has not seen: the rest spawned all they do.
        return ~self.primary_done[pixels]

    def _prepared_links(self, hit_pixels, block):
        # A primary hit stores all its samples; an AO ray stores nothing.
        return hit_pixels, block

    def _spawn(self, hit_pixels, hit_pos, ao_owner, ao_pos, cycle, primary_pixels, primary_pos):
        if self.params.packets == "interleaved":
            return self._spawn_groups(primary_pixels, primary_pos, cycle)
        records = sample_records(self, self.origin[hit_pixels], self.normal[hit_pixels], hit_pixels)
        return records, np.repeat(cycle[hit_pos], self.params.spp)

    def _spawn_groups(self, pixels, pos, cycle):
        """The rays of every group whose last primary result is among ``pixels`` (at ``pos`` in
        the batch): per group, in the order of the results that completed them, sample k of
        each of its pixels that hit, k = 0, 1, ..."""
        g, n, spp = self.GROUP, self.n_pixels, self.params.spp
        members = np.unique(pixels // g)[:, None] * g + np.arange(g)
        inside = members < n
        members = np.minimum(members, n - 1)  # a last, partial group's missing pixels: masked by inside
        done = np.where(inside, self.primary_done[members], True).all(axis=1)
        members, inside = members[done], inside[done]
        # The result that completed a group: the latest of its pixels' in this batch.
        last = np.full(n, -1, np.int64)
        np.maximum.at(last, pixels, pos)
        completing = last[members].max(axis=1, initial=-1, where=inside)
        order = np.argsort(completing, kind="stable")
        members, inside, completing = members[order], inside[order], completing[order]
        hit = inside & (self.prim[members] >= 0)
        # Sample-major within a group: (pixel 0, sample 0), (pixel 1, sample 0), ...
        pix = np.repeat(members[:, None, :], spp, axis=1)
        smp = np.broadcast_to(np.arange(spp)[None, :, None], pix.shape)
        keep = np.repeat(hit[:, None, :], spp, axis=1)
        when = np.broadcast_to(completing[:, None, None], pix.shape)
        return self._ao(pix[keep], smp[keep], cycle[when[keep]])


class ContinuationShader(AOShader):
    """Continuations: each pixel is a state machine that has at most ``in_flight`` AO rays out
    and emits its next sample when one returns."""

    name = "continuation"

    def __init__(self, scene, primary, params, in_flight: int = 1):
        if params.packets != "pixel":
            raise InputError(f"AO packets={params.packets!r}: continuation shaders already give a thread the "
                             "rays of 4 pixels (one each); packets applies to tail shaders")
        super().__init__(scene, primary, params)
        self.in_flight = max(1, min(int(in_flight), params.spp))
        self.next_sample = np.zeros(self.n_pixels, np.int64)
        # A primary hit emits in_flight samples; a returning AO ray its pixel's next if one is
        # left: with one in flight, sample k's return emits sample k + 1 (none after the last);
        # with more, which returns emit depends on their order: one at most.
        self.spawn_primary = Q.SpawnWord.make(self.in_flight, 0)
        self.spawn_ao = Q.SpawnWord.make(1, 1, bound=True) if self.in_flight > 1 else None

    @property
    def can_prepare(self) -> bool:
        # With several rays in flight, which return emits a sample depends on their order.
        return self.in_flight == 1

    def _unfinished(self, pixels):
        # Pixels with samples still to emit.
        return ~self.primary_done[pixels] | (self.next_sample[pixels] < self.params.spp)

    def _prepared_links(self, hit_pixels, block):
        # A primary hit stores sample 0, and sample k's result sample k + 1.
        spp = self.params.spp
        k = np.arange(spp - 1)
        ao_parents = (self.n_pixels + hit_pixels[:, None] * spp + k).ravel()
        return np.concatenate([hit_pixels, ao_parents]), np.concatenate([block, (block[:, None] + k + 1).ravel()])

    def _ao_spawn(self, samples):
        if self.spawn_ao is not None:
            return self.spawn_ao
        more = (samples + 1 < self.params.spp).astype(np.int64)
        return Q.SpawnWord.make(more, more)

    def _spawn(self, hit_pixels, hit_pos, ao_owner, ao_pos, cycle, primary_pixels, primary_pos):
        first = np.repeat(hit_pixels, self.in_flight)
        first_k = np.tile(np.arange(self.in_flight), len(hit_pixels))
        self.next_sample[hit_pixels] = self.in_flight
        # Each returning AO ray resumes its pixel, which emits its next sample if any is left.
        # The rank of a result among those of its pixel in this batch (in the order they came
        # in) picks which of the pixel's next samples it emits.
        going = self.next_sample[ao_owner] < self.params.spp
        resumed, resumed_pos = ao_owner[going], ao_pos[going]
        k = self.next_sample[resumed] + arrival_rank(resumed)
        keep = k < self.params.spp
        resumed, k, resumed_pos = resumed[keep], k[keep], resumed_pos[keep]
        np.maximum.at(self.next_sample, resumed, k + 1)
        # Rays go out in the order of the results that made them, so that the queue's order
        # does not depend on how results were batched.
        pos = np.concatenate([np.repeat(hit_pos, self.in_flight), resumed_pos])
        out = np.argsort(pos, kind="stable")
        return self._ao(np.concatenate([first, resumed])[out], np.concatenate([first_k, k])[out], cycle[pos[out]])


SHADERS = {"tail": TailShader, "continuation": ContinuationShader}


def arrival_rank(owners: np.ndarray) -> np.ndarray:
    """Per entry, how many entries before it have the same owner (a pixel): the rank of a
    result among its pixel's in the order the results came in."""
    order = np.argsort(owners, kind="stable")
    grouped = owners[order]
    rank = np.empty(len(owners), np.int64)
    rank[order] = np.arange(len(grouped)) - np.searchsorted(grouped, grouped)
    return rank


class RayStream:
    """A stream of given rays (``rtecl simulate --rays``, the ``rtecl trace`` format), submitted
    with no shading: each ray is one "pixel" of the frame, so a frame's batches take them in
    file order, and a result spawns nothing. ``results`` keeps each ray's result by its index;
    ``image`` is 1 where a ray hit, else 0. ``any_hit``: one flag for all rays, or one per ray."""

    name = "rays"
    can_prepare = False
    in_flight = None

    def __init__(self, rays: np.ndarray, any_hit=False):
        n = len(rays)
        self.records = queue_records(rays, np.arange(n, dtype=np.uint32), any_hit=False)
        self.records["flags"] = np.where(np.broadcast_to(any_hit, n), Q.QUEUE_RAY_ANY_HIT, 0)
        self.n_pixels = self.id_count = n
        self.results = np.empty(n, Q.RESULT)

    def begin(self, pixels: np.ndarray) -> np.ndarray:
        """The records of rays ``pixels``, to store in this order."""
        return self.records[pixels]

    def shade(self, results: np.ndarray, ahead: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Keep the results; no ray follows."""
        self.results[results["id"]] = results
        return self.records[:0], np.zeros(0, np.int64)

    def image(self) -> np.ndarray:
        """1.0 where a ray hit, else 0.0, by ray."""
        return (self.results["hit"]["prim"] >= 0).astype(np.float32)
