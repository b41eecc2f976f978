"""What a frame and a machine may ask of the host and the device, refused before any work with
one line naming the option: the units' memory, the frame's ray ids and host memory, the bands
of a split frame, and the host cores there are."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from rtecl import queues as Q
from rtecl.engine import counters
from rtecl.engine import records as R
from rtecl.engine.config import EngineConfig
from rtecl.engine.memory import LATENCY_BINS
from rtecl.errors import InputError
from rtecl.outputs import check_host_memory

if TYPE_CHECKING:
    from rtecl.device import Runtime


def host_cores() -> int:
    """The host cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def check_units_fit(cfg: EngineConfig, rt: Runtime, stack_cap: int | None = None) -> None:
    """Refuse more units than the device's memory holds, naming the option (before any work)."""
    stack_cap = stack_cap or cfg.stack_entries
    per_unit = (cfg.threads * (R.ENGINE_THREAD.itemsize + stack_cap * R.STACK_ENTRY.itemsize)
                + sum(cfg.sets(c) * cfg.cache_geometry(c)[1] for c in ("l1_node", "l1_vertex"))
                * (R.CACHE_WAY.itemsize + R.CACHE_FILL.itemsize)
                + LATENCY_BINS * 8)
    need = per_unit * cfg.units
    have = min(rt.device.global_mem_size // 2, rt.device.max_mem_alloc_size)
    if per_unit > have:
        raise InputError(f"one unit needs {per_unit / 2**20:.0f} MiB (threads={cfg.threads}, stack_entries="
                         f"{stack_cap}, l1_node_kb={cfg.l1_node_kb}, l1_vertex_kb={cfg.l1_vertex_kb}), more "
                         f"than the {have / 2**20:.0f} MiB of {rt.label}'s memory a simulation may use")
    if need > have:
        raise InputError(f"--units {cfg.units}: the units need {need / 2**20:.0f} MiB, more than "
                         f"{have / 2**20:.0f} MiB of {rt.label}'s memory; at most {have // per_unit} "
                         f"units fit")
    local_per_unit = len(counters.NAMES) * 8  # each unit's counters, in local memory while a launch runs
    local_have = rt.device.local_mem_size - R.ENGINE_STATE.itemsize
    if local_per_unit * cfg.units > local_have:
        raise InputError(f"--units {cfg.units}: the units' counters need {local_per_unit * cfg.units} B of "
                         f"local memory, more than the {local_have} B {rt.label} has for them; at most "
                         f"{local_have // local_per_unit} units fit")


def check_parts(pixels: int, parts: int, align: int = EngineConfig.PACKET) -> int:
    """Refuse more bands than a frame of ``pixels`` has packets; the most it can have."""
    most = -(-pixels // align)
    if not 1 <= parts <= most:
        raise InputError(f"--parts {parts}: expected 1 to {most:,} (a band is at least one packet of "
                         f"{align} of the frame's {pixels:,} pixels)")
    return most


def frame_host_bytes(pixels: int, spp: int, batch: int | None = None, parts: int = 1) -> int:
    """A lower bound on the host memory of a simulated AO frame: the camera's rays (built in
    float64, kept in float32: 96 B a pixel); per band simulated at once (``parts``,
    rtecl.engine.bands), the shader's primary hit and AO frame per pixel (64 B), the frame
    loop's submit cycle and return count per ray id and the prepared rays' links (13 B); and
    one batch's AO rays as queue records with their float32 rays and sample indices, once as
    the shader makes them and once prepared ahead (with their ids)."""
    ids = pixels * (1 + spp)
    batch = min(batch or pixels, -(-pixels // parts))
    return pixels * 96 + parts * (pixels * 64 + ids * 13) + batch * spp * (2 * Q.QUEUE_RAY.itemsize + 32 + 16 + 4)


def check_frame(width: int, height: int, spp: int, batch: int | None = None, parts: int = 1) -> None:
    """Refuse, before any work, a frame whose ray ids do not fit a queue record's 32-bit id or
    whose arrays do not fit the host's memory."""
    pixels = width * height
    check_parts(pixels, parts)
    what = f"--width {width} --height {height} --spp {spp}" + (f" --parts {parts}" if parts > 1 else "")
    ids, id_limit = pixels * (1 + spp), 1 << (8 * Q.QUEUE_RAY["id"].itemsize)
    if ids > id_limit:
        raise InputError(f"{what}: {ids:,} rays, more than the {id_limit:,} a frame can number "
                         f"(a queue record's id is {8 * Q.QUEUE_RAY['id'].itemsize} bits)")
    at_once = min(parts, host_cores())
    check_host_memory(frame_host_bytes(pixels, spp, batch, at_once), f"{what}: a frame of {pixels:,} pixels")


#: Rays the reference model (rtecl.refmodel) traces in about a minute on one core: about 220 a
#: second on the default scene (the furnished room, docs/measurements.md), more on smaller ones.
REFERENCE_RAYS_PER_MINUTE = 12_000


def check_reference_rays(rays: int) -> None:
    """Refuse a ray stream the reference model cannot run in about a minute."""
    if rays > REFERENCE_RAYS_PER_MINUTE:
        raise InputError(f"--model reference: --rays holds {rays:,} rays, more than the {REFERENCE_RAYS_PER_MINUTE:,} "
                         "it runs in about a minute")


def check_reference_frame(width: int, height: int, spp: int, share: float = 1.0) -> None:
    """Refuse a frame the reference model cannot run in about a minute, saying how large it may
    be; ``share``: the frames it runs, as a multiple of the whole one (a sampled frame's
    fraction times its replicates)."""
    rays = int(width * height * (1 + spp) * share)
    if rays > REFERENCE_RAYS_PER_MINUTE:
        side = int((REFERENCE_RAYS_PER_MINUTE / (1 + spp)) ** 0.5)
        raise InputError(f"--model reference: --width {width} --height {height} --spp {spp} is {rays:,} rays, more "
                         f"than the {REFERENCE_RAYS_PER_MINUTE:,} it runs in about a minute (e.g. --width {side} "
                         f"--height {side} at --spp {spp})")
