"""The diffuse workload (``--workload diffuse``): paths of diffuse bounces with next-event rays to
a scene's emitters, or under a sky where it has none, as both shader models of SPEC §4 run them on
the engine and as ``rtecl render`` traces them.

Every surface is Lambertian with one albedo. A pixel's primary hit starts ``spp`` paths; bounce d
(1 to ``depth``) leaves the last hit in a cosine-weighted direction around its normal (the side
the ray came from), a closest-hit ray with no length limit. Directions and light samples are
hashes of (seed, pixel, path, vertex) (``rtecl.host.sampling``), so every model and batching
traces the same rays, and a pixel's value is a sum in a fixed order, so it does not depend on the
order results come back in.

**With emitters** (``Scene.lights``: the built-in room's lamps; no loader reads materials): every
path vertex (the primary hit, each bounce's hit) sends a next-event ray, an occlusion ray to a
point on an emitter chosen in proportion to radiance x area; unoccluded, it brings
``albedo^(v + 1) / pi x cos x cos' / r^2 x (the lights' total radiance x area)`` at vertex v. A
bounce that hits an emitter brings nothing more (its light is the next-event rays'), a primary
ray that does brings its radiance. Nothing else lights the scene.

**Without emitters**: light comes from a uniform sky of radiance ``sky`` where a path escapes:
escaping at bounce d brings ``albedo^d x sky``. A path still hitting after ``depth`` bounces ends
with ``albedo^(depth + 1) x ambient``, a stand-in for the bounces not traced, without which a
closed room without lights (Conference) would be black. A primary miss sees the sky.

Ray ids: pixel p's primary ray is p; path k's rays are ``n + (p * spp + k) * stride + j``: with
emitters stride = 2 depth + 1, bounce d at j = 2d - 1 and vertex v's next-event ray at j = 2v;
without, stride = depth and bounce d at j = d - 1.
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

#: Most bounces a path may have (its vertex number shares the hash's sample word with the path).
MAX_DEPTH = 63

#: A next-event ray stops this fraction short of its point on the emitter, so that it tests for
#: what lies between, not the emitter itself.
SHADOW_SHORT = 1e-4


@dataclasses.dataclass(frozen=True)
class DiffuseParams(AOParams):
    """Diffuse-workload settings: AO's (spp: paths per pixel; offset, seed) and the paths'."""

    length: float = math.inf  #: bounce ray length, as a fraction of the diagonal (inf: unbounded)
    depth: int = 2  #: diffuse bounces per path
    albedo: float = 0.7  #: every surface's diffuse reflectance
    sky: float = 1.0  #: the sky's radiance (scenes without emitters)
    ambient: float = 0.5  #: the radiance a path that hits after its last bounce ends with (the same)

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


class PathIds:
    """The ray numbering of a frame of ``n`` pixels (the module's docstring)."""

    def __init__(self, n: int, params: DiffuseParams, lights: bool):
        self.n, self.spp, self.depth, self.lights = n, params.spp, params.depth, lights
        self.stride = 2 * params.depth + 1 if lights else params.depth
        self.count = n * (1 + params.spp * self.stride)

    def bounce(self, pixels, paths, d):
        """Ids of bounce ``d`` of paths ``paths`` of ``pixels``."""
        j = 2 * np.asarray(d) - 1 if self.lights else np.asarray(d) - 1
        return self.n + (np.asarray(pixels) * self.spp + paths) * self.stride + j

    def light(self, pixels, paths, v):
        """Ids of the next-event rays from vertex ``v`` of paths ``paths`` of ``pixels``."""
        return self.n + (np.asarray(pixels) * self.spp + paths) * self.stride + 2 * np.asarray(v)

    def decode(self, ids):
        """(pixel, path, bounce number or vertex, whether a next-event ray) of non-primary ids."""
        path_id, j = np.divmod(np.asarray(ids, np.int64) - self.n, self.stride)
        pixel, path = np.divmod(path_id, self.spp)
        if not self.lights:
            return pixel, path, j + 1, np.zeros(len(j), bool)
        light = j % 2 == 0
        return pixel, path, np.where(light, j // 2, (j + 1) // 2), light

    def pixel_of(self, ids):
        """The pixel each ray id belongs to."""
        ids = np.asarray(ids, np.int64)
        return np.where(ids < self.n, ids, (ids - self.n) // (self.spp * self.stride))


def _surface(rays, t, normals, params, diagonal):
    """The hit points of float32 ``rays`` at ``t``, offset off the surface, and their unit
    normals towards the side the rays came from (float64)."""
    o = rays[:, 0:3].astype(np.float64)
    d = rays[:, 4:7].astype(np.float64)
    n = normals.astype(np.float64)
    n *= np.where((n * d).sum(axis=1) > 0, -1.0, 1.0)[:, None]
    return o + d * t[:, None].astype(np.float64) + n * (params.offset * diagonal), n


def _uniforms(params, pixels, paths, vertex, dims):
    """The hashed numbers of vertex ``vertex`` of paths ``paths`` of ``pixels``: (N, dims)."""
    sample = np.asarray(paths, np.int64) * (MAX_DEPTH + 1) + np.asarray(vertex, np.int64)
    return keyed_uniform(pixel_keys(params.seed, pixels), np.broadcast_to(sample, len(pixels)), dims)


def bounce_rays(rays: np.ndarray, t: np.ndarray, prim: np.ndarray, normals: np.ndarray, pixels: np.ndarray,
                paths: np.ndarray, bounce: int | np.ndarray, params: DiffuseParams, diagonal: float) -> np.ndarray:
    """The next bounce (``bounce``, 1-based) of paths ``paths`` of ``pixels`` from the hits
    (``t``, ``prim``, unit ``normals``) of float32 (N, 8) ``rays``: float32 (N, 8) rays."""
    p, n = _surface(rays, t, normals, params, diagonal)
    u = _uniforms(params, pixels, paths, bounce, 2)
    out = np.empty((len(pixels), 8), np.float32)
    out[:, 0:3] = p
    out[:, 3] = 0.0
    out[:, 4:7] = cosine_hemisphere(n, u[:, 0], u[:, 1])
    out[:, 7] = params.length * diagonal
    return out


def light_rays(rays: np.ndarray, t: np.ndarray, normals: np.ndarray, pixels: np.ndarray, paths: np.ndarray,
               vertex: int | np.ndarray, params: DiffuseParams, scene) -> tuple[np.ndarray, np.ndarray]:
    """The next-event rays from vertex ``vertex`` (0: the primary hit) of paths ``paths`` of
    ``pixels``, at the hits (``t``, unit ``normals``) of float32 ``rays``: float32 (N, 8)
    occlusion rays to points on the scene's emitters, and what each brings if unoccluded
    (float64)."""
    rows, cdf, total = scene.lights
    p, n = _surface(rays, t, normals, params, scene.diagonal)
    # Columns 2-4 of the sample word of bounce vertex + 1 (whose direction takes columns 0-1).
    u = _uniforms(params, pixels, paths, np.asarray(vertex) + 1, 5)[:, 2:5]
    k = np.minimum(np.searchsorted(cdf, u[:, 0] * total, side="right"), len(cdf) - 1)
    tri = scene.triangles[rows[k]].astype(np.float64)
    s = np.sqrt(u[:, 1])
    y = tri[:, 0] * (1 - s)[:, None] + tri[:, 1] * (u[:, 2] * s)[:, None] + tri[:, 2] * (s * (1 - u[:, 2]))[:, None]
    nl = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nl /= np.maximum(np.linalg.norm(nl, axis=1, keepdims=True), 1e-300)
    v = y - p
    dist = np.maximum(np.linalg.norm(v, axis=1), 1e-300)
    w = v / dist[:, None]
    cos_x = np.maximum((n * w).sum(axis=1), 0.0)
    cos_l = np.abs((nl * w).sum(axis=1))
    weight = params.albedo ** (np.asarray(vertex, np.float64) + 1) / math.pi * cos_x * cos_l / dist ** 2 * total
    out = np.empty((len(pixels), 8), np.float32)
    out[:, 0:3] = p
    out[:, 3] = 0.0
    out[:, 4:7] = w
    out[:, 7] = dist * (1 - SHADOW_SHORT)
    return out, weight


def diffuse_image(escapes: np.ndarray, primary_hit: np.ndarray, params: DiffuseParams) -> np.ndarray:
    """Pixel values of a scene without emitters from ``escapes`` (int64 (P, depth + 1): column
    d > 0 the paths of each pixel that escaped at bounce d, column 0 those still hitting after the
    last) and whether each pixel's primary ray hit: the sky where it missed."""
    weight = params.sky * params.albedo ** np.arange(params.depth + 1, dtype=np.float64)
    weight[0] = params.ambient * params.albedo ** (params.depth + 1)
    value = (escapes.astype(np.float64) * weight).sum(axis=1) / params.spp
    return np.where(primary_hit, value, params.sky).astype(np.float32)


def lit_image(ids: PathIds, weight: np.ndarray, lit: np.ndarray, primary_emission: np.ndarray,
              params: DiffuseParams) -> np.ndarray:
    """Pixel values of a scene with emitters: what a primary hit emits, plus the mean over its
    paths of what their unoccluded next-event rays (``lit``, by id) bring (``weight``, by id),
    summed in id order."""
    on = np.flatnonzero(lit)
    light = np.bincount(ids.pixel_of(on), weights=weight[on], minlength=ids.n)[:ids.n]
    return (primary_emission + light / params.spp).astype(np.float32)


class DiffuseShader:
    """What both shader models share for the diffuse workload: primary rays, each path's last
    bounce (to bounce from its hit), how paths end and what their next-event rays bring."""

    can_prepare = False  # a bounce depends on the last one's hit, which only the engine gives

    def __init__(self, scene, primary: np.ndarray, params: DiffuseParams):
        self.scene, self.primary, self.params = scene, primary, params
        self.n_pixels = n = len(primary)
        self.L = int(scene.lights is not None)  # next-event rays per path vertex
        self.ids = PathIds(n, params, bool(self.L))
        self.id_count = self.ids.count
        self.t = np.full(n, np.inf, np.float32)
        self.prim = np.full(n, -1, np.int32)
        self._escaped: list[np.ndarray] = []  # pixel * (depth + 1) + bounce of each escape
        # Each path's last bounce (origin, direction, as stored): its next leaves its hit.
        self._last = np.zeros((n * params.spp, 6), np.float32)
        if self.L:
            self._weight = np.zeros(self.id_count)
            self._lit = np.zeros(self.id_count, bool)

    def begin(self, pixels: np.ndarray) -> np.ndarray:
        """The primary rays of a batch of pixels, as queue records."""
        return queue_records(self.primary[pixels], pixels.astype(np.uint32), any_hit=False,
                             spawn=self.spawn_primary)

    def pixel_of(self, ids: np.ndarray) -> np.ndarray:
        """The pixel each ray id belongs to (the module's numbering)."""
        return self.ids.pixel_of(ids)

    def _vertex(self, rays, t, prim, pixels, paths, v):
        """The rays vertex ``v`` (the hits at ``t``, ``prim`` of float32 ``rays``) of paths
        ``paths`` of ``pixels`` stores: its next bounce if one is left, then its next-event ray
        if the scene has emitters, as (records) lists per kind."""
        out = []
        normals = self.scene.normals(prim)
        go = np.broadcast_to(np.asarray(v) < self.params.depth, len(pixels))
        if go.any():
            b = np.broadcast_to(np.asarray(v) + 1, len(pixels))[go]
            nxt = bounce_rays(rays[go], t[go], prim[go], normals[go], pixels[go], paths[go], b, self.params,
                              self.scene.diagonal)
            self._last[pixels[go] * self.params.spp + paths[go]] = nxt[:, [0, 1, 2, 4, 5, 6]]
            out.append((go, queue_records(nxt, self.ids.bounce(pixels[go], paths[go], b).astype(np.uint32),
                                          any_hit=False, spawn=self._spawn(paths[go], b))))
        if self.L and len(pixels):
            vv = np.broadcast_to(np.asarray(v), len(pixels))
            shadow, weight = light_rays(rays, t, normals, pixels, paths, vv, self.params, self.scene)
            lid = self.ids.light(pixels, paths, vv)
            self._weight[lid] = weight
            out.append((np.ones(len(pixels), bool),
                        queue_records(shadow, lid.astype(np.uint32), any_hit=True, spawn=Q.SpawnWord.make(0, 0))))
        return out

    def _from(self, where, rays, t, prim, pixels, paths, v):
        """``_vertex``'s records, each with the position of the result that made it."""
        return [(where[mask], rec) for mask, rec in self._vertex(rays, t, prim, pixels, paths, v)]

    def _starts(self, where, pixels, paths):
        """Path starts: bounce 1 and vertex 0's next-event ray of paths ``paths`` of ``pixels``,
        from their primary hits."""
        return self._from(where, self.primary[pixels], self.t[pixels], self.prim[pixels], pixels, paths, 0)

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
        pixel, path, d, light = self.ids.decode(ids[pos])
        hit = hit_prim[pos] >= 0
        if self.L:
            self._lit[ids[pos][light & ~hit]] = True  # unoccluded: its light arrives
        pos, pixel, path, d, hit = pos[~light], pixel[~light], path[~light], d[~light], hit[~light]
        rays = np.zeros((len(pos), 8), np.float32)
        rays[:, [0, 1, 2, 4, 5, 6]] = self._last[pixel * self.params.spp + path]
        depth = self.params.depth
        # How paths end: escaped at their bounce, or hitting after the last (column 0); only a
        # scene without emitters is lit by how they end.
        ended = ~hit | (d == depth)
        if not self.L:
            self._escaped.append(pixel[ended] * (depth + 1) + np.where(hit[ended], 0, d[ended]))
        # A bounce that hits is a path vertex: its next bounce (if one is left), its next-event ray.
        parts = self._from(pos[hit], rays[hit], hit_t[pos][hit], hit_prim[pos][hit], pixel[hit], path[hit], d[hit])
        parts += self._new_paths(results, is_primary, pos, pixel, path, ended)
        if not parts:
            return queue_records(np.zeros((0, 8), np.float32), np.zeros(0, np.uint32), False), np.zeros(0, np.int64)
        where = np.concatenate([p for p, _ in parts])
        records = np.concatenate([r for _, r in parts])
        order = np.argsort(where, kind="stable")
        return records[order], cycle[where[order]]

    def image(self) -> np.ndarray:
        """The diffuse value per pixel (flat), as ``rtecl render --workload diffuse`` computes it."""
        if self.L:
            return lit_image(self.ids, self._weight, self._lit, self.scene.emission_of(self.prim), self.params)
        depth = self.params.depth
        counts = np.bincount(np.concatenate([np.zeros(0, np.int64), *self._escaped]),
                             minlength=self.n_pixels * (depth + 1)).reshape(self.n_pixels, depth + 1)
        return diffuse_image(counts, self.prim >= 0, self.params)


class DiffuseTailShader(DiffuseShader):
    """Tail recursion: a primary hit starts all its paths at once; a bounce that hits stores its
    next (before the last) and its next-event ray, and nothing else runs a shader."""

    name = "tail"
    in_flight = None

    def __init__(self, scene, primary, params):
        super().__init__(scene, primary, params)
        self.spawn_primary = Q.SpawnWord.make(params.spp * (1 + self.L), 0)

    def _spawn(self, paths, bounce):
        more = np.broadcast_to(np.asarray(bounce) < self.params.depth, np.shape(paths)).astype(np.int64)
        return Q.SpawnWord.make(more + self.L, 0)

    def _new_paths(self, results, is_primary, pos, pixel, path, ended):
        prim_pos = np.flatnonzero(is_primary & (results["hit"]["prim"] >= 0))
        if not len(prim_pos):
            return []
        spp = self.params.spp
        pix = np.repeat(results["id"][prim_pos].astype(np.int64), spp)
        return self._starts(np.repeat(prim_pos, spp), pix, np.tile(np.arange(spp), len(prim_pos)))


class DiffuseContinuationShader(DiffuseShader):
    """Continuations: a pixel is a state machine with at most ``in_flight`` paths under way; a
    path that ends (it escaped, or hit after its last bounce) starts the pixel's next one."""

    name = "continuation"

    def __init__(self, scene, primary, params, in_flight: int = 1):
        super().__init__(scene, primary, params)
        self.in_flight = max(1, min(int(in_flight), params.spp))
        self.next_path = np.zeros(self.n_pixels, np.int64)
        self.spawn_primary = Q.SpawnWord.make(self.in_flight * (1 + self.L), 0)
        # Where the pixel's next path starts depends on which of several paths ends first.
        self.bound = self.in_flight > 1

    def _spawn(self, paths, bounce):
        spp, depth, start = self.params.spp, self.params.depth, 1 + self.L  # a path start's rays
        last = np.broadcast_to(np.asarray(bounce) >= depth, np.shape(paths))
        if self.bound:  # at most: the pixel's next path, if one is left when this one ends
            return Q.SpawnWord.make(np.where(last, self.L + start, start), np.full(np.shape(paths), start), bound=True)
        more = (np.asarray(paths) + 1 < spp).astype(np.int64) * start
        return Q.SpawnWord.make(np.where(last, self.L + more, start), more)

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
        if not len(where):
            return []
        # A path starts from its pixel's primary hit, whichever result resumed the pixel.
        return self._starts(where, np.concatenate([s[1] for s in starts]), np.concatenate([s[2] for s in starts]))


DIFFUSE_SHADERS = {"tail": DiffuseTailShader, "continuation": DiffuseContinuationShader}
