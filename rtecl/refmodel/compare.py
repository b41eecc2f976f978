"""The OpenCL engine against the reference model, figure for figure, and the matrix of
configurations both must agree on (``benchmarks/reference_matrix.py`` runs it all, the suite a
dozen that touch every mechanism once: ``tests/test_reference_matrix.py``).

A frame is compared on every machine counter (machine total and each unit's), its cycles, its
image bit for bit, the fill latency histogram and the bytes each memory channel moved."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from rtecl.engine.config import EngineConfig


@dataclasses.dataclass(frozen=True)
class Case:
    """One configuration of the matrix: the frame (scene, structure, shader, size) and the engine."""

    name: str
    engine: dict = dataclasses.field(default_factory=dict)
    accel: str = "bkd"
    vertex_layout: str = "copies"
    scene: str = "room"
    shader: str = "tail"
    in_flight: int = 1
    spp: int = 2
    size: int = 12
    leaf_size: int | None = None
    split: str = "sah"
    ao_length: float = 0.1
    ao_pattern: str = "hashed"
    ao_packets: str = "pixel"
    #: A sampled frame (rtecl.engine.tiles): the fraction of its tiles, its replicates, its queue.
    sample_tiles: float = 1.0
    replicates: int = 2
    sample_queue: str = "full"
    #: The workload: AO, or diffuse paths of ``depth`` bounces (rtecl.host.diffuse).
    workload: str = "ao"
    depth: int = 2

    def config(self) -> EngineConfig:
        return EngineConfig(**self.engine)


#: Every option the engine takes, each at least once, the new mechanisms (calendar booking,
#: per-channel rows, pipelined leaves, ports, banks, spills) in several combinations.
MATRIX = [
    Case("default"),
    *(Case(f"{a}", accel=a) for a in ("bkd16", "nbvh", "cbvh", "bvh4", "cwbvh")),
    *(Case(f"{a}-indexed", accel=a, vertex_layout="indexed") for a in ("bkd", "bkd16", "nbvh", "cbvh", "bvh4", "cwbvh")),
    Case("two-level-bkd", accel="bkd2", scene="city"),
    Case("two-level-nbvh-indexed", accel="nbvh2", vertex_layout="indexed", scene="foliage"),
    Case("two-level-bvh4", accel="bvh42", scene="foliage"),
    Case("two-level-cwbvh", accel="cwbvh2", scene="city", engine={"units": 2, "mem_gbs": 20.0, "mem_channels": 2}),
    Case("continuation", shader="continuation"),
    Case("continuation-in-flight-2", shader="continuation", in_flight=2, spp=4, engine={"threads": 8}),
    Case("l2", engine={"l2": True}),
    Case("l2-bandwidth", engine={"l2": True, "mem_gbs": 5.0}),
    Case("l2-channels-rows", engine={"l2": True, "mem_gbs": 20.0, "mem_channels": 2, "mem_row_bytes": 2048}),
    Case("rows-1-channel", engine={"mem_row_bytes": 1024}),
    Case("rows-3-channels", engine={"mem_row_bytes": 2048, "mem_channels": 3, "mem_gbs": 30.0}),
    Case("bandwidth-only", engine={"mem_gbs": 2.0}),
    Case("units-2", engine={"units": 2}),
    Case("units-4-l2", engine={"units": 4, "l2": True, "mem_gbs": 20.0, "mem_channels": 2}),
    Case("units-8-l2-era", engine={"units": 8, "l2": True, "mem_gbs": 40.0, "mem_channels": 4,
                                   "mem_row_bytes": 2048}, size=16),
    Case("l1-ports-1", engine={"l1_ports": 1}),
    Case("l1-ports-2-bvh4", accel="bvh4", engine={"l1_ports": 2}),
    Case("l1-ports-1-indexed-nbvh", accel="nbvh", vertex_layout="indexed", engine={"l1_ports": 1}),
    Case("l2-1-bank-1-port", engine={"units": 4, "l2": True, "l2_ports": 1, "l2_banks": 1}),
    Case("l2-4-banks-1-port", engine={"units": 4, "l2": True, "l2_ports": 1, "l2_banks": 4}),
    Case("l2-2-banks-2-ports-bandwidth", engine={"units": 2, "l2": True, "l2_ports": 2, "l2_banks": 2,
                                                 "mem_gbs": 10.0, "l1_ports": 1}),
    Case("leaf-fetch", engine={"leaf_fetch": True}),
    Case("leaf-fetch-bkd16-indexed-continuation-ports-1", accel="bkd16", vertex_layout="indexed",
         shader="continuation", in_flight=2, spp=3, engine={"leaf_fetch": True, "l1_ports": 1}),
    Case("leaf-fetch-two-level-l2-bandwidth", accel="bkd2", scene="city",
         engine={"leaf_fetch": True, "l2": True, "mem_gbs": 10.0}),
    Case("spill", engine={"stack_spill": True, "stack_entries": 2}),
    Case("spill-bandwidth", engine={"stack_spill": True, "stack_entries": 3, "mem_gbs": 10.0}),
    Case("spill-rows-channels", accel="nbvh", engine={"stack_spill": True, "stack_entries": 2, "mem_row_bytes": 2048,
                                                      "mem_channels": 2, "mem_gbs": 20.0}),
    Case("spill-two-level", accel="bvh42", scene="foliage", engine={"stack_spill": True, "stack_entries": 3,
                                                                    "l2": True}),
    Case("queue-capacity-16", engine={"queue_capacity": 16}),
    Case("queue-capacity-64-bandwidth", engine={"queue_capacity": 64, "mem_gbs": 5.0, "l2": True}),
    Case("skip-masked", accel="nbvh", engine={"geom_skip_masked": True}),
    Case("planes-per-cycle-4", accel="cwbvh", engine={"trav_planes_per_cycle": 4}),
    Case("io", engine={"io_cycles_per_thread": 2, "io_latency": 3}),
    Case("threads-8", engine={"threads": 8}),
    Case("index-cycles-2", accel="bvh4", vertex_layout="indexed", engine={"geom_index_cycles": 2}),
    Case("leaves-of-8", accel="nbvh", leaf_size=8, engine={"l1_ports": 1}),
    Case("small-caches", engine={"l1_node_kb": 1, "l1_node_ways": 2, "l1_vertex_kb": 1, "l1_vertex_ways": 1,
                                 "l1_vertex_line": 32, "l1_node_line": 32, "l2": True, "l2_kb": 8,
                                 "l2_ways": 2}),
    # Issue 13/16's build and workload inputs: the split rule, the sample patterns, unbounded rays.
    Case("spatial-median-bkd16", accel="bkd16", split="spatial-median", engine={"l2": True}),
    Case("stratified-unbounded", spp=4, ao_pattern="stratified", ao_length=float("inf")),
    Case("packet-floor-continuation-short", shader="continuation", spp=4, ao_pattern="packet-floor", ao_length=0.02),
    Case("tail-interleaved", spp=3, ao_packets="interleaved", size=11),
    Case("tail-interleaved-treelets-bandwidth", spp=2, ao_packets="interleaved", size=10,
         engine={"treelets": True, "mem_gbs": 10.0, "queue_capacity": 32}),
    Case("latencies", engine={"mem_latency": 50, "trav_latency": 3, "geom_latency": 5, "geom_cycles_per_ray": 1,
                              "l2": True, "l2_latency": 7}),
    # SPEC §3: treelets, each crossing rule, scheduler and cut, several units, finite bandwidth.
    Case("treelets", engine={"treelets": True}, size=10),
    Case("treelets-defer-l2", engine={"treelets": True, "treelet_crossing": "defer", "l2": True}, size=10),
    Case("treelets-greedy-3-units-lazy-per-unit-bandwidth", size=8,
         engine={"treelets": True, "treelet_partition": "greedy", "units": 3, "scheduler": "lazy-per-unit",
                 "mem_gbs": 10.0, "mem_channels": 2}),
    Case("treelets-nbvh-merged-largest-defer-bandwidth", accel="nbvh", size=8,
         engine={"treelets": True, "treelet_partition": "merged", "units": 2, "scheduler": "largest",
                 "treelet_crossing": "defer", "mem_gbs": 10.0}),
    Case("treelets-continuation-runs-cut", shader="continuation", in_flight=2, spp=3, size=8,
         engine={"treelets": True, "units": 2, "stack_entries": 8, "queue_capacity": 64, "mem_gbs": 10.0}),
    Case("treelets-cwbvh-small-greedy", accel="cwbvh", size=10,
         engine={"treelets": True, "treelet_partition": "greedy", "treelet_kb": 1, "units": 2}),
    Case("treelets-bvh4-indexed-defer-merged-rows", accel="bvh4", vertex_layout="indexed", size=10,
         engine={"treelets": True, "treelet_crossing": "defer", "treelet_partition": "merged", "l2": True,
                 "mem_row_bytes": 2048}),
    Case("treelets-spill-bandwidth", size=10,
         engine={"treelets": True, "stack_entries": 4, "stack_spill": True, "mem_gbs": 10.0}),
    Case("treelets-foliage-4-units-ports", scene="foliage", size=10,
         engine={"treelets": True, "units": 4, "l1_ports": 1, "l2": True, "l2_ports": 1, "l2_banks": 2,
                 "treelet_charge": 0.001, "mem_channels": 4, "mem_gbs": 40.0}),
    Case("treelets-city-io", scene="city", size=10,
         engine={"treelets": True, "treelet_kb": 2, "io_cycles_per_thread": 3, "io_latency": 5, "threads": 16}),
    Case("treelets-two-level-bkd", accel="bkd2", scene="city", size=10, engine={"treelets": True}),
    Case("prefetch-l1", size=10, engine={"treelets": True, "treelet_prefetch": "l1"}),
    Case("prefetch-l1-l2-banks-ports-bandwidth", size=10, engine={"treelets": True, "treelet_prefetch": "l1", "l2": True,
                                                                  "l2_banks": 2, "l2_ports": 1, "mem_gbs": 10.0}),
    Case("prefetch-l2-continuation-256-bytes", shader="continuation", in_flight=2, spp=3, size=8,
         engine={"treelets": True, "treelet_prefetch": "l2", "l2": True, "treelet_prefetch_bytes": 256}),
    Case("prefetch-l2-ports-rows-channels", accel="bvh4", size=10,
         engine={"treelets": True, "treelet_prefetch": "l2", "l2": True, "l2_ports": 2, "mem_channels": 2,
                 "mem_gbs": 20.0, "mem_row_bytes": 2048}),
    Case("prefetch-l1-defer-largest-2-units", size=10, engine={"treelets": True, "treelet_prefetch": "l1",
                                                                "treelet_crossing": "defer", "scheduler": "largest",
                                                                "units": 2, "l1_ports": 1}),
    Case("prefetch-vertices-l1-indexed-bkd16", accel="bkd16", vertex_layout="indexed", size=10,
         engine={"treelets": True, "treelet_prefetch": "l1", "treelet_prefetch_vertices": True, "l1_vertex_kb": 4}),
    Case("prefetch-vertices-l2-two-level-256-bytes", accel="bkd2", scene="city", size=10,
         engine={"treelets": True, "treelet_prefetch": "l2", "l2": True, "treelet_prefetch_vertices": True,
                 "treelet_prefetch_bytes": 256, "l2_ports": 1}),
    Case("prefetch-vertices-l1-l2-continuation", shader="continuation", in_flight=2, spp=3, size=8,
         engine={"treelets": True, "treelet_prefetch": "l1", "l2": True, "treelet_prefetch_vertices": True}),
    Case("prefetch-l1-l2-small-cache", size=10, engine={"treelets": True, "treelet_prefetch": "l1", "l2": True,
                                                         "l1_node_kb": 4}),
    Case("prefetch-l1-small-cache-leaf-fetch-two-level", accel="bkd2", scene="city", size=10,
         engine={"treelets": True, "treelet_prefetch": "l1", "l1_node_kb": 4, "leaf_fetch": True,
                 "treelet_prefetch_bytes": 1024}),
    Case("treelets-leaf-fetch-defer-l2", size=10, engine={"treelets": True, "treelet_crossing": "defer",
                                                          "l2": True, "leaf_fetch": True}),
    Case("treelets-leaf-fetch-bkd16-spill", accel="bkd16", size=10,
         engine={"treelets": True, "leaf_fetch": True, "stack_spill": True, "stack_entries": 3}),
    Case("treelets-two-level-bvh4-defer-bandwidth", accel="bvh42", scene="foliage", size=10,
         engine={"treelets": True, "treelet_crossing": "defer", "mem_gbs": 10.0, "units": 2}),
    # Issue 15/16: sampled frames (each replicate compared), the queue scaled with the sample.
    Case("sampled-tiles", size=24, sample_tiles=0.25),
    Case("sampled-tiles-scaled-queue-continuation-treelets", shader="continuation", size=24, sample_tiles=0.5,
         sample_queue="scaled", engine={"treelets": True, "queue_capacity": 64, "l2": True}),
    # Issue 15/16: the diffuse workload under both shader models.
    Case("diffuse", workload="diffuse", spp=2, size=10),
    Case("diffuse-continuation-depth-3", workload="diffuse", shader="continuation", depth=3, spp=2, size=10,
         engine={"l2": True}),
    Case("diffuse-continuation-in-flight-2-treelets-bandwidth", workload="diffuse", shader="continuation",
         in_flight=2, spp=3, size=8, engine={"treelets": True, "mem_gbs": 10.0}),
    Case("diffuse-sampled-tail-treelets", workload="diffuse", spp=2, size=20, sample_tiles=0.5,
         engine={"treelets": True, "queue_capacity": 48}),
    # The room has lamps (next-event rays); the city has none (sky light).
    Case("diffuse-city-sky-continuation-in-flight-2", workload="diffuse", scene="city", shader="continuation",
         in_flight=2, spp=3, depth=3, size=10),
]

#: Some of the matrix, chosen so that every mechanism runs once: what the suite checks.
SUITE = ["bvh4-indexed", "two-level-nbvh-indexed", "continuation-in-flight-2", "l2-bandwidth", "rows-3-channels",
         "units-4-l2", "l1-ports-2-bvh4", "l2-2-banks-2-ports-bandwidth", "spill-two-level",
         "queue-capacity-64-bandwidth", "leaves-of-8", "treelets-nbvh-merged-largest-defer-bandwidth",
         "treelets-continuation-runs-cut", "treelets-two-level-bkd", "treelets-leaf-fetch-defer-l2",
         "prefetch-l1-l2-small-cache", "sampled-tiles", "diffuse-continuation-in-flight-2-treelets-bandwidth"]

CASES = {c.name: c for c in MATRIX}


def frame_inputs(case: Case, seed: int = 0):
    """The scene, built image, camera and AO parameters of a case (the built-in scenes at the
    suite's small size)."""
    from rtecl.accel import BuildParams, build
    from rtecl.camera import camera_for
    from rtecl.host.ao import AOParams
    from rtecl.host.diffuse import DiffuseParams
    from rtecl.procedural import BUILTIN_SCENES

    sc = BUILTIN_SCENES[case.scene](0.02)
    cam = dataclasses.replace(camera_for(sc), width=case.size, height=case.size)
    img = build(sc, case.accel, BuildParams(vertex_layout=case.vertex_layout, max_leaf_size=case.leaf_size,
                                            split=case.split))
    if case.workload == "diffuse":
        return sc, img, cam, DiffuseParams(spp=case.spp, seed=seed, depth=case.depth)
    return sc, img, cam, AOParams(spp=case.spp, seed=seed, length=case.ao_length, pattern=case.ao_pattern,
                                  packets=case.ao_packets)


@dataclasses.dataclass
class Comparison:
    """A case run on both models: what differs (name, kernel, reference), the figures compared,
    both frames and each model's seconds."""

    case: Case
    diffs: list
    compared: int
    kernel: object
    reference: object
    kernel_s: float
    reference_s: float


def compare(case: Case, rt) -> Comparison:
    """Run ``case`` on the OpenCL engine (online shading) and the reference model."""
    from rtecl.engine.simulation import simulate

    from rtecl.engine.tiles import SampleParams

    sc, img, cam, ao = frame_inputs(case)
    cfg = case.config()
    sample = SampleParams(case.sample_tiles, case.replicates, case.sample_queue)
    t0 = time.perf_counter()
    # An exact frame's per-ray costs (rule 54) are compared too.
    costs = sample.exact
    k = simulate(sc, img, rt, cam, ao, cfg, shader=case.shader, in_flight=case.in_flight, shading="online",
                 sample=sample, costs=costs)
    t1 = time.perf_counter()
    r = simulate(sc, img, None, cam, ao, cfg, shader=case.shader, in_flight=case.in_flight, model="reference",
                 sample=sample, costs=costs)
    t2 = time.perf_counter()
    # A sampled frame's replicates are compared one by one.
    diffs, compared = [], 0
    for kf, rf in zip(k.replicates or [k.frame], r.replicates or [r.frame], strict=True):
        d, n = _compare_frames(kf, rf)
        diffs += d
        compared += n
    if costs:
        from rtecl.engine.records import RayCost

        compared += len(RayCost)
        for kind in RayCost:
            differ = np.flatnonzero(k.costs[:, kind] != r.costs[:, kind])
            if len(differ):
                i = int(differ[0])
                diffs.append((f"ray_costs.{kind.name.lower()} (ray {i}, {len(differ)} rays differ)",
                              int(k.costs[i, kind]), int(r.costs[i, kind])))
    return Comparison(case, diffs, compared, k.frame, r.frame, t1 - t0, t2 - t1)


def _compare_frames(k, r) -> tuple[list, int]:
    """What differs between a kernel frame and a reference frame, and the figures compared."""
    from rtecl.engine.frame import machine_counters

    diffs, compared = [], 0
    kc = machine_counters(k.counters)
    for name, value in kc.items():
        compared += 1
        if value != r.counters.get(name):
            diffs.append((name, value, r.counters.get(name)))
    for u, (ku, ru) in enumerate(zip(k.unit_counters, r.unit_counters, strict=True)):
        for name, value in ku.items():
            compared += 1
            if value != ru[name]:
                diffs.append((f"unit{u}.{name}", value, ru[name]))
    compared += 4
    if k.cycles != r.cycles:
        diffs.append(("cycles", k.cycles, r.cycles))
    if not np.array_equal(np.asarray(k.image), np.asarray(r.image)):
        diffs.append(("image", "pixels differ", int(np.sum(np.asarray(k.image) != np.asarray(r.image)))))
    kh, rh = np.asarray(k.latency_histogram, np.int64), np.asarray(r.latency_histogram, np.int64)
    if not np.array_equal(kh, rh):
        bins = np.flatnonzero(kh != rh)[:5]
        diffs.append(("latency_histogram", {int(b): int(kh[b]) for b in bins}, {int(b): int(rh[b]) for b in bins}))
    kb, rb = np.asarray(k.channel_bytes, np.int64), np.asarray(r.channel_bytes, np.int64)
    if not np.array_equal(kb, rb):
        diffs.append(("channel_bytes", kb.tolist(), rb.tolist()))
    return diffs, compared


#: Counters that show a mechanism ran (the matrix prints them, so that a case that compares
#: equal because nothing happened shows it).
MECHANISMS = ("l2_node_access", "mem_queue_cycles", "calendar_merges", "l1_node_port_wait", "l1_vertex_port_wait",
              "l2_bank_wait", "stack_spill_bytes", "instance_passes", "queue_pointer_updates", "treelet_rays_stored",
              "treelet_runs_cut", "queue_switches", "l2_prefetch_access", "prefetch_used", "prefetch_late",
              "prefetch_evicted")
