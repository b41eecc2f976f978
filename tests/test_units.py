"""Several units and finite memory bandwidth (SPEC §7): one unit is the engine as it was, every
unit count traces the same rays, the memory channels against hand-worked timings, and every
scheduler's switches against its host reference."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pyopencl as cl
import pytest

import raygen
from rtecl.accel import build
from rtecl.accel.treelets import partition
from rtecl.camera import camera_for
from rtecl.engine import EngineConfig, counters, simulate
from rtecl.engine import records as R
from rtecl.engine.frame import run_frame
from rtecl.engine.engine import Engine
from rtecl.engine.memory import LATENCY_BINS, MemoryMap
from rtecl.host.ao import AOParams
from rtecl.host.scheduler import SCHEDULERS
from rtecl.kernels import KERNEL_DIR
from rtecl.procedural import BUILTIN_SCENES
from test_engine import RayList, _down, _two_triangles, engine_trace

FIXTURE = Path(__file__).parent / "data" / "engine_counters_one_unit.json"


def test_one_unit_is_the_engine_as_it_was(rt):
    # Every counter of one unit equals what the engine counted before it had units (recorded
    # from that engine on these frames: tests/data), without and with treelets and the L2, on a
    # flat and a two-level image. Continuation frames were re-recorded once since: an idle
    # thread's load now takes a ray the shader stores in the same cycle even when the input
    # queue was empty (before, the engine stopped for the host only at the next step, and
    # where it stopped changed a few counters; with rays prepared ahead it never stops there).
    reference = json.loads(FIXTURE.read_text())
    for key, want in reference.items():
        scene, accel, shader, l2, treelets = key.split()
        name, size = scene.split(":")
        sc = BUILTIN_SCENES[name](float(size))
        cam = dataclasses.replace(camera_for(sc), width=24, height=16)
        cfg = EngineConfig(l2=l2 == "l2=1", treelets=treelets == "treelets=1", units=1)
        rec = simulate(sc, build(sc, accel), rt, cam, AOParams(spp=4), cfg, shader=shader).record
        assert {k: rec["counters"][k] for k in want} == want, key


@pytest.mark.parametrize("treelets, scheduler", [(False, "lazy"), (True, "lazy"), (True, "lazy-per-unit"),
                                                 (True, "largest")])
def test_every_unit_count_traces_the_same_frame(rt, treelets, scheduler):
    sc = BUILTIN_SCENES["room"](0.02)
    cam = dataclasses.replace(camera_for(sc), width=24, height=16)
    img = build(sc, "bkd")
    runs = {n: simulate(sc, img, rt, cam, AOParams(spp=4), EngineConfig(units=n, treelets=treelets,
                                                                         scheduler=scheduler, l2=True),
                        shader="tail") for n in (1, 2, 4)}
    for n, run in runs.items():
        np.testing.assert_array_equal(run.image, runs[1].image)
        rec = run.record
        assert rec["units"] == n and len(rec["units_detail"]) == n
        assert sum(u["rays"] for u in rec["units_detail"]) == rec["rays"] == rec["counters"]["rays_submitted"]
        assert all(u["rays"] > 0 for u in rec["units_detail"])
        if treelets:
            assert sum(u["queue_switches"] for u in rec["units_detail"]) == rec["queue_switches"]
    # More units finish the frame in fewer cycles.
    assert runs[4].record["cycles"] < runs[1].record["cycles"]


def _memory_kernel(rt, channels, gbs, row_bytes=0):
    """A kernel that asks main memory for 64 B fills at given addresses and cycles."""
    engine = Engine(build(BUILTIN_SCENES["tiny"](), "bkd"), rt,
                    EngineConfig(mem_channels=channels, mem_gbs=gbs, mem_row_bytes=row_bytes))
    src = """#include "engine_memory.h"
__kernel void fills(__global MemoryChannel *channels, __global ulong *cnt, __global ulong *hist,
                    __global const uint *addr, __global const ulong *at, __global ulong *ready, uint n)
{
    Machine machine;
    machine.channels = channels;
    __local ulong own[N_COUNTERS];  /* the engine keeps a unit's counters in local memory */
    for (uint i = 0; i < N_COUNTERS; ++i) own[i] = 0;
    Unit unit;
    unit.counters = own;
    unit.latency_histogram = hist;
    for (uint i = 0; i < n; ++i) ready[i] = memory_fill(&machine, &unit, addr[i], 64u, at[i]);
    for (uint i = 0; i < N_COUNTERS; ++i) cnt[i] = own[i];
}"""
    opts = [f"-I{KERNEL_DIR}", "-cl-std=CL1.2"] + [f"-D{k}={v}" for k, v in engine._defines(False)]
    kernel = cl.Kernel(cl.Program(rt.context, src).build(options=opts), "fills")

    def run(addrs, cycles):
        addrs, cycles = np.asarray(addrs, np.uint32), np.asarray(cycles, np.uint64)
        ch = np.zeros(channels, R.MEMORY_CHANNEL)
        ch["open_row"] = 0xFFFFFFFF
        bufs = [cl.Buffer(rt.context, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR, hostbuf=a)
                for a in (ch, np.zeros(len(counters.NAMES), np.uint64), np.zeros(LATENCY_BINS, np.uint64),
                          addrs, cycles, np.zeros(len(addrs), np.uint64))]
        kernel(rt.queue, (1,), (1,), *bufs, np.uint32(len(addrs)))
        ready = np.empty(len(addrs), np.uint64)
        cnt = np.empty(len(counters.NAMES), np.uint64)
        cl.enqueue_copy(rt.queue, ready, bufs[5])
        cl.enqueue_copy(rt.queue, cnt, bufs[1])
        return ready.astype(np.int64), counters.as_dict(cnt)

    return run


def test_memory_channels_worked_out_by_hand(rt):
    # 64 GB/s on one channel at 2 GHz: 32 B a cycle, a 64 B line in 2 cycles. Two lines asked
    # for at cycle 100: the first arrives at 100 + 600, the second waits 2 cycles for the
    # channel, then takes the 600: one transfer time apart.
    one = _memory_kernel(rt, channels=1, gbs=64.0)
    ready, c = one([0, 64], [100, 100])
    assert list(ready) == [700, 702] and c["mem_queue_cycles"] == 2
    # 128 GB/s over two channels (64 each): the lines are in different channels, served together.
    ready, _ = _memory_kernel(rt, channels=2, gbs=128.0)([0, 64], [100, 100])
    assert list(ready) == [700, 700]
    # Saturation: a line asked for every cycle from 100 on, served every 2 cycles: the k-th
    # waits k cycles, so latency grows by a cycle per request and the mean wait is (K - 1) / 2.
    k = 50
    ready, c = one(np.arange(k) * 64, 100 + np.arange(k))
    assert list(ready - (100 + np.arange(k))) == list(600 + np.arange(k))
    assert c["mem_queue_cycles"] == k * (k - 1) // 2 and c["mem_latency_sum"] == 600 * k + k * (k - 1) // 2
    # Open rows of 2048 B: a miss (600) opens the row, the next block of it hits (545 by
    # default), another row misses again.
    ready, _ = _memory_kernel(rt, channels=1, gbs=64.0, row_bytes=2048)([0, 64, 4096], [100, 1000, 2000])
    assert list(ready) == [700, 1545, 2600]


def test_finite_bandwidth_timing_of_one_ray_by_hand(rt):
    # The cold ray of test_cycle_counts_worked_out_by_hand (1250 cycles) with 16 GB/s on one
    # channel: 8 B a cycle. First the ray record crosses the channel: the shader's store (40 B
    # and a 4 B queue pointer: cycles 0 to 5.5) and the IO unit's load (40 B: 5.5 to 10.5, then
    # its pointer to 11); the thread waits for the load: it starts at 11. Then the root node's
    # two 16 B lines queue behind each other (2 cycles each: +2) and so do the triangle's three
    # vertex lines (+4): 11 + 1250 + 2 + 4 = 1267.
    img = build(_two_triangles(), "bkd")
    res, f = engine_trace(Engine(img, rt, EngineConfig(mem_gbs=16.0, mem_channels=1)), _down(0.25), False)
    assert res["cycle"][0] == 1267
    assert f.counters["mem_queue_cycles"] == 2 + 2 + 4  # node: 0, 2; vertices: 0, 2, 4
    # The channel moved the ray's store and load (44 B each), two node lines and three vertex
    # lines (16 B each), and the result (20 B and its 4 B pointer) twice: the IO unit's store
    # and the shader's read.
    assert list(f.channel_bytes) == [44 + 44 + 2 * 16 + 3 * 16 + 2 * 24]


@pytest.mark.parametrize("scheduler, units, crossing", [(s, n, "stop") for s in sorted(SCHEDULERS) for n in (1, 3)]
                         + [("lazy", 1, "defer")])
def test_every_switch_equals_the_host_scheduler(rt, scheduler, units, crossing):
    sc = BUILTIN_SCENES["room"](0.002)
    img = build(sc, "bkd")
    relaid, tl = partition(img, 1024, "greedy")
    assert 8 < tl.count <= 64
    cfg = EngineConfig(treelets=True, units=units, scheduler=scheduler, treelet_crossing=crossing)
    eng = Engine(relaid, rt, cfg, event_capacity=1 << 21, treelets=tl)
    lo, hi = sc.bounds
    rays = raygen.random_rays(4000, lo, hi, np.random.default_rng(5))
    run_frame(eng, RayList(rays, np.zeros(len(rays), bool)))
    trace = eng.events()
    trace = trace[trace[:, 0] >= R.EventKind.SWITCH]
    rule = SCHEDULERS[scheduler]()
    actives, switches, i = [-1] * units, 0, 0
    while i < len(trace):
        assert np.all(trace[i:i + tl.count, 0] == R.EventKind.QUEUE_SIZE)
        sizes = trace[i:i + tl.count, 1].astype(np.int64)
        i += tl.count
        kinds = list(trace[i:i + 3, 0])
        assert kinds == [R.EventKind.SWITCH_UNIT, R.EventKind.SWITCH, R.EventKind.SWITCH_SIZE]
        unit, chosen, size = (int(v) for v in trace[i:i + 3, 1])
        view = [actives[unit]] * units if rule.shared else actives
        assert rule.choose(sizes, unit, view) == chosen and sizes[chosen] == size
        if rule.shared:
            actives = [chosen] * units
        else:
            actives[unit] = chosen
        i, switches = i + 3, switches + 1
    assert switches > 10


def test_too_many_units_for_the_device(rt):
    from rtecl.errors import InputError

    with pytest.raises(InputError, match=r"--units 1000000: the units need .* MiB, more than .* MiB of .*; at most \d+ units fit"):
        Engine(build(BUILTIN_SCENES["tiny"](), "bkd"), rt, EngineConfig(units=1_000_000))


def test_too_many_units_for_local_memory(rt):
    # Each unit's counters live in local memory while a launch runs (2 MiB on PoCL, tens of
    # kB on a GPU): more units than fit is refused by name, before anything is allocated.
    from rtecl.engine import counters
    from rtecl.engine.limits import check_units_fit
    from rtecl.errors import InputError

    units = rt.device.local_mem_size // (8 * len(counters.NAMES)) + 1
    with pytest.raises(InputError, match=rf"--units {units}: the units' counters need \d+ B of local memory, "
                                         rf"more than the \d+ B .* has for them; at most \d+ units fit"):
        check_units_fit(EngineConfig(units=units, threads=1, stack_entries=4), rt)
    check_units_fit(EngineConfig(units=units - 8, threads=1, stack_entries=4), rt)


def test_channels_move_every_byte_the_counters_count(rt):
    # Two independent accounts of main-memory traffic: the bytes each channel booked, and the
    # fills and ray records the counters count at hardware size.
    sc = BUILTIN_SCENES["room"](0.02)
    cam = dataclasses.replace(camera_for(sc), width=24, height=24)
    cfg = EngineConfig(units=3, treelets=True, l2=True, mem_gbs=50.0, mem_channels=6)
    rec = simulate(sc, build(sc, "bkd"), rt, cam, AOParams(spp=2), cfg, shader="tail").record
    assert len(rec["channel_bytes"]) == 6 and min(rec["channel_bytes"]) > 0
    assert sum(rec["channel_bytes"]) == rec["fill_bytes"] + rec["ray_bytes"]
    assert rec["dram_utilisation"] <= rec["dram_channel_utilisation_max"] <= 1.0


def test_record_stacks_do_not_camp_on_one_channel():
    # 32 stack entries of 12 B are 384 B, six 64 B interleave blocks: at that stride every
    # record's first entries (the ones most rays use) would fall on the same one of six
    # channels. The stride goes up to 7 blocks (448 B), coprime with 6, so consecutive records
    # start on every channel in turn; with one channel (or five) 6 blocks stay.
    sizes = R.counted_sizes()
    assert sizes["treelet_entry"] == 12
    six = MemoryMap(1 << 20, 16, 16, 4, sizes, record_stack=32, channels=6)
    assert six.record_stack_stride == 448
    first_blocks = [(six.pool_stack + slot * six.record_stack_stride) // 64 for slot in range(6)]
    assert sorted(b % 6 for b in first_blocks) == list(range(6))
    for channels in (1, 5):
        assert MemoryMap(1 << 20, 16, 16, 4, sizes, record_stack=32, channels=channels).record_stack_stride == 384
