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


@pytest.mark.parametrize("packet", [2, 8, 16])
@pytest.mark.parametrize("accel", ("bkd", "nbvh", "cbvh"))
def test_packet_vectors_brute_force_exact(rt, accel, packet):
    # The binary structures clip a packet's rays as one vector of PACKET lanes (trav.h
    # PacketLanes): every width the tracer takes, against brute force.
    _exact(rt, TINY["soup300"](), accel, packet)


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


def _two_floors():
    # A at z = 0 and the smaller B at z = 1, their boxes centred alike in x and y: only z
    # separates them, so every structure's root splits along z with A first (lower).
    a = [[-1, -1, 0], [1, -1, 0], [0, 2, 0]]
    b = [[-0.5, -0.25, 1], [0.5, -0.25, 1], [0, 1.25, 1]]
    return Scene("floors", "test", np.array([a, b], np.float32), np.array([0, 1], np.int32), 2, 0)


def _ray(origin, direction, tmax=np.inf):
    return [*origin, 0.0, *direction, tmax]


@pytest.mark.parametrize("accel, packet, nodes, tris", [
    # Rays: 0 down through both at (0, 0); 1 down at (0.75, -0.75), outside B; 2 up from above;
    # 3 up through both; 4 down with tmax 0.5, short of both.
    # The B-KD tree is one node. Ray 0 meets B's interval (t = 1) first, and its hit drops A's
    # (t = 2). Ray 1 enters B's interval along z all the same, so it tests both triangles. The
    # scene box clips rays 2 and 4 away before the root.
    ("bkd", 1, [1, 1, 0, 1, 0], [1, 2, 0, 1, 0]),
    # The child BVH tests both children's boxes in its root: ray 1 misses B's.
    ("cbvh", 1, [1, 1, 0, 1, 0], [1, 1, 0, 1, 0]),
    # The node BVH counts the root and both leaf nodes where the root's box is entered: the
    # second leaf is visited with the root's interval cut to the hit, and only its own box test
    # drops it. Where the root's box is missed (rays 2 and 4), the root alone is counted.
    ("nbvh", 1, [3, 3, 1, 3, 1], [1, 1, 0, 1, 0]),
    # In packets of 4, rays 0 to 3 share one walk in the order of the packet's vote, so a ray
    # may meet the farther triangle first and test both; ray 4 walks alone, as before. B-KD:
    # rays 0 and 1 go down, 3 up (2 is clipped away): B's side first, so ray 3 hits B (t = 2)
    # before A (t = 1).
    ("bkd", 4, [1, 1, 0, 1, 0], [1, 2, 0, 2, 0]),
    # Child BVH: only rays entering both children vote, 0 for B and 3 for A: a tie, A first,
    # so ray 0 hits A (t = 2) before B (t = 1).
    ("cbvh", 4, [1, 1, 0, 1, 0], [2, 1, 0, 1, 0]),
    # Node BVH: every ray active at the root votes, ray 2 before its box test drops it: two
    # down, two up, a tie: A first, as for the child BVH.
    ("nbvh", 4, [3, 3, 1, 3, 1], [2, 1, 0, 1, 0]),
])
def test_work_counters_worked_out_by_hand(rt, accel, packet, nodes, tris):
    rays = np.array([_ray((0, 0, 2), (0, 0, -1)), _ray((0.75, -0.75, 2), (0, 0, -1)),
                     _ray((0.75, -0.75, 2), (0, 0, 1)), _ray((0, 0, -1), (0, 0, 1)),
                     _ray((0, 0, 2), (0, 0, -1), tmax=0.5)], np.float32)
    res = Tracer(build(_two_floors(), accel), rt, packet=packet).trace(rays)
    assert list(res.prim) == [1, 0, -1, 0, -1] and list(res.t[res.hit]) == [1.0, 2.0, 1.0]
    assert list(res.nodes) == nodes and list(res.tris) == tris


def test_stack_overflow_is_reported(rt):
    sc = soup(2000, 4)
    rays = random_rays(200, -1.2, 1.2, np.random.default_rng(1))
    with pytest.raises(StackOverflowError, match=r"ray \d+: traversal stack overflow \(1 entries; .* levels deep\)"):
        Tracer(build(sc, "bkd"), rt, stack_size=1).trace(rays)


@pytest.mark.parametrize("accel", ["bvh4", "cwbvh"])
def test_any_hit_stack_holds_a_frame_per_node(rt, accel):
    """The wide structures' any-hit walk keeps a frame per node with children left (wide.h):
    a stack of the tree's depth never overflows where the children's entries could fill it up
    to (width - 1) x depth, and one frame overflows as soon as a node leaves a child."""
    sc = soup(2000, 4)
    rays = random_rays(2000, -1.2, 1.2, np.random.default_rng(1))
    img = build(sc, accel)
    depth = int(img.header["max_depth"])
    res = Tracer(img, rt, stack_size=depth).trace(rays, any_hit=True)
    np.testing.assert_array_equal(res.hit, brute_force(sc, rays)[1] >= 0)
    overflow = r"ray \d+: traversal stack overflow \(1 frames; .* levels deep\)"
    with pytest.raises(StackOverflowError, match=overflow):
        Tracer(img, rt, stack_size=1).trace(rays, any_hit=True)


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


@pytest.mark.parametrize("accel", ("bkd", "bkd16", "nbvh"))
def test_spatial_median_split_brute_force_exact(rt, accel):
    _exact(rt, TINY["soup300"](), accel, 4, BuildParams(split="spatial-median"))
