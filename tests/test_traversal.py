"""Functional traversal against independent references: numpy brute force (exactly) and Embree."""

import numpy as np
import pytest

from rtecl.accel import BuildParams, build
from rtecl.camera import camera_for
from rtecl.errors import InputError
from rtecl.procedural import BUILTIN_SCENES
from rtecl.reference import brute_force
from rtecl.scene import Scene
from rtecl.trace import StackOverflowError, Tracer, validate_rays

from raygen import random_rays

ACCELS = ("bkd", "bkd16", "nbvh", "cbvh", "bvh4", "cwbvh")


def soup(n, seed, spread=0.15):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-1, 1, (n, 1, 3))
    tri = (c + rng.normal(0, spread, (n, 3, 3))).astype(np.float32)
    # Non-contiguous file indices, as after dropping degenerate triangles.
    return Scene("soup", "test", tri, (np.arange(n) * 3 + 1).astype(np.int32), 3 * n + 1, 0)


TINY = {
    "soup300": lambda: soup(300, 1),
    "soup2": lambda: soup(2, 2, 0.5),
    "tiny": lambda: BUILTIN_SCENES["tiny"](),
    "cube": lambda: BUILTIN_SCENES["cube"](),
}


def _exact(rt, sc, accel, packet, params=None):
    """Closest and any hits of random rays (some short, some starting late) equal brute force."""
    lo, hi = sc.bounds
    rng = np.random.default_rng(7)
    rays = random_rays(3000, lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), rng)
    rays[::3, 7] = 0.05 + rng.uniform(0, 1.0, len(rays[::3])) * np.linalg.norm(hi - lo)
    rays[1::5, 3] = 0.05
    t, p, u, v = brute_force(sc, rays)
    tracer = Tracer(build(sc, accel, params), rt, packet=packet)
    res = tracer.trace(rays)
    assert (p >= 0).any()
    np.testing.assert_array_equal(res.prim, p)
    np.testing.assert_array_equal(res.t, t)
    np.testing.assert_array_equal(res.u, u)
    np.testing.assert_array_equal(res.v, v)
    np.testing.assert_array_equal(tracer.trace(rays, any_hit=True).hit, p >= 0)


@pytest.mark.parametrize("packet", [1, 4])
@pytest.mark.parametrize("accel", ACCELS)
@pytest.mark.parametrize("name", sorted(TINY))
def test_brute_force_exact(rt, name, accel, packet):
    _exact(rt, TINY[name](), accel, packet)


@pytest.mark.parametrize("packet", [1, 4])
@pytest.mark.parametrize("accel", ACCELS)
def test_indexed_vertices_brute_force_exact(rt, accel, packet):
    _exact(rt, TINY["soup300"](), accel, packet, BuildParams(vertex_layout="indexed"))


def _embree(scene, rays):
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    es = rtcs.EmbreeScene()
    TriangleMesh(es, scene.triangles)
    # embreex has no per-ray tnear: start the rays at tmin instead.
    o = rays[:, 0:3] + rays[:, 4:7] * rays[:, 3:4]
    out = es.run(o, rays[:, 4:7].copy(), dists=(rays[:, 7] - rays[:, 3]).astype(np.float32), output=1)
    prim = out["primID"].astype(np.int64)
    hit = prim >= 0
    t = np.where(hit, out["tfar"] + rays[:, 3], np.inf)
    return t, np.where(hit, scene.prim_ids[np.maximum(prim, 0)], -1)


@pytest.fixture(scope="module")
def room_scene():
    sc = BUILTIN_SCENES["room"](0.3)
    assert sc.triangle_count >= 50_000
    return sc


@pytest.fixture(scope="module")
def room_rays(room_scene):
    """100k rays: a 224x224 camera view plus random rays from inside the room."""
    import dataclasses

    cam = dataclasses.replace(camera_for(room_scene), width=224, height=224)
    prim = cam.rays()
    lo, hi = room_scene.bounds
    rng = np.random.default_rng(3)
    inner = random_rays(100_000 - len(prim), lo + 0.02 * (hi - lo), hi - 0.02 * (hi - lo), rng)
    return np.concatenate([prim, inner])


@pytest.mark.parametrize("accel", ACCELS)
def test_matches_embree(rt, room_scene, room_rays, accel):
    rays = room_rays
    et, ep = _embree(room_scene, rays)
    res = Tracer(build(room_scene, accel), rt).trace(rays)
    hit_agree = np.mean(res.hit == (ep >= 0))
    assert hit_agree >= 0.9999, f"hit/miss agree on {hit_agree:.6f}"
    both = res.hit & (ep >= 0)
    rel = np.abs(res.t[both] - et[both]) / np.maximum(et[both], 1e-30)
    assert np.quantile(rel, 0.9999) <= 1e-4 and np.mean(rel <= 1e-4) >= 0.9999
    differ = both & (res.prim != ep)
    same_t = np.abs(res.t - et) <= 1e-4 * np.maximum(np.abs(et), 1e-30)
    assert np.all(same_t[differ]), f"{int((differ & ~same_t).sum())} rays hit other triangles at other t"


@pytest.mark.parametrize("accel", ACCELS)
def test_any_hit_agrees_with_closest(rt, room_scene, room_rays, accel):
    rays = room_rays[::4].copy()
    rays[:, 7] = 0.1 * room_scene.diagonal
    tracer = Tracer(build(room_scene, accel), rt)
    closest = tracer.trace(rays)
    anyhit = tracer.trace(rays, any_hit=True)
    np.testing.assert_array_equal(anyhit.hit, closest.hit)
    # Any hit stops early: it never does more work than closest hit.
    assert anyhit.nodes.sum() <= closest.nodes.sum()


@pytest.mark.parametrize("accel", ACCELS)
def test_watertight_sphere(rt, accel):
    """Rays through every vertex and every edge of a closed sphere, from inside and outside."""
    sc = BUILTIN_SCENES["sphere"]()
    tri = sc.triangles.astype(np.float64)
    verts = tri.reshape(-1, 3)
    mids = ((tri + np.roll(tri, 1, axis=1)) / 2).reshape(-1, 3)
    targets = np.concatenate([verts, mids])
    center = tri.reshape(-1, 3).mean(axis=0)
    rng = np.random.default_rng(5)
    rays = []
    for origin in (center, center + rng.uniform(-0.2, 0.2, 3) * sc.diagonal):
        d = targets - origin
        r = np.zeros((len(d), 8), np.float32)
        r[:, 0:3] = origin
        r[:, 4:7] = d / np.linalg.norm(d, axis=1, keepdims=True)
        r[:, 7] = np.inf
        rays.append(r)
    outside = center + 2.0 * sc.diagonal * rng.normal(size=(len(targets), 3))
    d = targets - outside
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # From outside only targets seen at a steep enough angle: a grazing ray of a convex mesh
    # misses it legitimately once its direction is rounded to float32.
    normal = (targets - center) / np.linalg.norm(targets - center, axis=1, keepdims=True)
    facing = -np.sum(d * normal, axis=1) > 0.2
    r = np.zeros((int(facing.sum()), 8), np.float32)
    r[:, 0:3] = outside[facing]
    r[:, 4:7] = d[facing]
    r[:, 7] = np.inf
    rays.append(r)
    rays = np.concatenate(rays)
    res = Tracer(build(sc, accel), rt).trace(rays)
    assert res.hit.all(), f"{int((~res.hit).sum())} of {len(rays)} rays leaked through the sphere"


def test_counters_count_work(rt):
    sc = soup(300, 1)
    rays = random_rays(500, -1.2, 1.2, np.random.default_rng(1))
    res = Tracer(build(sc, "bkd"), rt).trace(rays)
    assert (res.nodes > 0).all() and (res.tris[res.hit] > 0).all()


def test_stack_overflow_is_reported(rt):
    sc = soup(2000, 4)
    rays = random_rays(200, -1.2, 1.2, np.random.default_rng(1))
    with pytest.raises(StackOverflowError, match=r"ray \d+: traversal stack overflow \(1 entries; .* levels deep\)"):
        Tracer(build(sc, "bkd"), rt, stack_size=1).trace(rays)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda r: r[:, :7], r"shape \(N, 8\)"),
        (lambda r: r.astype(np.float64), "dtype float32"),
        (lambda r: r.__setitem__((3, 1), np.nan) or r, "ray 3 has a NaN"),
        (lambda r: r.__setitem__((2, 0), np.inf) or r, "ray 2 has a NaN or infinite"),
        (lambda r: r.__setitem__((4, slice(4, 7)), 0) or r, "ray 4 has a zero direction"),
        (lambda r: r.__setitem__((5, 3), 2.0) or r.__setitem__((5, 7), 1.0) or r, "ray 5 has tmin=2.0"),
    ],
)
def test_bad_rays(mutate, message):
    rays = random_rays(10, -1, 1, np.random.default_rng(0))
    with pytest.raises(InputError, match=message):
        validate_rays(mutate(rays.copy()))
