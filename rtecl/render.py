"""``rtecl render``: an ambient-occlusion or diffuse image traced with the functional kernels."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from tqdm import tqdm

from rtecl.camera import Camera
from rtecl.host.ao import AOParams, ao_image, ao_rays
from rtecl.host.diffuse import DiffuseParams, PathIds, bounce_rays, diffuse_image, light_rays, lit_image
from rtecl.scene import Scene
from rtecl.trace import Tracer

#: Pixels whose AO rays are traced in one go (bounds host memory at 16 spp to ~40 MB).
PIXEL_BATCH = 1 << 16

#: The per-pixel work counts of a render, by the name ``rtecl render --heatmap-of`` gives them:
#: the RenderResult field and its unit.
WORK_COUNTS = {"nodes": ("nodes", "node visits"), "triangles": ("tris", "triangle tests")}


@dataclasses.dataclass(frozen=True)
class RenderResult:
    image: np.ndarray  # (H, W) float32
    primary_rays: int
    ao_rays: int  # the rays after the primary ones: AO rays, or a diffuse render's bounces
    trace_s: float  # kernel seconds
    wall_s: float
    #: (H, W) int64: the functional kernel's node visits and triangle tests of each pixel's
    #: primary ray plus all its AO rays
    nodes: np.ndarray
    tris: np.ndarray

    def work_counts(self, name: str) -> tuple[np.ndarray, str]:
        """The per-pixel sums of the work count ``name`` (a key of ``WORK_COUNTS``) and their unit."""
        field, unit = WORK_COUNTS[name]
        return getattr(self, field), unit


def check_render(width: int, height: int, spp: int) -> None:
    """Refuse, before any work, a frame whose arrays do not fit the host's memory: a lower bound
    of the camera's rays (96 B a pixel), the primary results (24 B), the occlusion counts (8 B) and
    the work counts (16 B), plus one batch of AO rays with their owners."""
    from rtecl.outputs import check_host_memory

    pixels = width * height
    check_host_memory(pixels * (96 + 24 + 8 + 16) + min(pixels, PIXEL_BATCH) * spp * (32 + 8),
                      f"--width {width} --height {height}: a frame of {pixels:,} pixels")


def render_ao(scene: Scene, tracer: Tracer, camera: Camera, params: AOParams,
              progress: bool = False) -> RenderResult:
    """One primary ray per pixel, then ``params.spp`` cosine-weighted any-hit AO rays per hit;
    with each pixel's work counts summed over its rays."""
    start = time.perf_counter()
    primary = camera.rays()
    first = tracer.trace(primary)
    n = len(primary)
    occluded = np.zeros(n, np.int64)
    nodes, tris = first.nodes.astype(np.int64), first.tris.astype(np.int64)
    trace_s, total_ao = first.kernel_s, 0
    batches = range(0, n, PIXEL_BATCH)
    for s in tqdm(batches, desc="AO", unit="batch", disable=not progress, leave=False):
        pixels = np.arange(s, min(n, s + PIXEL_BATCH))
        rays, owner = ao_rays(scene, primary, first.t, first.prim, pixels, params)
        if len(rays):
            res = tracer.trace(rays, any_hit=True)
            occluded += np.bincount(owner[res.hit], minlength=n)
            # Weighted sums of whole numbers in float64 are exact below 2^53, so in any order.
            nodes += np.bincount(owner, weights=res.nodes, minlength=n).astype(np.int64)
            tris += np.bincount(owner, weights=res.tris, minlength=n).astype(np.int64)
            trace_s += res.kernel_s
            total_ao += len(rays)
    shape = (camera.height, camera.width)
    img = ao_image(occluded, first.hit, params).reshape(shape)
    return RenderResult(img, n, total_ao, trace_s, time.perf_counter() - start, nodes.reshape(shape),
                        tris.reshape(shape))


def render_diffuse(scene: Scene, tracer: Tracer, camera: Camera, params: DiffuseParams,
                   progress: bool = False) -> RenderResult:
    """One primary ray per pixel, then ``params.spp`` paths of ``params.depth`` diffuse bounces
    per hit, with a next-event ray at every vertex where the scene has emitters
    (rtecl.host.diffuse), vertex by vertex for a batch of pixels at a time: the image the
    engine's diffuse shaders give, bit for bit; with each pixel's work counts."""
    start = time.perf_counter()
    primary = camera.rays()
    first = tracer.trace(primary)
    n, spp, depth = len(primary), params.spp, params.depth
    lights = scene.lights is not None
    ids = PathIds(n, params, lights)
    escapes = np.zeros((n, depth + 1), np.int64)
    weight, lit = (np.zeros(ids.count), np.zeros(ids.count, bool)) if lights else (None, None)
    nodes, tris = first.nodes.astype(np.int64), first.tris.astype(np.int64)
    trace_s, traced = first.kernel_s, 0

    def trace(rays, any_hit, owner):
        nonlocal trace_s, traced
        res = tracer.trace(rays, any_hit=any_hit)
        trace_s += res.kernel_s
        traced += len(rays)
        nodes[:] += np.bincount(owner, weights=res.nodes, minlength=n).astype(np.int64)
        tris[:] += np.bincount(owner, weights=res.tris, minlength=n).astype(np.int64)
        return res

    step = max(1, PIXEL_BATCH // spp)
    for s in tqdm(range(0, n, step), desc="paths", unit="batch", disable=not progress, leave=False):
        pixels = np.arange(s, min(n, s + step))
        pixels = pixels[first.prim[pixels] >= 0]
        pix, paths = np.repeat(pixels, spp), np.tile(np.arange(spp), len(pixels))
        rays, t, prim = primary[pix], first.t[pix], first.prim[pix]  # vertex 0: the primary hits
        for v in range(depth + 1):
            if not len(pix):
                break
            normals = scene.normals(prim)
            if lights:
                shadow, w = light_rays(rays, t, normals, pix, paths, v, params, scene)
                lid = ids.light(pix, paths, v)
                weight[lid] = w
                lit[lid[~trace(shadow, True, pix).hit]] = True
            if v == depth:
                break
            bounce = bounce_rays(rays, t, prim, normals, pix, paths, v + 1, params, scene.diagonal)
            res = trace(bounce, False, pix)
            np.add.at(escapes[:, v + 1], pix[~res.hit], 1)
            if v + 1 == depth:  # still hitting after the last bounce: the ambient stand-in
                np.add.at(escapes[:, 0], pix[res.hit], 1)
            on = res.hit
            pix, paths, rays, t, prim = pix[on], paths[on], bounce[on], res.t[on], res.prim[on]
    shape = (camera.height, camera.width)
    if lights:
        img = lit_image(ids, weight, lit, scene.emission_of(first.prim), params)
    else:
        img = diffuse_image(escapes, first.hit, params)
    return RenderResult(img.reshape(shape), n, traced, trace_s, time.perf_counter() - start, nodes.reshape(shape),
                        tris.reshape(shape))
