"""Every numpy record dtype agrees with its C struct on the device: sizeof and every offset."""

import numpy as np
import pyopencl as cl
import pytest

from rtecl import layouts as L
from rtecl.engine import records as R
from rtecl.engine.config import PACKET
from rtecl.kernels import KERNEL_DIR

#: Every record with a C mirror: the images' (kernels/layouts.h) and the engine's.
STRUCTS = {**L.C_STRUCTS, **R.C_STRUCTS}


def _device_layout(rt, struct, dtype):
    fields = list(dtype.names)
    # OpenCL C has no offsetof: measure field addresses in a private instance.
    lines = [f"{struct} x; out[0] = sizeof({struct});"]
    lines += [
        f"out[{i + 1}] = (uint)((__private char *)&x.{f} - (__private char *)&x);"
        for i, f in enumerate(fields)
    ]
    src = '#include "engine_layouts.h"\n__kernel void k(__global uint *out) {\n' + "\n".join(lines) + "\n}\n"
    prg = cl.Program(rt.context, src).build(options=[f"-I{KERNEL_DIR}", f"-DPACKET={R.PACKET}", f"-DCALENDAR_SLOTS={R.CALENDAR_SLOTS}"])
    out = np.zeros(len(fields) + 1, np.uint32)
    buf = cl.Buffer(rt.context, cl.mem_flags.WRITE_ONLY, out.nbytes)
    k = cl.Kernel(prg, "k")
    k.set_args(buf)
    cl.enqueue_nd_range_kernel(rt.queue, k, (1,), None)
    cl.enqueue_copy(rt.queue, out, buf)
    return out


@pytest.mark.parametrize("struct", sorted(STRUCTS))
def test_struct_matches_dtype(rt, struct):
    dtype = STRUCTS[struct]
    got = _device_layout(rt, struct, dtype)
    assert got[0] == dtype.itemsize, f"sizeof({struct})"
    for i, f in enumerate(dtype.names):
        assert got[i + 1] == dtype.fields[f][1], f"offsetof({struct}, {f})"


def test_thread_record_keeps_a_traversal_pass_in_four_lines():
    """A traversal pass reads the thread's registers, intervals, hits so far and slab terms: they
    must stay in the record's first four 64 B lines (records.py ENGINE_THREAD), and every per-lane
    array 16 B aligned."""
    t, lanes = R.ENGINE_THREAD, (PACKET,)
    for name in ("ready", "state", "flags", "ref", "sp", "treelet", "near", "far", "best_t"):
        assert t.fields[name][1] + t.fields[name][0].itemsize <= 256, name
    pre = t.fields["pre"][1]
    slab_bytes = L.RAY_PRE.fields["invd"][1] + L.RAY_PRE.fields["invd"][0].itemsize  # org, then invd
    for k in range(PACKET):
        assert pre + k * L.RAY_PRE.itemsize + slab_bytes <= 256
    assert all(t.fields[n][1] % 16 == 0 for n in t.names if t.fields[n][0].shape == lanes), t.fields
    assert t.itemsize == 10 * 64


def test_noderef_round_trip():
    idx = np.array([0, 1, 12345, L.NodeRef.INDEX_MASK])
    for kind in (L.NodeRef.INNER, L.NodeRef.TRIANGLE, L.NodeRef.INSTANCE):
        ref = L.NodeRef.make(kind, idx)
        assert ref.dtype == np.uint32
        assert (L.NodeRef.kind(ref) == kind).all()
        assert (L.NodeRef.index(ref) == idx).all()


def test_noderef_range_checked():
    with pytest.raises(ValueError):
        L.NodeRef.make_inner(L.NodeRef.INDEX_MASK + 1)
    with pytest.raises(ValueError):
        L.NodeRef.make_leaf(-1)


def test_counted_sizes_leave_out_the_simulators_fields():
    # QueueRay: ray 32 + id 4 + flags 4 (not spawn, pad, cycle); Result: hit 16 + id 4 (not
    # pad, cycle); TreeletRay: ray 32 + id, flags, sp 4 each + hit 16 (not next, spawn); a stack
    # entry: ref, near, far (and its space on two-level images).
    assert R.counted_sizes() == {"queue_ray": 40, "result": 20, "treelet_ray": 60,
                                 "treelet_entry": 12, "queue_pointer": 4}
    assert R.counted_sizes(two_level=True)["treelet_entry"] == 16
    for struct, fields in R.SIMULATOR_FIELDS.items():
        assert set(fields) <= set(R.C_STRUCTS[struct].names)


def test_enums_reach_the_kernel_as_macros():
    d = dict(R.enum_defines())
    assert d["ENGINE_STOP_SHADE"] == str(int(R.EngineStop.SHADE)) and d["LANE_STORED"] == "2"
    assert len(d) == sum(len(e) for e in R.ENUMS.values())


def test_leaf_range_round_trip_and_limits():
    first, count = np.array([0, 5, (1 << 26) - 1]), np.array([1, 16, 7])
    ref = L.NodeRef.make_leaf_range(first, count)
    assert (L.NodeRef.kind(ref) == L.NodeRef.TRIANGLE).all()
    f, c = L.NodeRef.leaf_range(ref)
    assert list(f) == list(first) and list(c) == list(count)
    assert int(L.NodeRef.make_leaf_range(3, 2)) == (1 << 30) | 3 << 4 | 1  # kernels/trav.h MAKE_LEAF_RANGE
    for bad in [(0, 0), (0, 17), (1 << 26, 1), (-1, 1)]:
        with pytest.raises(ValueError, match="out of range"):
            L.NodeRef.make_leaf_range(*bad)


def test_nbvh_meta_round_trip():
    inner, leaf, inst = L.NbvhMeta.make_inner(2), L.NbvhMeta.make_leaf(5), L.NbvhMeta.make_instance()
    assert int(inner) == 2 and int(leaf) == 5 << 2 and int(inst) == 3
    assert L.NbvhMeta.is_inner(inner) and not L.NbvhMeta.is_inner(leaf) and not L.NbvhMeta.is_inner(inst)
    assert L.NbvhMeta.count(leaf) == 5 and L.NbvhMeta.axis(inner) == 2 and L.NbvhMeta.count(inst) == 0
    with pytest.raises(ValueError, match="split axis 3 out of range 0..2"):
        L.NbvhMeta.make_inner(3)
    with pytest.raises(ValueError, match="leaf triangle count 17"):
        L.NbvhMeta.make_leaf(17)


def test_bkd16_frame_round_trip():
    base = np.array([1.0, -2.5, 0.0], np.float32)
    frame = L.Bkd16Frame.make(base, [0, 1, 2], [1, 127, 254])
    assert frame.dtype == np.uint32 and int(frame[0]) == 0x3F800000 | 0 << 8 | 1
    np.testing.assert_array_equal(L.Bkd16Frame.base(frame), base)
    assert list(L.Bkd16Frame.axis(frame)) == [0, 1, 2] and list(L.Bkd16Frame.exponent(frame)) == [1, 127, 254]
    assert L.grid_step(127) == 1.0 and L.grid_step(1) == np.float32(2.0 ** -126)
    with pytest.raises(ValueError, match="below bit 10"):
        L.Bkd16Frame.make(np.float32(1.1), 0, 127)
    with pytest.raises(ValueError, match="grid exponent 0 out of range 1..254"):
        L.Bkd16Frame.make(np.float32(1.0), 0, 0)


def test_cwbvh_meta_round_trip():
    # Ylitie et al.'s bytes: inner 0b001 << 5 | 24 + slot; a leaf's count in unary from bit 5.
    assert int(L.CwbvhMeta.make_inner(3)) == 0b00111011
    assert [int(L.CwbvhMeta.make_leaf(k, 5)) for k in (1, 2, 3)] == [0b00100101, 0b01100101, 0b11100101]
    assert int(L.CwbvhMeta.make_instance(7)) == 0b01000111
    metas = np.array([0, 0b00111011, 0b01100101, 0b01000111], np.uint8)
    kinds = L.CwbvhMeta.kind(metas, np.array([False, True, False, False]))
    assert list(kinds) == [L.CwbvhMeta.EMPTY, L.CwbvhMeta.INNER, L.CwbvhMeta.TRIANGLES, L.CwbvhMeta.INSTANCE]
    assert int(L.CwbvhMeta.count(metas[2])) == 2 and int(L.CwbvhMeta.offset(metas[2])) == 5
    for make, args, what in [(L.CwbvhMeta.make_leaf, (4, 0), "leaf triangle count 4 out of range 1..3"),
                             (L.CwbvhMeta.make_leaf, (1, 24), "leaf offset 24 out of range 0..23"),
                             (L.CwbvhMeta.make_inner, (8,), "child slot 8 out of range 0..7")]:
        with pytest.raises(ValueError, match=what):
            make(*args)
