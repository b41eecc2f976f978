"""The diffuse workload (``--workload diffuse``): paths of diffuse bounces under a sky, as both
shader models of SPEC §4 run them on the engine and as ``rtecl render`` traces them.

Every surface is Lambertian with one albedo; light comes from a uniform sky of radiance ``sky``
(no loader reads emitters, so there are no next-event rays: a path is lit where it escapes). A
pixel's primary hit starts ``spp`` paths; bounce d (1 to ``depth``) leaves the last hit in a
cosine-weighted direction around its normal (the side the ray came from), a closest-hit ray
with no length limit. A path that escapes at bounce d brings ``albedo^d x sky``. One still
hitting after ``depth`` bounces ends there with ``albedo^(depth + 1) x ambient``: a stand-in for
the light of the bounces not traced, without which a closed room (Conference, the built-in room:
no opening to the sky) would be black. A pixel's value is the mean over its paths, from integer
counts of how they ended, so that it does not depend on the order results arrive in; a primary
miss sees the sky. Directions are hashes of (seed, pixel, path, bounce)
(``rtecl.host.sampling``), so every model and batching traces the same rays.

Ray ids: pixel p's primary ray is p; bounce d of its path k is ``n + (p * spp + k) * depth + d - 1``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rtecl import queues as Q
from rtecl.errors import InputError
from rtecl.host.ao import AOParams
from rtecl.host.sampling import cosine_hemisphere, keyed_uniform, pixel_keys
from rtecl.host.shaders import arrival_rank, queue_records

#: The workloads a frame may run (``--workload``).
WORKLOADS = ("ao", "diffuse")

#: Most bounces a path may have (its bounce number shares the hash's sample word with the path).
MAX_DEPTH = 63


@dataclasses.dataclass(frozen=True)
class DiffuseParams(AOParams):
    """Diffuse-workload settings: AO's (spp: paths per pixel; offset, seed) and the paths'."""

    length: float = math.inf  #: bounce ray length, as a fraction of the diagonal (inf: unbounded)
    depth: int = 2  #: diffuse bounces per path
    albedo: float = 0.7  #: every surface's diffuse reflectance
    sky: float = 1.0  #: the sky's radiance
    ambient: float = 0.5  #: the radiance a path that hits after its last bounce ends with

    def __post_init__(self):
        super().__post_init__()
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or not 1 <= self.depth <= MAX_DEPTH:
            raise InputError(f"--depth {self.depth!r}: expected a whole number of diffuse bounces, 1 to {MAX_DEPTH}")
        for name in ("albedo", "sky", "ambient"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 \
                    or (name == "albedo" and v > 1):
                raise InputError(f"diffuse {name}={v!r}: expected a finite number"
                                 + (" from 0 to 1" if name == "albedo" else " >= 0"))
        if self.pattern != "hashed" or self.packets != "pixel":
            raise InputError(f"--ao-pattern {self.pattern} / --ao-packets {self.packets}: AO's sample placement; the "
                             "diffuse workload's directions are hashed (expected the defaults)")


def bounce_rays(rays: np.ndarray, t: np.ndarray, prim: np.ndarray, normals: np.ndarray, pixels: np.ndarray,
                paths: np.ndarray, bounce: int | np.ndarray, params: DiffuseParams, diagonal: float) -> np.ndarray:
    """The next bounce (``bounce``, 1-based) of paths ``paths`` of ``pixels`` from the hits
    (``t``, ``prim``, unit ``normals``) of float32 (N, 8) ``rays``: float32 (N, 8) rays."""
    o = rays[:, 0:3].astype(np.float64)
    d = rays[:, 4:7].astype(np.float64)
    n = normals.astype(np.float64)
    n *= np.where((n * d).sum(axis=1) > 0, -1.0, 1.0)[:, None]  # the side the ray came from
    p = o + d * t[:, None].astype(np.float64) + n * (params.offset * diagonal)
    sample = np.asarray(paths, np.int64) * (MAX_DEPTH + 1) + np.asarray(bounce, np.int64)
    u = keyed_uniform(pixel_keys(params.seed, pixels), np.broadcast_to(sample, len(pixels)), 2)
    out = np.empty((len(pixels), 8), np.float32)
    out[:, 0:3] = p
    out[:, 3] = 0.0
    out[:, 4:7] = cosine_hemisphere(n, u[:, 0], u[:, 1])
    out[:, 7] = params.length * diagonal
    return out


def diffuse_image(escapes: np.ndarray, primary_hit: np.ndarray, params: DiffuseParams) -> np.ndarray:
    """Pixel values from ``escapes`` (int64 (P, depth + 1): column d > 0 the paths of each pixel
    that escaped at bounce d, column 0 those still hitting after the last) and whether each
    pixel's primary ray hit: the sky where it missed."""
    weight = params.sky * params.albedo ** np.arange(params.depth + 1, dtype=np.float64)
    weight[0] = params.ambient * params.albedo ** (params.depth + 1)
    value = (escapes.astype(np.float64) * weight).sum(axis=1) / params.spp
    return np.where(primary_hit, value, params.sky).astype(np.float32)


class DiffuseShader:
    """What both shader models share for the diffuse workload: primary rays, each path's last
    ray (to bounce from its hit), the escape counts."""

    can_prepare = False  # a bounce depends on the last one's hit, which only the engine gives

    def __init__(self, scene, primary: np.ndarray, params: DiffuseParams):
        self.scene, self.primary, self.params = scene, primary, params
        self.n_pixels = n = len(primary)
        self.id_count = n * (1 + params.spp * params.depth)
        self.t = np.full(n, np.inf, np.float32)
        self.prim = np.full(n, -1, np.int32)
        self._escaped: list[np.ndarray] = []  # pixel * (depth + 1) + bounce of each escape
        # Each path's last ray (origin, direction, as stored): its next bounce leaves its hit.
        self._last = np.zeros((n * params.spp, 6), np.float32)

    def begin(self, pixels: np.ndarray) -> np.ndarray:
        """The primary rays of a batch of pixels, as queue records."""
        return queue_records(self.primary[pixels], pixels.astype(np.uint32), any_hit=False,
                             spawn=self.spawn_primary)

    def pixel_of(self, ids: np.ndarray) -> np.ndarray:
        """The pixel each ray id belongs to (the module's numbering)."""
        ids = np.asarray(ids, np.int64)
        per = self.params.spp * self.params.depth
        return np.where(ids < self.n_pixels, ids, (ids - self.n_pixels) // per)

    def _ids(self, pixels, paths, bounce):
        return self.n_pixels + (pixels * self.params.spp + paths) * self.params.depth + bounce - 1

    def _decode(self, ids):
        """(pixel, path, bounce) of bounce rays ``ids``."""
        spp, depth = self.params.spp, self.params.depth
        path_id, bounce = np.divmod(ids - self.n_pixels, depth)
        pixel, path = np.divmod(path_id, spp)
        return pixel, path, bounce + 1

    def _records(self, rays, pixels, paths, bounce, spawn):
        ids = self._ids(pixels, paths, bounce)
        self._last[pixels * self.params.spp + paths] = rays[:, [0, 1, 2, 4, 5, 6]]
        return queue_records(rays, ids.astype(np.uint32), any_hit=False, spawn=spawn)

    def _first_bounces(self, pixels, paths):
        """Bounce 1 of paths ``paths`` of pixels ``pixels``, from their primary hits."""
        prim = self.prim[pixels]
        return bounce_rays(self.primary[pixels], self.t[pixels], prim, self.scene.normals(prim), pixels, paths, 1,
                           self.params, self.scene.diagonal)

    def shade(self, results: np.ndarray, ahead: bool = False):
        """Handle RESULT records: the rays they spawn (queue records, in the order of the results
        that made them) and per ray the cycle its parent's result left the engine."""
        ids = results["id"].astype(np.int64)
        cycle = results["cycle"].astype(np.int64)
        hit_t, hit_prim = results["hit"]["t"], results["hit"]["prim"]
        is_primary = ids < self.n_pixels
        self.t[ids[is_primary]] = hit_t[is_primary]
        self.prim[ids[is_primary]] = hit_prim[is_primary]
        pos = np.flatnonzero(~is_primary)
        pixel, path, bounce = self._decode(ids[pos])
        rays = np.zeros((len(pos), 8), np.float32)
        rays[:, [0, 1, 2, 4, 5, 6]] = self._last[pixel * self.params.spp + path]
        hit = hit_prim[pos] >= 0
        depth = self.params.depth
        # How paths end: escaped at their bounce, or hitting after the last (column 0).
        ended = ~hit | (bounce == depth)
        self._escaped.append(pixel[ended] * (depth + 1) + np.where(hit[ended], 0, bounce[ended]))
        # Paths that go on: a hit before the last bounce.
        on = hit & (bounce < depth)
        parts = []  # (position of the parent result, records)
        if on.any():
            b = bounce[on] + 1
            nxt = bounce_rays(rays[on], hit_t[pos][on], hit_prim[pos][on], self.scene.normals(hit_prim[pos][on]),
                              pixel[on], path[on], b, self.params, self.scene.diagonal)
            parts.append((pos[on], self._records(nxt, pixel[on], path[on], b, self._spawn(path[on], b))))
        parts += self._new_paths(results, is_primary, pos, pixel, path, ~on)
        if not parts:
            return queue_records(np.zeros((0, 8), np.float32), np.zeros(0, np.uint32), False), np.zeros(0, np.int64)
        where = np.concatenate([p for p, _ in parts])
        records = np.concatenate([r for _, r in parts])
        order = np.argsort(where, kind="stable")
        return records[order], cycle[where[order]]

    def image(self) -> np.ndarray:
        """The diffuse value per pixel (flat), as ``rtecl render --workload diffuse`` computes it."""
        depth = self.params.depth
        counts = np.bincount(np.concatenate([np.zeros(0, np.int64), *self._escaped]),
                             minlength=self.n_pixels * (depth + 1)).reshape(self.n_pixels, depth + 1)
        return diffuse_image(counts, self.prim >= 0, self.params)


class DiffuseTailShader(DiffuseShader):
    """Tail recursion: a primary hit starts all its paths at once; a bounce that hits before the
    last stores the next, and nothing else runs a shader."""

    name = "tail"
    in_flight = None

    def __init__(self, scene, primary, params):
        super().__init__(scene, primary, params)
        self.spawn_primary = Q.SpawnWord.make(params.spp, 0)

    def _spawn(self, paths, bounce):
        return Q.SpawnWord.make(np.broadcast_to(np.asarray(bounce) < self.params.depth, np.shape(paths)).astype(np.int64), 0)

    def _new_paths(self, results, is_primary, pos, pixel, path, ended):
        prim_pos = np.flatnonzero(is_primary & (results["hit"]["prim"] >= 0))
        if not len(prim_pos):
            return []
        spp = self.params.spp
        pix = np.repeat(results["id"][prim_pos].astype(np.int64), spp)
        paths = np.tile(np.arange(spp), len(prim_pos))
        first = self._first_bounces(pix, paths)
        return [(np.repeat(prim_pos, spp), self._records(first, pix, paths, 1, self._spawn(paths, 1)))]


class DiffuseContinuationShader(DiffuseShader):
    """Continuations: a pixel is a state machine with at most ``in_flight`` paths under way; a
    path that ends (it escaped, or hit after its last bounce) starts the pixel's next one."""

    name = "continuation"

    def __init__(self, scene, primary, params, in_flight: int = 1):
        super().__init__(scene, primary, params)
        self.in_flight = max(1, min(int(in_flight), params.spp))
        self.next_path = np.zeros(self.n_pixels, np.int64)
        self.spawn_primary = Q.SpawnWord.make(self.in_flight, 0)
        # Where the pixel's next path starts depends on which of several paths ends first.
        self.bound = self.in_flight > 1

    def _spawn(self, paths, bounce):
        spp, depth = self.params.spp, self.params.depth
        more = (np.asarray(paths) + (1 if not self.bound else 0) < spp).astype(np.int64)
        if self.bound:  # at most: the pixel's next path, if one is left when this one ends
            return Q.SpawnWord.make(np.ones_like(more), np.ones_like(more), bound=True)
        last = np.broadcast_to(np.asarray(bounce) >= depth, more.shape)
        return Q.SpawnWord.make(np.where(last, more, 1), more)

    def _new_paths(self, results, is_primary, pos, pixel, path, ended):
        spp = self.params.spp
        prim_pos = np.flatnonzero(is_primary & (results["hit"]["prim"] >= 0))
        pix_p = results["id"][prim_pos].astype(np.int64)
        self.next_path[pix_p] = self.in_flight
        starts = [(np.repeat(prim_pos, self.in_flight), np.repeat(pix_p, self.in_flight),
                   np.tile(np.arange(self.in_flight), len(pix_p)))]
        # Each ended path resumes its pixel, which starts its next path if one is left; the
        # rank of an end among its pixel's in this batch (in arrival order) picks which.
        end_pos, end_pix = pos[ended], pixel[ended]
        k = self.next_path[end_pix] + arrival_rank(end_pix)
        keep = k < spp
        np.maximum.at(self.next_path, end_pix[keep], k[keep] + 1)
        starts.append((end_pos[keep], end_pix[keep], k[keep]))
        where = np.concatenate([s[0] for s in starts])
        pix = np.concatenate([s[1] for s in starts])
        paths = np.concatenate([s[2] for s in starts])
        if not len(where):
            return []
        # A path starts from its pixel's primary hit, whichever result resumed the pixel.
        first = self._first_bounces(pix, paths)
        return [(where, self._records(first, pix, paths, 1, self._spawn(paths, 1)))]


DIFFUSE_SHADERS = {"tail": DiffuseTailShader, "continuation": DiffuseContinuationShader}
