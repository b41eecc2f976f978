"""Per-pixel figures of a simulated frame (``rtecl simulate --heatmap F --heatmap-of Q``), from the
per-ray costs the engine attributes (``Engine(costs=...)``, ``RayCost``, kernels/engine_costs.h):
each pixel's quantity summed over its rays. A thread's shared costs (a node fetch, a geometry
pass's rows, the misses they make) are split equally over its rays whose interval is open.

Energy per pixel is the dynamic energy its rays' costs imply under an energy preset
(rtecl.engine.energy): L1 line requests and fills, L2 accesses and fills, main-memory fills (a
line each, with its activate), node tests (the thread's plane tests, shared) and triangle
tests. Leakage is not per pixel, and the ray records' own traffic through the queues (the
record energy and its memory bytes) is not attributed either, so the pixels' energies add up to
less than the frame's (``dynamic_share`` says how much).
"""

from __future__ import annotations

import numpy as np

from rtecl.engine.config import EngineConfig
from rtecl.engine.energy import EnergyConfig
from rtecl.engine.records import COST_SHARE, PACKET, RayCost

#: The quantities a heat map shows: name -> its unit.
QUANTITIES = {"nodes": "node bytes", "vertices": "vertex bytes", "misses": "L1 misses and merged misses",
              "latency": "cycles",
              "energy": "nJ"}


def ray_energy_pj(costs: np.ndarray, cfg: EngineConfig, planes: int, e: EnergyConfig) -> np.ndarray:
    """Each ray's dynamic energy (pJ, float64) from its costs (uint32 (ids, RayCost))."""
    c = costs.astype(np.float64)
    share = c / COST_SHARE
    k = RayCost
    l1_misses = share[:, k.L1_NODE_MISSES] + share[:, k.L1_VERTEX_MISSES]
    pj = (share[:, k.L1_REQUESTS] + l1_misses) * e.l1_line_pj
    if cfg.l2:
        pj += (l1_misses + share[:, k.L2_MISSES]) * e.l2_access_pj
        pj += share[:, k.L2_MISSES] * (cfg.l2_line * e.dram_pj_per_byte + e.dram_activate_pj)
    else:
        pj += share[:, k.L1_NODE_MISSES] * (cfg.l1_node_line * e.dram_pj_per_byte + e.dram_activate_pj)
        pj += share[:, k.L1_VERTEX_MISSES] * (cfg.l1_vertex_line * e.dram_pj_per_byte + e.dram_activate_pj)
    pj += share[:, k.NODE_FETCHES] * planes * PACKET * e.plane_test_pj
    pj += share[:, k.TRIANGLE_TESTS] * e.triangle_test_pj
    return pj


def ray_values(costs: np.ndarray, quantity: str, cfg: EngineConfig, planes: int, e: EnergyConfig) -> np.ndarray:
    """Each ray's ``quantity`` (a key of ``QUANTITIES``), float64."""
    k = RayCost
    if quantity == "nodes":
        return costs[:, k.NODE_BYTES] / COST_SHARE
    if quantity == "vertices":
        return costs[:, k.VERTEX_BYTES] / COST_SHARE
    if quantity == "misses":  # fills and merged misses alike: requests that found no line there
        return (costs[:, k.L1_NODE_MISSES].astype(np.float64) + costs[:, k.L1_VERTEX_MISSES]
                + costs[:, k.L1_MERGED]) / COST_SHARE
    if quantity == "latency":
        return costs[:, k.LATENCY].astype(np.float64)
    return ray_energy_pj(costs, cfg, planes, e) / 1e3


def pixel_values(values: np.ndarray, pixel_of: np.ndarray, pixels: int) -> np.ndarray:
    """Per pixel, the sum of its rays' ``values`` (``pixel_of``: each ray id's pixel)."""
    return np.bincount(pixel_of, weights=values, minlength=pixels)[:pixels]


def dynamic_share(pixel_energy_nj: np.ndarray, frame_energy: dict) -> float:
    """The share of the frame's energy (``frame_energy``: rtecl.engine.energy.frame_energy's)
    that the pixels' energies account for."""
    return float(pixel_energy_nj.sum() * 1e-9 / frame_energy["total_j"]) if frame_energy["total_j"] else 0.0
