"""The published figures of SPEC §6 (Conference, 512x512, 16 AO rays per pixel, B-KD tree).

``CONFERENCE[(shader, l2, treelets)]`` holds the figures by the keys of the ``rtecl simulate``
record they compare with; figures the paper did not publish for a configuration are absent.

SPEC §5's reading: the published "ray bandwidth" behaves as GB per frame, so it is kept as
``ray_gb_per_frame`` (without treelets 0.14 for every configuration, 4,456,448 rays x 32 B);
the published "memory bandwidth" is per-second fills plus that column, so it is kept as
``mem_bw_published_reading``, which our records compute the same way.
"""

#: Rays of the published frame: 512 x 512 pixels, one primary and 16 AO rays each.
FRAME_RAYS = 512 * 512 * 17

_TREELETS = {
    ("continuation", False): dict(l1_hit_vertices=83, l1_hit_nodes=70, l1_bw_vertices_gbs=9.3,
                                  l1_bw_nodes_gbs=6.5, ray_gb_per_frame=1.3, mem_bw_published_reading=5.5,
                                  latency_cycles=2.8e6, queue_switches=104718, avg_queue_size=87,
                                  throughput_mrays=67.2),
    ("continuation", True): dict(l1_hit_vertices=86, l1_hit_nodes=73, l1_bw_vertices_gbs=14.0,
                                 l1_bw_nodes_gbs=9.8, l2_hit_vertices=79, l2_hit_nodes=62,
                                 l2_bw_vertices_gbs=2.0, l2_bw_nodes_gbs=2.7, ray_gb_per_frame=1.3,
                                 mem_bw_published_reading=7.1, latency_cycles=2.2e6, queue_switches=103067,
                                 avg_queue_size=88, throughput_mrays=101.2),
    ("tail", False): dict(l1_hit_vertices=96.2, l1_hit_nodes=92.3, l1_bw_vertices_gbs=14.0,
                          l1_bw_nodes_gbs=9.8, ray_gb_per_frame=1.2, mem_bw_published_reading=2.5,
                          latency_cycles=15.8e6, queue_switches=13220, avg_queue_size=659,
                          throughput_mrays=103.6),
    ("tail", True): dict(l1_hit_vertices=97, l1_hit_nodes=93, l1_bw_vertices_gbs=15.4,
                         l1_bw_nodes_gbs=10.7, l2_hit_vertices=73, l2_hit_nodes=61,
                         l2_bw_vertices_gbs=0.4, l2_bw_nodes_gbs=0.7, ray_gb_per_frame=1.2,
                         mem_bw_published_reading=2.8, latency_cycles=15.4e6, queue_switches=13176,
                         avg_queue_size=661, throughput_mrays=112.8),
}

_PLAIN = {
    ("continuation", False): dict(l1_hit_vertices=68, l1_hit_nodes=53, l1_bw_vertices_gbs=6.7,
                                  l1_bw_nodes_gbs=4.7, mem_bw_published_reading=4.4, latency_cycles=6.0e6,
                                  throughput_mrays=47.8),
    ("continuation", True): dict(l1_hit_vertices=69, l1_hit_nodes=55, l1_bw_vertices_gbs=15.7,
                                 l1_bw_nodes_gbs=11.0, l2_hit_vertices=95, l2_hit_nodes=84,
                                 l2_bw_vertices_gbs=4.8, l2_bw_nodes_gbs=4.9, mem_bw_published_reading=4.2,
                                 latency_cycles=2.7e6, throughput_mrays=112.4),
    ("tail", False): dict(l1_hit_vertices=76, l1_hit_nodes=64, l1_bw_vertices_gbs=8.3,
                          l1_bw_nodes_gbs=5.8, mem_bw_published_reading=4.4, latency_cycles=4.9e6,
                          throughput_mrays=61.1),
    ("tail", True): dict(l1_hit_vertices=78, l1_hit_nodes=67, l1_bw_vertices_gbs=16.3,
                         l1_bw_nodes_gbs=11.2, l2_hit_vertices=93, l2_hit_nodes=79,
                         l2_bw_vertices_gbs=3.6, l2_bw_nodes_gbs=3.7, mem_bw_published_reading=4.1,
                         latency_cycles=2.6e6, throughput_mrays=117.4),
}
for _figures in _PLAIN.values():
    _figures["ray_gb_per_frame"] = 0.14  # SPEC §5: the same for every configuration without treelets


def consistent(figures: dict) -> dict:
    """What the published figures imply under SPEC §5's reading, in our record's keys: fills per
    second (the memory column minus the ray column) and per frame (over the frame's time), ray
    traffic per second, and memory traffic per second (fills plus rays)."""
    fill_gbs = figures["mem_bw_published_reading"] - figures["ray_gb_per_frame"]
    frame_s = FRAME_RAYS / (figures["throughput_mrays"] * 1e6)
    ray_gbs = figures["ray_gb_per_frame"] / frame_s
    return {"fill_bw_gbs": fill_gbs, "fill_gb_per_frame": fill_gbs * frame_s, "ray_bw_gbs": ray_gbs,
            "mem_bw_gbs": fill_gbs + ray_gbs}


CONFERENCE = {**{k + (False,): v for k, v in _PLAIN.items()}, **{k + (True,): v for k, v in _TREELETS.items()}}


#: Issue 13/16's tolerance of a published cell: hit rates within 10 points, the rest within 35%.
HIT_POINTS, RELATIVE = 10.0, 0.35

#: The cells the design's unpublished inputs are read from (calibration), not validated on: the
#: L1 bandwidths (through bytes per ray), the latency without treelets (through rays in flight)
#: and the ray column (through the design's accounting) of every configuration: 28 of 88.
CALIBRATION_KEYS = ("l1_bw_vertices_gbs", "l1_bw_nodes_gbs", "ray_gb_per_frame")
CALIBRATION_PLAIN_KEYS = ("latency_cycles",)

#: Which of our figures a published cell is compared with: the published ray and memory columns
#: follow the design's accounting of ray traffic (rtecl.engine.report.DESIGN_RECORD_BYTES).
COMPARED_WITH = {"ray_gb_per_frame": "ray_gb_frame_published_reading",
                 "mem_bw_published_reading": "mem_bw_design_accounting"}


def cells() -> list[tuple[tuple, str, float]]:
    """Every published Conference cell: ((shader, l2, treelets), record key, value); 88."""
    return [(config, key, value) for config, figures in CONFERENCE.items() for key, value in figures.items()]


def calibration(config: tuple, key: str) -> bool:
    """Whether cell (config, key) is a calibration cell (``CALIBRATION_KEYS``)."""
    return key in CALIBRATION_KEYS or (key in CALIBRATION_PLAIN_KEYS and not config[2])


def within(key: str, ours: float | None, published: float) -> bool:
    """Whether ``ours`` is within issue 13/16's tolerance of the published ``published``."""
    if ours is None:
        return False
    if key.startswith(("l1_hit", "l2_hit")):
        return abs(ours - published) <= HIT_POINTS
    return abs(ours - published) <= RELATIVE * abs(published)


def invariants(figures: dict) -> dict:
    """The machine-independent figures a configuration's published cells imply: L1 node and
    vertex bytes per ray (bandwidth over throughput), and rays in flight (Little's law: latency
    x throughput, at SPEC's 2 GHz)."""
    tput = figures["throughput_mrays"] * 1e6
    return {"node_bytes_per_ray": figures["l1_bw_nodes_gbs"] * 1e9 / tput,
            "vertex_bytes_per_ray": figures["l1_bw_vertices_gbs"] * 1e9 / tput,
            "rays_in_flight_mean": figures["latency_cycles"] * tput / 2e9}


def implied_crossings(figures: dict) -> float:
    """Treelet crossings per ray that the published ray column implies under the design's
    accounting: one 32 B store per ray into the input queue and one per crossing."""
    from rtecl.engine.report import DESIGN_RECORD_BYTES

    return figures["ray_gb_per_frame"] * 1e9 / DESIGN_RECORD_BYTES / FRAME_RAYS - 1
