"""The compact and wide node formats (bkd16, bvh4, cwbvh) and the vertex layouts, checked
structurally by plain Python walks of their records, and the conservative 8-bit grids by hand."""

from __future__ import annotations

import numpy as np
import pytest

from rtecl import layouts as L
from rtecl.accel import ACCELS, BuildParams, build, quantize
from rtecl.accel.bkd import compress, decoded_bounds
from rtecl.accel.sah import CostModel, build_tree
from rtecl.accel.wide import INNER, LEAF, collapse
from rtecl.errors import InputError
from rtecl.procedural import BUILTIN_SCENES
from rtecl.scene import Instance, Scene

from test_builders import SCENES


@pytest.fixture(params=sorted(SCENES))
def scene(request):
    return SCENES[request.param]()


def test_grid_worked_out_by_hand():
    # Intervals [1.3, 1.7] and [1.0, 2.0]: base 1.0 (its low 10 bits are zero already); the step
    # must reach 2.0 from 1.0 in 255 steps: 2^-8 * 255 < 1 <= 2^-7 * 255, so 2^-7 (exponent 120).
    # 1.3 rounds down to q = floor(0.3 * 128) = 38 (1.296875), 1.7 up to ceil(0.7 * 128) = 90
    # (1.703125); 1.0 and 2.0 are grid points 0 and 128.
    node = np.zeros(1, L.BKD_NODE)
    node["bounds"] = [1.3, 1.7, 1.0, 2.0]
    node["axis"], node["child"] = 2, [7, 9]
    out = compress(node)[0]
    assert L.Bkd16Frame.base(out["frame"]) == 1.0 and L.Bkd16Frame.axis(out["frame"]) == 2
    assert L.Bkd16Frame.exponent(out["frame"]) == 120 and L.grid_step(120) == 2.0 ** -7
    assert list(out["q"]) == [38, 90, 0, 128] and list(out["child"]) == [7, 9]
    np.testing.assert_array_equal(decoded_bounds(out[None])[0], [1.296875, 1.703125, 1.0, 2.0])


def test_truncated_base_rounds_down_on_both_signs():
    x = np.array([1.0, 1.0 + 2.0 ** -20, -1.0 - 2.0 ** -20, -0.0, 3e-39], np.float32)
    b = quantize.truncated_base(x)
    assert np.all(b <= x) and not np.any(b.view(np.uint32) & 0x3FF)
    assert b[0] == 1.0 and b[1] == 1.0 and b[2] < -1.0 and b[2] > -1.0 - 2.0 ** -12


def test_grids_are_conservative_and_tight():
    rng = np.random.default_rng(2)
    scale = 10.0 ** rng.uniform(-6, 3, (5000, 1))
    centre = rng.uniform(-1e3, 1e3, (5000, 1))
    lo = (centre + rng.uniform(-1, 1, (5000, 2)) * scale).astype(np.float32)
    hi = (lo + rng.uniform(0, 1, (5000, 2)) * scale).astype(np.float32)
    base = quantize.truncated_base(lo.min(axis=1))
    e = quantize.exponents(base, hi.max(axis=1))
    step = L.grid_step(e)[:, None]
    ql, qh = quantize.round_down(base[:, None], e[:, None], lo), quantize.round_up(base[:, None], e[:, None], hi)
    dl, dh = L.grid_point(base[:, None], ql, step), L.grid_point(base[:, None], qh, step)
    assert np.all(dl <= lo) and np.all(dh >= hi)
    # Tight: the next grid point inward no longer contains the interval; the exponent below
    # does not reach the top.
    inward_lo = ql < 255
    assert np.all(L.grid_point(base[:, None], ql + 1, step)[inward_lo] > lo[inward_lo])
    inward_hi = qh > 0
    assert np.all(L.grid_point(base[:, None], qh.astype(np.int64) - 1, step)[inward_hi] < hi[inward_hi])
    smaller = e > 1
    assert np.all(L.grid_point(base, 255, L.grid_step(e - 1))[smaller] < hi.max(axis=1)[smaller])


def test_bkd16_is_the_bkd_tree_with_wider_intervals(scene):
    a, b = ACCELS["bkd"](scene, BuildParams()), ACCELS["bkd16"](scene, BuildParams())
    assert b.nodes.dtype.itemsize == 16 and len(a.nodes) == len(b.nodes)
    np.testing.assert_array_equal(a.nodes["child"], b.nodes["child"])
    np.testing.assert_array_equal(a.nodes["axis"], L.Bkd16Frame.axis(b.nodes["frame"]))
    assert a.triangles.tobytes() == b.triangles.tobytes() and a.header["root"] == b.header["root"]
    exact, dec = a.nodes["bounds"], decoded_bounds(b.nodes)
    assert np.all(dec[:, 0::2] <= exact[:, 0::2]) and np.all(dec[:, 1::2] >= exact[:, 1::2])
    # No looser than one grid step on either side.
    step = L.grid_step(L.Bkd16Frame.exponent(b.nodes["frame"]))[:, None]
    assert np.all(exact - dec <= step) and np.all(dec - exact <= step)


def _slots(img, i):
    """The children of wide node i as (kind, lo, hi, node or (first, count) or instance)."""
    n = img.nodes[i]
    out = []
    if img.layout == L.Layout.BVH4:
        for c in range(4):
            ref, lo, hi = int(n["child"][c]), n["lo"][:, c], n["hi"][:, c]
            kind = int(L.NodeRef.kind(ref))
            if kind == L.NodeRef.INNER and ref == 0:
                assert np.all(lo == np.inf) and np.all(hi == np.inf)  # an empty slot
            elif kind == L.NodeRef.INNER:
                out.append(("inner", lo, hi, int(L.NodeRef.index(ref))))
            elif kind == L.NodeRef.INSTANCE:
                out.append(("instance", lo, hi, int(L.NodeRef.index(ref))))
            else:
                out.append(("tris", lo, hi, tuple(int(x) for x in L.NodeRef.leaf_range(ref))))
        return out
    step = L.grid_step(n["e"])
    rank = 0
    for c in range(8):
        inner = bool(n["imask"] >> c & 1)
        kind = int(L.CwbvhMeta.kind(n["meta"][c], inner))
        lo = L.grid_point(n["p"], n["qlo"][:, c], step)
        hi = L.grid_point(n["p"], n["qhi"][:, c], step)
        meta = n["meta"][c]
        if kind == L.CwbvhMeta.INNER:
            assert meta == (0b001 << 5 | (24 + c))
            out.append(("inner", lo, hi, int(n["child_base"]) + rank))
            rank += 1
        elif kind == L.CwbvhMeta.INSTANCE:
            out.append(("instance", lo, hi, int(n["tri_base"] + L.CwbvhMeta.offset(meta))))
        elif kind == L.CwbvhMeta.TRIANGLES:
            out.append(("tris", lo, hi, (int(n["tri_base"] + L.CwbvhMeta.offset(meta)), int(L.CwbvhMeta.count(meta)))))
    return out


def _walk_wide(img, root=0):
    """Every triangle record reached from ``root`` with the boxes above it; checks each child box
    holds its triangles (decoded, for cwbvh) and each node's children's layout rules."""
    seen, stack, nodes, leaves = [], [(root, [])], [], 0
    tris = img.triangle_vertices()
    while stack:
        i, boxes = stack.pop()
        nodes.append(i)
        kids = _slots(img, i)
        assert kids, f"node {i} has no children"
        inner = [t for k, _, _, t in kids if k == "inner"]
        kinds = {k for k, *_ in kids if k != "inner"}
        if img.layout == L.Layout.CWBVH:
            assert inner == list(range(inner[0], inner[0] + len(inner))) if inner else True
            assert len(kinds) <= 1  # one base serves a node's leaves
            ranges = sorted(t for k, _, _, t in kids if k == "tris")
            assert all(c <= 3 for _, c in ranges)
            assert all(a[0] + a[1] == b[0] for a, b in zip(ranges, ranges[1:]))
        leaves += sum(k != "inner" for k, *_ in kids)
        for kind, lo, hi, target in kids:
            here = boxes + [(lo, hi)]
            if kind == "inner":
                assert target > i
                stack.append((target, here))
            elif kind == "tris":
                for t in range(target[0], target[0] + target[1]):
                    seen.append(t)
                    tlo, thi = tris[t].min(axis=0), tris[t].max(axis=0)
                    assert all(np.all(tlo >= blo) and np.all(thi <= bhi) for blo, bhi in here)
            else:
                seen.append(("instance", target))
    return seen, nodes, leaves


@pytest.mark.parametrize("accel", ["bvh4", "cwbvh"])
def test_wide_trees_reach_every_triangle_once_inside_every_box(scene, accel):
    img = ACCELS[accel](scene, BuildParams())
    seen, nodes, leaves = _walk_wide(img)
    assert sorted(seen) == list(range(scene.triangle_count))
    assert sorted(nodes) == list(range(len(img.nodes)))
    assert img.stats.leaves == leaves and img.stats.nodes == len(img.nodes)
    assert img.header["max_depth"] == img.stats.max_depth >= 2
    assert np.array_equal(np.sort(img.triangles["prim"]), np.sort(scene.prim_ids))


def test_collapse_fills_nodes_greedily_by_area():
    tris = SCENES["random"]().triangles
    tree = build_tree(tris, CostModel(False, 4, 1.0, 1.0), 32)
    for width in (4, 8):
        wt = collapse(tree, width)
        filled = (wt.kind != 0).sum(axis=1)
        # A node stops short of W children only when every child is a leaf.
        assert np.all((filled == width) | ~(wt.kind == INNER).any(axis=1))
        # The leaves are the binary tree's, each once, and the tree got shallower.
        assert sorted(wt.leaf[wt.kind == LEAF]) == sorted(np.flatnonzero(tree.is_leaf))
        assert wt.levels() < tree.levels


def test_cwbvh_leaf_size_is_range_checked():
    s = SCENES["random"]()
    assert ACCELS["cwbvh"](s, BuildParams()).params["max_leaf_size"] == 3
    assert ACCELS["bvh4"](s, BuildParams(max_leaf_size=16)).params["max_leaf_size"] == 16
    with pytest.raises(InputError, match=r"max_leaf_size: cwbvh leaves hold 1 to 3 triangles .*got 4"):
        build(s, "cwbvh", BuildParams(max_leaf_size=4))


@pytest.mark.parametrize("accel", ["bkd16", "bvh4", "cwbvh", "nbvh"])
def test_indexed_vertices_are_the_copies_shared(accel):
    sc = BUILTIN_SCENES["room"](0.01)
    a = build(sc, accel)
    b = build(sc, accel, BuildParams(vertex_layout="indexed"))
    assert b.vertex_layout == L.VertexLayout.INDEXED and b.triangles.dtype == L.TRI_INDEX
    assert a.nodes.tobytes() == b.nodes.tobytes()
    assert a.triangle_vertices().tobytes() == b.triangle_vertices().tobytes()
    np.testing.assert_array_equal(a.triangles["prim"], b.triangles["prim"])
    bits = b.vertices["p"].view(np.uint32)
    assert len(np.unique(bits, axis=0)) == len(bits) < 3 * len(b.triangles) / 2  # shared, each once
    first_use = np.unique(b.triangles["v"].reshape(-1), return_index=True)[1]
    assert np.all(np.diff(first_use) > 0)  # numbered in order of first use
    h = b.header
    assert h["vert_count"] == len(b.vertices) and h["vert_offset"] % 64 == 0
    assert h["vert_offset"] >= h["tri_offset"] + 16 * len(b.triangles) and h["inst_offset"] >= h["vert_offset"] + 16 * len(b.vertices)
    assert b.nbytes < a.nbytes


def _forest():
    return BUILTIN_SCENES["foliage"](0.05)


@pytest.mark.parametrize("accel", ["bkd162", "nbvh2", "cbvh2", "bvh42", "cwbvh2"])
def test_two_level_images_share_bottom_trees(accel):
    sc = _forest()
    img = build(sc, accel)
    assert len(img.instances) == 40 and len(img.triangles) < sc.triangle_count / 5
    assert img.params["two_level"] is True
    if img.layout in (L.Layout.BVH4, L.Layout.CWBVH):
        seen, nodes, _ = _walk_wide(img)
        insts = [t for t in seen if isinstance(t, tuple)]
        assert sorted(i for _, i in insts) == list(range(40))
        for r in np.unique(img.instances["root"]):
            nodes += _walk_wide(img, int(L.NodeRef.index(r)))[1]
        assert sorted(set(nodes)) == list(range(len(img.nodes)))


def test_two_level_refuses_scenes_without_shared_meshes():
    with pytest.raises(InputError, match=r"scene tiny: two-level bvh4 needs a mesh placed by 2 or more instances"):
        build(BUILTIN_SCENES["tiny"](), "bvh42")


def test_two_level_refuses_a_singular_transform():
    sc = _forest()
    flat = np.diag([1.0, 0.0, 1.0, 1.0])
    bad = list(sc.instances)
    bad[3] = Instance(bad[3].mesh, flat, bad[3].first, bad[3].count)
    sc = Scene(sc.name, sc.source, sc.triangles, sc.prim_ids, sc.input_triangles, sc.dropped_degenerate,
               tuple(bad), sc.objects)
    with pytest.raises(InputError, match=r"instance 3 of mesh .* singular transform \(determinant 0"):
        build(sc, "cwbvh2")
