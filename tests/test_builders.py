"""Builders of the B-KD tree and both BVHs: structure invariants, ordering, cache, errors.

Every structure is walked here by a plain Python reference on small generated scenes.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from rtecl import accel
from rtecl import layouts as L
from rtecl.accel import ACCELS, AccelImage, BuildParams, build, cache
from rtecl.errors import InputError
from rtecl.procedural import BUILTIN_SCENES
from rtecl.scene import Scene


def _scene(tris, name="test", prim_ids=None) -> Scene:
    tris = np.asarray(tris, np.float32)
    if prim_ids is None:
        # As if every other file triangle had been dropped: ids differ from rows.
        prim_ids = np.arange(len(tris), dtype=np.int32) * 2 + 1
    return Scene(name, f"builtin:{name}", tris, np.asarray(prim_ids, np.int32),
                 int(prim_ids.max()) + 1 if len(tris) else 0, 0)


def _random(n, seed=0):
    rng = np.random.default_rng(seed)
    centers = rng.uniform(-10, 10, (n, 1, 3))
    return _scene(centers + rng.normal(0, 0.5, (n, 3, 3)), f"random{n}")


def _grid(k=8):
    # Axis-aligned flat quads: every box has zero extent along z.
    x, y = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    p = np.stack([x.ravel(), y.ravel(), np.zeros(k * k)], axis=1)
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    tris = np.concatenate([np.stack([p, p + ex, p + ey], 1),
                           np.stack([p + ex, p + ex + ey, p + ey], 1)])
    return _scene(tris, "grid")


def _duplicates():
    # Many identical triangles (coinciding centroids) plus a few distinct ones.
    same = np.repeat([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], 40, axis=0)
    other = _random(7, seed=3).triangles
    return _scene(np.concatenate([same, other]), "duplicates")


def _tiny(n):
    return _scene(_random(n, seed=n).triangles, f"tiny{n}")


SCENES = {
    "random": lambda: _random(300),
    "grid": _grid,
    "duplicates": _duplicates,
    "one": lambda: _tiny(1),
    "two": lambda: _tiny(2),
    "three": lambda: _tiny(3),
}


@pytest.fixture(params=sorted(SCENES))
def scene(request):
    return SCENES[request.param]()


def _tri_box(rec):
    v = np.stack([rec["v0"], rec["v1"], rec["v2"]])
    return v.min(axis=0), v.max(axis=0)


def _inside(lo, hi, outer_lo, outer_hi):
    return bool(np.all(lo >= outer_lo) and np.all(hi <= outer_hi))


def _check_records(img: AccelImage, scene: Scene, visits: np.ndarray):
    """Triangle records: scene triangles, each once, all reached, met in leaf order."""
    tris = img.triangles
    assert np.array_equal(np.sort(tris["prim"]), np.sort(scene.prim_ids))
    row = {int(p): i for i, p in enumerate(scene.prim_ids)}
    for r in tris:
        t = scene.triangles[row[int(r["prim"])]]
        assert np.array_equal(np.stack([r["v0"], r["v1"], r["v2"]]), t)
    assert np.all(tris["pad1"] == 0) and np.all(tris["pad2"] == 0)
    assert np.all(visits >= 1)
    lo, hi = scene.bounds
    assert np.array_equal(img.header["lo"], lo) and np.array_equal(img.header["hi"], hi)
    assert img.header["node_count"] == len(img.nodes) == img.stats.nodes


def _walk_bkd(img):
    """DFS over the B-KD tree; returns visits per record, preorder node list, levels, leaf order."""
    visits = np.zeros(len(img.triangles), int)
    node_seen, leaf_order, levels = [], [], 0
    lo, hi = img.header["lo"].copy(), img.header["hi"].copy()
    stack = [(int(img.header["root"]), lo, hi, 1)]
    while stack:
        ref, elo, ehi, depth = stack.pop()
        levels = max(levels, depth)
        kind, index = int(L.NodeRef.kind(ref)), int(L.NodeRef.index(ref))
        if kind == L.NodeRef.TRIANGLE:
            visits[index] += 1
            leaf_order.append(index)
            # The effective box is the intersection of every ancestor's interval.
            assert _inside(*_tri_box(img.triangles[index]), elo, ehi)
            continue
        assert kind == L.NodeRef.INNER
        node = img.nodes[index]
        node_seen.append(index)
        axis = int(node["axis"])
        assert axis in (0, 1, 2) and node["pad"] == 0
        kids = []
        for c in range(2):
            b0, b1 = node["bounds"][2 * c], node["bounds"][2 * c + 1]
            assert elo[axis] <= b0 <= b1 <= ehi[axis]
            clo, chi = elo.copy(), ehi.copy()
            clo[axis], chi[axis] = b0, b1
            child = int(node["child"][c])
            if L.NodeRef.kind(child) == L.NodeRef.INNER:
                assert L.NodeRef.index(child) > index
            kids.append((child, clo, chi, depth + 1))
        stack.extend(reversed(kids))  # left subtree first
    return visits, node_seen, levels, leaf_order


def test_bkd_invariants(scene):
    img = ACCELS["bkd"](scene, BuildParams())
    visits, node_seen, levels, leaf_order = _walk_bkd(img)
    assert np.all(visits == 1)  # every record exactly once
    _check_records(img, scene, visits)
    assert node_seen == list(range(len(img.nodes)))  # depth-first preorder, root 0
    assert leaf_order == list(range(len(img.triangles)))
    assert img.header["max_depth"] == levels == img.stats.max_depth
    assert img.stats.leaves == scene.triangle_count == len(img.nodes) + 1
    if scene.triangle_count == 1:
        assert img.header["root"] == L.NodeRef.make_leaf(0)


def _visit_leaf(img, visits, leaf_ranges, first, count, boxes):
    """A BVH leaf met by a walk: count its records, check they lie in every box above it."""
    leaf_ranges.append((first, count))
    for t in range(first, first + count):
        visits[t] += 1
        for blo, bhi in boxes:
            assert _inside(*_tri_box(img.triangles[t]), blo, bhi)


def _walk_nbvh(img):
    visits = np.zeros(len(img.triangles), int)
    node_seen, leaf_ranges, levels = [], [], 0
    stack = [(0, [], 1)]
    while stack:
        i, path, depth = stack.pop()
        levels = max(levels, depth)
        node = img.nodes[i]
        node_seen.append(i)
        boxes = path + [(node["lo"], node["hi"])]
        for plo, phi in path:
            assert _inside(node["lo"], node["hi"], plo, phi)
        count, axis, index = int(node["meta"]) >> 2, int(node["meta"]) & 3, int(node["index"])
        if count:
            _visit_leaf(img, visits, leaf_ranges, index, count, boxes)
            continue
        assert axis in (0, 1, 2) and index > i
        stack.extend([(index + 1, boxes, depth + 1), (index, boxes, depth + 1)])
    return visits, node_seen, levels, leaf_ranges


def _check_leaf_ranges(leaf_ranges, n_tris, max_leaf_size):
    # Leaves met left to right cover the records in order, each range once.
    starts = [s for s, _ in leaf_ranges]
    assert starts == sorted(starts)
    assert sum(c for _, c in leaf_ranges) == n_tris
    assert all(1 <= c <= max_leaf_size for _, c in leaf_ranges)


@pytest.mark.parametrize("leaf", [1, 4])
def test_nbvh_invariants(scene, leaf):
    img = ACCELS["nbvh"](scene, BuildParams(max_leaf_size=leaf))
    visits, node_seen, levels, leaf_ranges = _walk_nbvh(img)
    _check_records(img, scene, visits)
    assert np.all(visits == 1)
    assert sorted(node_seen) == list(range(len(img.nodes)))  # every node reached once
    _check_leaf_ranges(leaf_ranges, scene.triangle_count, leaf)
    assert img.header["root"] == 0
    assert img.header["max_depth"] == levels == img.stats.max_depth
    assert img.stats.leaves == len(leaf_ranges)
    if scene.triangle_count >= 2:
        assert int(img.nodes[0]["meta"]) >> 2 == 0  # inner root, as the child BVH needs


def _walk_cbvh(img):
    visits = np.zeros(len(img.triangles), int)
    node_seen, leaf_ranges, levels = [], [], 0
    # Items: (ref, count, boxes, depth); leaves go on the stack too, so they are met in order.
    stack = [(0, 0, [(img.header["lo"], img.header["hi"])], 1)]
    while stack:
        i, count, path, depth = stack.pop()
        levels = max(levels, depth)
        if count:
            _visit_leaf(img, visits, leaf_ranges, i, count, path)
            continue
        node = img.nodes[i]
        node_seen.append(i)
        kids = []
        for c in range(2):
            lo, hi = node[f"lo{c}"], node[f"hi{c}"]
            count, ref = int(node[f"count{c}"]), int(node[f"ref{c}"])
            if count == 0 and ref == 0:  # the empty second child of a one-triangle scene
                assert len(img.triangles) == 1 and c == 1 and np.all(lo > hi)
                continue
            for plo, phi in path:
                assert _inside(lo, hi, plo, phi)
            if not count:
                assert ref > i
            kids.append((ref, count, path + [(lo, hi)], depth + 1))
        stack.extend(reversed(kids))
    return visits, node_seen, levels, leaf_ranges


def test_cbvh_invariants(scene):
    img = ACCELS["cbvh"](scene, BuildParams())
    visits, node_seen, levels, leaf_ranges = _walk_cbvh(img)
    _check_records(img, scene, visits)
    assert np.all(visits == 1)
    assert node_seen == list(range(len(img.nodes)))  # depth-first preorder, root 0
    _check_leaf_ranges(leaf_ranges, scene.triangle_count, img.params["max_leaf_size"])
    assert img.header["max_depth"] == levels == img.stats.max_depth
    assert img.stats.leaves == len(leaf_ranges)


def test_bvhs_share_one_tree(scene):
    # Both layouts walked on their own: the same leaves, left to right, at the same depth
    # (but for one triangle, which the child BVH holds in a root record of its own).
    n, c = ACCELS["nbvh"](scene, BuildParams()), ACCELS["cbvh"](scene, BuildParams())
    assert np.array_equal(n.triangles, c.triangles)
    _, _, n_levels, n_leaves = _walk_nbvh(n)
    _, _, c_levels, c_leaves = _walk_cbvh(c)
    assert n_leaves == c_leaves
    assert c_levels == (2 if scene.triangle_count == 1 else n_levels)


def test_nbvh_children_adjacent_in_pair_preorder():
    img = ACCELS["nbvh"](_random(300), BuildParams())
    # Pair preorder: a depth-first walk that allocates both children on visiting a node.
    nxt, stack = 1, [0]
    while stack:
        i = stack.pop()
        meta, index = int(img.nodes[i]["meta"]), int(img.nodes[i]["index"])
        if meta >> 2 == 0:
            assert index == nxt
            nxt += 2
            stack.extend([index + 1, index])
    assert nxt == len(img.nodes)


def _for(name, n):
    """A scene of about ``n`` triangles for structure ``name``: random triangles, or for a
    two-level structure a small forest of shared trees."""
    return BUILTIN_SCENES["foliage"](0.02) if name.endswith("2") else _random(n)


@pytest.mark.parametrize("name, cost", [("bkd", 38 / 8), ("nbvh", 31 / 8), ("cbvh", 31 / 8)])
def test_sah_cost_worked_out_by_hand(name, cost):
    # A twice, then B, in the plane z = 0; traversal costs 2, a triangle test 3. The root's box
    # is [0, 4] x [0, 1]: area 8, the unit of the cost. Both A's have one box, [0, 1]^2 (area
    # 2); B's own box is [3, 4] x [0, 0.5] (area 1).
    # BVH: the root (2 x 8), a leaf of both A's (3 x 2 triangles x area 2), B's leaf (3 x 1 x
    # area 1): 31 / 8. B-KD tree: its root splits along x and a node splits the two A's; a
    # child is charged with its parent's box cut along the split axis only, so B's leaf has
    # area 2, not 1: the root (2 x 8), the A node (2 x 2), three one-triangle leaves of area 2
    # (3 x 2 each): 38 / 8.
    a, b = [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[3, 0, 0], [4, 0, 0], [3, 0.5, 0]]
    img = ACCELS[name](_scene([a, a, b]), BuildParams(traversal_cost=2, intersection_cost=3))
    assert img.stats.sah_cost == pytest.approx(cost, rel=1e-12)


@pytest.mark.parametrize("name", sorted(ACCELS))
def test_build_deterministic_and_valid_with_two_bins(name):
    s = _for(name, 300)
    a, b = ACCELS[name](s, BuildParams()), ACCELS[name](s, BuildParams())
    assert np.array_equal(a.to_bytes(), b.to_bytes())
    coarse = ACCELS[name](s, BuildParams(bins=2))
    # The flat binary trees are walked here; the other layouts by tests/test_formats.py.
    walk = {"bkd": _walk_bkd, "nbvh": _walk_nbvh, "cbvh": _walk_cbvh}.get(name)
    if walk is not None:
        visits = walk(coarse)[0]
        assert np.all(visits == 1)
        _check_records(coarse, s, visits)


@pytest.mark.parametrize("vertex_layout", ["copies", "indexed"])
@pytest.mark.parametrize("name", sorted(ACCELS))
def test_save_load_round_trip(name, vertex_layout, tmp_path):
    img = ACCELS[name](_for(name, 100), BuildParams(vertex_layout=vertex_layout))
    assert img.vertex_layout.name.lower() == vertex_layout == img.params["vertex_layout"]
    img.save(tmp_path / "img.npz")
    back = AccelImage.load(tmp_path / "img.npz")
    assert np.array_equal(back.to_bytes(), img.to_bytes())
    assert back.stats == img.stats and back.params == img.params
    for f in ("nodes", "triangles", "vertices", "instances"):
        assert getattr(back, f).tobytes() == getattr(img, f).tobytes()


def test_build_cache_hit(tmp_path, monkeypatch):
    s = _random(200)
    first = build(s, "cbvh", cache_dir=tmp_path)
    path = cache.cache_path(s, "cbvh", BuildParams(), tmp_path)
    assert path.is_file() and path.parent == tmp_path / "builds"
    mtime = os.stat(path).st_mtime_ns

    def fail(*args, **kwargs):
        raise AssertionError("rebuilt although cached")

    monkeypatch.setitem(ACCELS, "cbvh", fail)
    second = build(s, "cbvh", cache_dir=tmp_path)
    assert np.array_equal(first.to_bytes(), second.to_bytes())
    assert second.stats == first.stats  # the original build_s is kept
    assert os.stat(path).st_mtime_ns == mtime
    assert not [p for p in path.parent.iterdir() if p.suffix == ".tmp"]


def test_cache_key_and_folder(tmp_path, monkeypatch):
    s = _random(20)
    monkeypatch.setenv("RTECL_CACHE", str(tmp_path / "env"))
    p = cache.cache_path(s, "bkd", BuildParams())
    assert p.parent == tmp_path / "env" / "builds"
    assert cache.cache_path(s, "bkd", BuildParams(bins=16)) != p
    assert cache.cache_path(s, "nbvh", BuildParams()) != p
    assert cache.cache_path(_random(21), "bkd", BuildParams()) != p
    assert cache.cache_path(s, "bkd", BuildParams(traversal_cost=1)) == p
    build(s, "bkd", progress=True)
    assert p.is_file()
    # A two-level image depends on the instances too: moving one changes its key only.
    import dataclasses

    from rtecl.scene import Instance

    forest = BUILTIN_SCENES["foliage"](0.02)
    inst = list(forest.instances)
    moved = inst[1].transform.copy()
    moved[0, 3] += 1.0
    inst[1] = Instance(inst[1].mesh, moved, inst[1].first, inst[1].count)
    other = dataclasses.replace(forest, instances=tuple(inst))
    assert cache.cache_path(forest, "bkd2", BuildParams(), two_level=True) != \
        cache.cache_path(other, "bkd2", BuildParams(), two_level=True)
    assert cache.cache_path(forest, "bkd", BuildParams()) == cache.cache_path(other, "bkd", BuildParams())


def test_corrupt_cache_file_is_rebuilt(tmp_path):
    s = _random(50)
    path = cache.cache_path(s, "nbvh", BuildParams(), tmp_path)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not an npz")
    img = build(s, "nbvh", cache_dir=tmp_path)
    assert np.array_equal(AccelImage.load(path).to_bytes(), img.to_bytes())


def test_unknown_accel():
    with pytest.raises(InputError, match="'octree'.*bkd, bkd16, nbvh, cbvh, bvh4, cwbvh.*bkd2, bkd162, nbvh2"):
        build(_random(5), "octree")


@pytest.mark.parametrize("field, value", [
    ("bins", 1), ("bins", 2.5), ("bins", None), ("max_leaf_size", 0), ("max_leaf_size", True),
    ("max_leaf_size", 17), ("vertex_layout", "shared"), ("split", "median"),
    ("traversal_cost", -1.0), ("intersection_cost", float("nan")), ("intersection_cost", 0),
])
def test_bad_params(field, value):
    with pytest.raises(InputError, match=field):
        BuildParams(**{field: value})


def test_params_documented():
    import dataclasses

    for f in dataclasses.fields(BuildParams):
        assert f.metadata["unit"] and f.metadata["help"]
    assert BuildParams().as_dict() == {"bins": 32, "max_leaf_size": None, "traversal_cost": 1.0,
                                       "intersection_cost": 1.0, "split": "sah", "vertex_layout": "copies"}


def test_empty_scene():
    empty = Scene("e", "builtin:e", np.zeros((0, 3, 3), np.float32), np.zeros(0, np.int32), 0, 0)
    with pytest.raises(InputError, match="scene e: no triangles"):
        accel.build(empty, "bkd")


def test_spatial_median_split_by_hand():
    """Five small triangles with centroids at x = 0, 1, 2, 3 and 10: a root of 5 triangles gets 5
    bins of width 2 over [0, 10]; centroids fall in bins 0, 0, 1, 1, 4. The spatial median puts
    the cut nearest 2.5 of the 5 bins on the left: after bin 1, so {0, 1, 2, 3} | {10}, along x,
    the longest centroid axis."""
    from rtecl.accel import sah

    xs = np.array([0.0, 1.0, 2.0, 3.0, 10.0])
    tris = np.zeros((5, 3, 3), np.float32)
    tris[:, :, 0] = xs[:, None] + np.array([-0.1, 0.1, 0.0])
    tris[:, 2, 1] = 0.1
    tree = sah.build_tree(tris, sah.CostModel(True, 1, 1.0, 1.0, split="spatial-median"), 32, processes=1)
    left, right = tree.left[0], tree.right[0]
    assert tree.axis[0] == 0
    assert (tree.count[left], tree.count[right]) == (4, 1)
    assert sorted(tree.order[tree.first[left]:tree.first[left] + 4]) == [0, 1, 2, 3]
