"""Treelet cuts: a hand-worked tree, the one-unit-at-a-time reference on real trees, and the
partition's invariants (exact cover, budget, connected pieces, the same tree after re-layout)."""

import sys
from pathlib import Path

import numpy as np
import pytest

from rtecl import layouts as L
from rtecl.accel import build, topology
from rtecl.accel.treelet_cuts import Units, cut, first_fit, greedy_lists, top_down, units_of
from rtecl.accel.treelets import PARTITIONS, partition
from rtecl.errors import InputError
from rtecl.procedural import BUILTIN_SCENES

sys.path.insert(0, str(Path(__file__).parent))
import treelet_reference  # noqa: E402

ALL = ["bkd", "bkd16", "nbvh", "cbvh", "bvh4", "cwbvh"]


def _hand_tree():
    # 0 -> (1, 2), 1 -> (3, 4), 2 -> (5, 6); one 32 B node each; visit probabilities below.
    parent = np.array([-1, 0, 0, 1, 1, 2, 2])
    p = np.array([1.0, 0.6, 0.5, 0.3, 0.3, 0.05, 0.05])
    children = np.array([[1, 2], [3, 4], [5, 6]] + [[-1, -1]] * 4)
    return Units(np.arange(7), parent, p, np.full(7, 32), children)


def test_cost_cut_worked_out_by_hand():
    units, budget = _hand_tree(), 96  # three nodes per treelet
    # Charge 0.5. A leaf alone: C = p + 0.5, so C3 = C4 = 0.8, C5 = C6 = 0.55.
    # Unit 1, list [1, 3, 4]: {1} costs 0.6 + 0.5 + 0.8 + 0.8 = 2.7, {1, 3} 2.7 - 0.8 = 1.9,
    # {1, 3, 4} 1.1: C1 = 1.1 with all three. Unit 2, [2, 5, 6]: 2.1, 1.55, 1.0: C2 = 1.0.
    # Unit 0, list [0, 1, 2] (the largest areas): {0} costs 1 + 0.5 + C1 + C2 = 3.6; adding 1
    # replaces C1 by C3 + C4: 3.6 + 1.6 - 1.1 = 4.1; adding 2 replaces C2 by C5 + C6: 4.2.
    # So C0 = 3.6 with the root alone: treelets {0}, {1, 3, 4}, {2, 5, 6}.
    lists = greedy_lists(units, budget, 0.5)
    np.testing.assert_allclose(lists.cost[:3], [3.6, 1.1, 1.0])
    assert list(lists.take[:3]) == [1, 3, 3]
    assert list(cut(units, budget, 0.5)) == [0, 1, 2, 1, 1, 2, 2]
    # The greedy cut fills the root's treelet with the three largest and leaves four of one node.
    assert list(cut(units, budget, 0.5, greedy=True)) == [0, 0, 0, 1, 2, 3, 4]
    # Charge 0.1: C3 = C4 = 0.4, C5 = C6 = 0.15, C1 = 0.7, C2 = 0.6; the root: {0} 2.4,
    # {0, 1} 2.4 + 0.8 - 0.7 = 2.5, {0, 1, 2} 2.5 + 0.3 - 0.6 = 2.2: the cheap cut is the greedy one.
    assert list(cut(units, budget, 0.1)) == [0, 0, 0, 1, 2, 3, 4]


def test_first_fit_by_hand():
    # Budget 8: 5 opens bin 0, 3 fills it; 4 opens bin 1, 2 joins it (6); 6 opens bin 2; 1 goes
    # to the first bin with room, bin 1 (7).
    assert list(first_fit(np.array([5, 3, 4, 2, 6, 1]), 8)) == [0, 0, 1, 1, 2, 1]


@pytest.mark.parametrize("accel", ALL)
@pytest.mark.parametrize("budget", [64, 512, 4096])
@pytest.mark.parametrize("charge", [0.0, 0.01])
def test_cuts_equal_the_one_unit_at_a_time_reference(accel, budget, charge):
    img = build(BUILTIN_SCENES["room"](0.005), accel)
    budget = _budget(img, budget)
    units = units_of(topology.node_tree(img), img.nodes.dtype.itemsize)
    lists = greedy_lists(units, budget, charge)
    assert list(top_down(units, lists, lists.length)) == treelet_reference.top_down(units, budget)
    costs, best = treelet_reference.cheapest(units, budget, charge)
    # The cheapest costs agree to rounding (the reference sums each frontier afresh), and the
    # size we chose is a cheapest one; where the cheapest is clear of the next by more than
    # rounding, it is the reference's first cheapest.
    np.testing.assert_allclose(lists.cost, best, rtol=1e-12, atol=1e-15)
    chosen = np.array([costs[u][k - 1] for u, k in enumerate(lists.take)])
    np.testing.assert_allclose(chosen, best, rtol=1e-12, atol=1e-15)
    clear = [u for u, c in enumerate(costs) if sum(abs(x - best[u]) <= 1e-12 * abs(best[u]) for x in c) == 1]
    assert len(clear) > 0.9 * len(costs)
    assert all(lists.take[u] == int(np.argmin(costs[u])) + 1 for u in clear)
    assert list(cut(units, budget, charge)) == treelet_reference.top_down(units, budget, lists.take)


def _budget(img, budget):
    """``budget``, or the largest node group where that is more (a treelet holds one at least)."""
    return max(budget, int(units_of(topology.node_tree(img), img.nodes.dtype.itemsize).bytes.max()))


def _child_slots(img):
    """Child node index in each of a node's slots (-1: none), read from the records as the
    kernels read them."""
    nodes, n = img.nodes, len(img.nodes)
    out = np.full((n, L.MAX_CHILDREN[img.layout]), -1, np.int64)
    if img.layout in (L.Layout.BKD, L.Layout.BKD16, L.Layout.BVH4):
        for c in range(out.shape[1]):
            ref = nodes["child"][:, c]
            inner = (L.NodeRef.kind(ref) == L.NodeRef.INNER) & (ref != 0)  # bvh4: 0 is an empty slot
            out[inner, c] = L.NodeRef.index(ref[inner])
    elif img.layout == L.Layout.CWBVH:
        for c in range(8):
            inner = (nodes["imask"] >> c) & 1 == 1
            below = np.array([bin(int(m) & ((1 << c) - 1)).count("1") for m in nodes["imask"]])
            out[inner, c] = (nodes["child_base"] + below)[inner]
    elif img.layout == L.Layout.CBVH:
        for c in range(2):
            inner = (nodes[f"count{c}"] == 0) & (nodes[f"ref{c}"] != 0)
            out[inner, c] = nodes[f"ref{c}"][inner]
    else:
        inner = L.NbvhMeta.is_inner(nodes["meta"])
        out[inner, 0] = nodes["index"][inner]
        out[inner, 1] = nodes["index"][inner] + 1
    return out


def _same_tree(a, b):
    """``b`` is ``a`` with its nodes permuted and every node index rewritten: walk both from
    the roots in step, slot by slot, and compare the records through the permutation."""
    ka, kb = _child_slots(a), _child_slots(b)
    n = len(a.nodes)
    perm = np.full(n, -1, np.int64)
    roots_a = [0] + [int(L.NodeRef.index(r)) for r in a.instances["root"]]
    roots_b = [0] + [int(L.NodeRef.index(r)) for r in b.instances["root"]]
    todo = list(zip(roots_a, roots_b))
    while todo:
        i, j = todo.pop()
        if perm[i] >= 0:
            assert perm[i] == j
            continue
        perm[i] = j
        for s in range(ka.shape[1]):
            assert (ka[i, s] < 0) == (kb[j, s] < 0)
            if ka[i, s] >= 0:
                todo.append((ka[i, s], kb[j, s]))
    assert sorted(perm) == list(range(n))  # every node once: a permutation
    inverse = np.argsort(perm)
    remapped = topology.REMAPPERS[a.layout](a.nodes.copy(), perm)[inverse]
    assert remapped.tobytes() == b.nodes.tobytes()


@pytest.mark.parametrize("accel", ALL)
@pytest.mark.parametrize("budget", [64, 1024, 32768])
@pytest.mark.parametrize("method", PARTITIONS)
def test_partition_covers_fits_and_connects(accel, budget, method):
    img = build(BUILTIN_SCENES["room"](0.02), accel)
    budget = _budget(img, budget)
    relaid, tl = partition(img, budget, method)
    n = len(relaid.nodes)
    assert tl.starts[0] == 0 and tl.starts[-1] == n and np.all(np.diff(tl.starts) > 0)
    assert np.all(tl.sizes_bytes <= budget)
    _same_tree(img, relaid)
    assert relaid.params["treelet_bytes"] == budget and relaid.params["treelet_partition"] == method
    of = tl.treelet_of(np.arange(n))
    tree = topology.node_tree(relaid)
    first_of_group = np.r_[True, tree.group[1:] != tree.group[:-1]]
    # A connected piece of a treelet starts at a node whose parent is in another treelet (or at
    # a root): one piece per treelet, except that a merged treelet packs ``subtrees`` treelets
    # (two of them are one piece where one holds the other's parent).
    entry = first_of_group & ((tree.parent < 0) | (of[np.maximum(tree.parent, 0)] != of))
    pieces = np.bincount(of[entry], minlength=tl.count)
    if method != "merged":
        assert np.all(pieces == 1) and np.all(tl.subtrees == 1)
    else:  # first fit: no two bins are both half empty
        assert np.all((pieces >= 1) & (pieces <= tl.subtrees))
        assert np.sum(tl.sizes_bytes <= budget // 2) <= 1


def test_cost_cut_has_few_tiny_treelets():
    img = build(BUILTIN_SCENES["room"](0.02), "bkd")
    greedy = partition(img, 4096, "greedy")[1]
    cost = partition(img, 4096, "cost")[1]
    merged = partition(img, 4096, "merged")[1]
    assert cost.count < greedy.count / 2 and merged.count < cost.count
    assert np.median(cost.sizes_bytes) > 4 * np.median(greedy.sizes_bytes)
    assert merged.summary()["mean_fill"] >= 0.75


@pytest.mark.parametrize("accel", [a + "2" for a in ALL])
def test_two_level_image_keeps_its_bottom_trees(accel):
    img = build(BUILTIN_SCENES["foliage"](0.05), accel)
    assert len(img.instances)
    for method in PARTITIONS:
        relaid, tl = partition(img, _budget(img, 1024), method)
        _same_tree(img, relaid)
        roots = L.NodeRef.index(relaid.instances["root"])
        if method != "merged":  # a bottom root always roots a treelet
            assert np.isin(roots, tl.starts[:-1]).all()


def test_a_partition_is_remembered_for_the_same_image_content():
    from rtecl.accel import treelets

    img = build(BUILTIN_SCENES["room"](0.02), "bkd")
    first = partition(img, 4096, "cost")
    same_content = type(img).from_bytes(img.to_bytes(), img.stats, dict(img.params))
    assert partition(same_content, 4096, "cost") is first
    assert partition(img, 4096, "cost", charge=0.5) is not first
    treelets._RECENT.clear()
    fresh = partition(img, 4096, "cost")
    assert fresh is not first and fresh[0].to_bytes().tobytes() == first[0].to_bytes().tobytes()
    assert np.array_equal(fresh[1].starts, first[1].starts) and fresh[1].count == first[1].count


def test_bad_partition_arguments():
    img = build(BUILTIN_SCENES["tiny"](), "bkd")
    with pytest.raises(InputError, match="treelet partition 'best'.*cost, greedy, merged"):
        partition(img, 1024, "best")
    with pytest.raises(InputError, match="charge"):
        partition(img, 1024, "cost", charge=-1.0)
    with pytest.raises(InputError, match="budget 16 B is smaller than one 32 B"):
        partition(img, 16)
