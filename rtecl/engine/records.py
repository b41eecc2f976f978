"""Records of the cycle-level engine, declared once as numpy dtypes and mirrored field for field
by ``kernels/engine_layouts.h`` (``tests/test_layouts.py`` checks sizeof and every offset on the
device), plus the engine's enumerations, which the kernel receives as build-time macros.

Byte accounting (SPEC §5): a record that crosses main memory is counted at its *hardware* size,
the bytes of the fields the modelled machine stores. Fields only the simulator needs (cycle
stamps, the bound on what a result spawns, links of the software pool, padding) are listed in
``SIMULATOR_FIELDS`` and not counted; ``hardware_bytes`` gives the counted size.
"""

from __future__ import annotations

import enum

import numpy as np

from rtecl.engine.config import PACKET
from rtecl.layouts import F4, HIT, RAY, RAY_PRE, U4, U8, record_dtype
from rtecl.queues import QUEUE_RAY, RESULT


#: A stack entry of a 4-ray thread (36 B, SPEC §1.1): node ref, then near and far per ray.
STACK_ENTRY = record_dtype([("ref", U4), ("near", F4, PACKET), ("far", F4, PACKET)], 36)

#: One way of a cache set (8 B, on chip): the line number held (0xFFFFFFFF: empty), its tag's
#: bit 30 set while the line's fill may still be in flight (kernels/engine_cache.h INFLIGHT), and
#: its age (its rank in the set by last use, 0 the most recent: a true LRU order; an empty set's
#: ages are ways - 1 down to 0, so its ways fill in order). What a lookup reads of every way.
CACHE_WAY = record_dtype([("tag", U4), ("age", U4)], 8)
#: Beside each way, the cycle its last fill arrives (later than now: a miss in flight, which later
#: requests for the line merge with); read only while the way's tag says it may be in flight, so
#: that the ways a lookup reads take half the host's memory they took with it.
CACHE_FILL = record_dtype([("ready", U8)], 8)
CACHE_EMPTY = 0xFFFFFFFF

#: An engine thread of 4 rays (lanes) between launches. ``state``: a ThreadState; ``flags``
#: (kernels/engine_layouts.h ThreadFlag); ``ref``/``sp``: its node and its stack depth;
#: ``since``: when an idle thread became idle;
#: ``treelet``: the one it traverses. Per lane: ``lane_state`` (LaneState), the ray as loaded
#: (``ray``, in world space, to store it again and to leave a bottom tree), ``inst`` its space
#: (0 world, k + 1 inside instance k), ``slot`` its queue record in the treelet pool (0xFFFFFFFF:
#: none), ``lane_sp`` the depth of its own stack (defer crossing). Unused lanes have near > far.
#: The fields are in the order the passes use them, so that one touches few of the simulating
#: CPU's 64 B lines: a traversal pass the first four (the registers and the intervals in the
#: first, then the hits found so far and the rays' slab terms, the triangle test's terms beside
#: them), a geometry pass the first seven (those, the rays' bounds and flags, the hits); with 8
#: units the records outgrow its first-level cache (Conference 128x128x16, 8 units, PoCL under
#: cachegrind: 118.1 -> 105.0 first-level read misses a ray, where a traversal pass touched five
#: lines). ``pad_end`` makes a record 10 whole lines, so that each starts a line; every per-lane
#: array starts 16 B aligned.
ENGINE_THREAD = record_dtype(
    [
        ("ready", U8), ("state", U4), ("flags", U4), ("ref", U4), ("sp", U4), ("treelet", U4), ("nrays", U4),
        ("near", F4, PACKET), ("far", F4, PACKET),
        ("best_t", F4, PACKET), ("pre", RAY_PRE, PACKET),
        ("inst", U4, PACKET), ("tmax", F4, PACKET),
        ("tmin", F4, PACKET), ("rflags", U4, PACKET), ("lane_state", U4, PACKET), ("id", U4, PACKET),
        ("hit", HIT, PACKET),
        ("spawn", U4, PACKET), ("slot", U4, PACKET), ("lane_sp", U4, PACKET), ("ray", RAY, PACKET),
        ("since", U8), ("pad_end", U4, 6),
    ],
    10 * 64,
)

#: A ray's stack entry in its queue record (16 B; counted 12 B: a node, the ray's interval
#: there; ``inst``, the space the ray is in there, only on two-level images).
TREELET_ENTRY = record_dtype([("ref", U4), ("near", F4), ("far", F4), ("inst", U4)], 16)

#: A ray's queue record in the treelet pool (68 B; counted 60 B: the ray, its id and flags, its
#: hit so far, the depth of its stack, whose entries lie beside it). ``next``: the next free
#: record while it is free (the pool's free list; 0xFFFFFFFF ends it); ``spawn`` as in QUEUE_RAY.
TREELET_RAY = record_dtype([("ray", RAY), ("id", U4), ("flags", U4), ("hit", HIT), ("sp", U4),
                            ("next", U4), ("spawn", U4)], 68)
LIST_END = 0xFFFFFFFF

#: A treelet queue's registers (16 B): where its first record is and where the next one goes
#: (positions in its QUEUE_CHUNKs, chunk << 4 | index), and the number of rays in it.
TREELET_QUEUE = record_dtype([("head", U4), ("tail", U4), ("size", U4), ("pad", U4)], 16)

#: A piece of a treelet queue (64 B, the simulator's own: the hardware's queue is the FIFO its
#: pointer updates describe, QUEUE_POINTER): the pool slots of 15 records in queue order, and
#: the chunk that goes on (while free: the next free chunk; 0xFFFFFFFF ends the free list).
#: Held in order, a queue's next records are known without following links, so that a pop can
#: have the simulating CPU fetch them ahead (kernels/engine_queues.h).
QUEUE_CHUNK = record_dtype([("slot", U4, 15), ("next", U4)], 64)
CHUNK_SLOTS = QUEUE_CHUNK.fields["slot"][0].shape[0]

#: A queue's head or tail index (4 B): one is written for every record moved in or out.
QUEUE_POINTER = np.dtype(U4)

#: Registers the units share, between launches (128 B). The input queue is a ring of
#: ``ring_slots`` QUEUE_RAY records with monotonic counts: ``[ring_head, ring_stored)`` are
#: stored in the queue (at most ``capacity``), ``[ring_stored, ring_tail)`` wait for room on
#: the device, and ``host_waiting`` more on the host. ``res_count`` results are in the result
#: buffer for the host (it empties it at each launch); ``res_written`` results were ever
#: written: the next goes to slot ``res_written % res_cap`` of the machine's result queue, the
#: address its transfer books (kernels/engine_io.h write_result), wherever launches end. The
#: results written since the host last shaded make the shader store ``spawn_exact`` rays and at
#: most ``spawn_bound`` more.
#: ``stop`` says why the last launch returned (EngineStop), ``shade_cause`` what a SHADE stop
#: waits for (ShadeCause); ``error_ray`` names the ray of an error. Treelets: ``active`` the
#: treelet the lazy scheduler's units load from (0xFFFFFFFF: none); the pool's free records
#: are the list from ``pool_free`` (released since it last grew), then ``pool_fresh`` up to
#: ``pool_cap`` (never used), then the list from ``pool_rest`` (left when it grew);
#: ``pool_used`` records are in use, ``queued`` rays in the treelet queues.
#: ``prepared_ids``: ray ids below it may have rays prepared ahead (Engine.prepare);
#: ``resume_unit``: the unit a launch stopped in (the units before it have run its last cycle);
#: ``resume_phase``: 0, or that unit had done its IO unit's part of that cycle (a STORE stop
#: after a load; kernels/engine.cl unit_cycle keeps which passes were due then);
#: ``chunk_free``: the first free QUEUE_CHUNK.
ENGINE_STATE = record_dtype(
    [
        ("now", U8), ("ring_head", U8), ("ring_stored", U8), ("ring_tail", U8), ("res_written", U8),
        ("ring_slots", U4), ("capacity", U4), ("res_count", U4), ("res_cap", U4),
        ("host_waiting", U4), ("spawn_exact", U4), ("spawn_bound", U4), ("stop", U4),
        ("error_ray", U4), ("shade_cause", U4), ("active", U4), ("n_treelets", U4),
        ("pool_free", U4), ("pool_used", U4), ("pool_cap", U4), ("queued", U4),
        ("prepared_ids", U4), ("resume_unit", U4), ("chunk_free", U4), ("pool_fresh", U4),
        ("pool_rest", U4), ("resume_phase", U4),
    ],
    8 * 5 + 4 * 22,
)

#: One unit's registers between launches (32 B): when its traversal unit, geometry unit and IO
#: unit can next issue, and the treelet its IO unit loads from (per-unit schedulers).
UNIT_STATE = record_dtype([("trav_free", U8), ("geom_free", U8), ("io_free", U8), ("active", U4),
                           ("pad", U4)], 32)

#: Busy intervals a calendar holds (kernels/engine_memory.h calendar_book); one more is room
#: for a booking before the two closest intervals are joined.
CALENDAR_SLOTS = 16

#: When a memory channel or an L2 bank is busy (280 B): ``used`` sorted, disjoint intervals
#: [start, end) in 1/65536 cycles.
CALENDAR = record_dtype([("start", U8, CALENDAR_SLOTS + 1), ("end", U8, CALENDAR_SLOTS + 1), ("used", U4),
                         ("pad", U4)], 8 * 2 * (CALENDAR_SLOTS + 1) + 8)

#: A main-memory channel or an L2 bank (296 B): its calendar, the bytes (a bank: accesses) it
#: has served, its open row (channels with the open-row model).
MEMORY_CHANNEL = record_dtype([("calendar", CALENDAR), ("bytes", U8), ("open_row", U4), ("pad", U4)],
                              CALENDAR.itemsize + 16)

class EngineStop(enum.IntEnum):
    """Why a launch returned (``ENGINE_STOP_*`` in the kernel)."""

    LAUNCH = 0  #: it ran its cycles
    IDLE = 1  #: nothing more can happen until the host acts: every queue is empty
    SHADE = 2  #: a decision needs the rays the shader is yet to store, or the host's waiting rays
    RESULTS = 3  #: the result buffer is full
    OVERFLOW = 4  #: a thread's stack overflowed (spilling off)
    RAY_STACK = 5  #: a ray's own stack overflowed
    POOL = 6  #: the treelet pool needs more records (the host grows it and goes on)


class ShadeCause(enum.IntEnum):
    """What an ``EngineStop.SHADE`` stop waits for (``SHADE_*``): the rays the shader is yet to
    store for results already out could change it."""

    DECISION = 0  #: a scheduler decision
    LOAD = 1  #: a thread that would find fewer than 4 rays in the input queue
    IDLE = 2  #: idle threads, and no queue holds a ray
    #: finite memory bandwidth: a store the host owes would enter the input queue now, so it
    #: crosses the channels before anything the engine books later (kernels/engine_queues.h)
    STORE = 3


class ThreadState(enum.IntEnum):
    """What an engine thread waits for (``THREAD_*``)."""

    IDLE = 0  #: no rays: the IO unit may load it
    TRAV = 1  #: the traversal unit
    GEOM = 2  #: the geometry unit
    DONE = 3  #: its rays are finished or leave: the IO unit writes or stores them


class LaneState(enum.IntEnum):
    """One of a thread's 4 rays (``LANE_*``)."""

    EMPTY = 0  #: no ray in this lane
    ACTIVE = 1  #: the ray is in the thread
    STORED = 2  #: the ray stopped at a treelet boundary and is stored in a queue
    RETIRED = 3  #: its thread finished: its result is written, or it is stored for its next treelet


class EventKind(enum.IntEnum):
    """Kinds of recorded events (``EVENT_*``): cache requests (value: byte address) and, with
    treelets, loads and scheduler decisions (the kinds from SWITCH on)."""

    L1_NODE = 0
    L1_VERTEX = 1
    L2 = 2
    LOAD = 3  #: with treelets, every load of a thread: value: the treelet whose queue it takes (0: the root's, input queue included)
    SWITCH = 4  #: value: the treelet switched to
    SWITCH_SIZE = 5  #: value: its queue size then
    QUEUE_SIZE = 6  #: with at most 64 treelets, before each switch: every queue's size
    SWITCH_UNIT = 7  #: value: the unit that switches (before its SWITCH)
    PREFETCH = 8  #: treelet prefetching: value: the byte address of each line a switch streams


#: Enumerations the kernel receives as macros PREFIX_NAME.
class RayCost(enum.IntEnum):
    """What the engine attributes to each ray when asked (``COST_*``; ``Engine(costs=...)``, the
    heat maps of ``rtecl simulate --heatmap``): a thread's shared costs (a node fetch, a geometry
    pass's vertex rows, the line requests and misses they make) split equally over its rays
    whose interval is open (those it tests; all its rays if none is), kept in twelfths so that a
    share of 1 to 4 rays is whole; a ray's own triangle tests (in twelfths too) and its latency
    (cycles, from its store into the input queue to its result, modulo 2^32)."""

    NODE_BYTES = 0  #: bytes of nodes (and fetched leaf records) from the L1 node cache
    VERTEX_BYTES = 1  #: bytes of vertex rows (index records, instance matrix rows) from the L1 vertex cache
    L1_REQUESTS = 2  #: L1 line requests (node and vertex)
    L1_NODE_MISSES = 3  #: L1 node cache requests that missed (a fill each; merged ones not)
    L1_VERTEX_MISSES = 4  #: L1 vertex cache requests that missed
    L2_MISSES = 5  #: L2 accesses that missed (a fill from main memory each)
    NODE_FETCHES = 6  #: node fetches (each a node test of the whole thread)
    TRIANGLE_TESTS = 7  #: the ray's triangle tests
    LATENCY = 8  #: cycles from the ray's store to its result
    L1_MERGED = 9  #: L1 requests (node and vertex) that found their line still in flight (a merged miss)


#: The unit shared costs are kept in (``RayCost``): twelfths, whole for shares of 1 to 4 rays.
COST_SHARE = 12


ENUMS = {"ENGINE_STOP": EngineStop, "SHADE": ShadeCause, "THREAD": ThreadState, "LANE": LaneState,
         "EVENT": EventKind, "COST": RayCost}

#: Fields of each record that only the simulator needs (not counted as memory traffic).
SIMULATOR_FIELDS = {
    "QueueRay": ("spawn", "pad", "cycle"),
    "Result": ("spawn", "cycle"),
    "TreeletRay": ("next", "spawn"),
    "TreeletEntry": ("inst",),  # counted on two-level images: see hardware_bytes
}

#: All engine records mirrored in kernels/engine_layouts.h, by C struct name.
C_STRUCTS = {
    "QueueRay": QUEUE_RAY,
    "Result": RESULT,
    "EngineStackEntry": STACK_ENTRY,
    "CacheWay": CACHE_WAY,
    "CacheFill": CACHE_FILL,
    "EngineThread": ENGINE_THREAD,
    "EngineState": ENGINE_STATE,
    "UnitState": UNIT_STATE,
    "Calendar": CALENDAR,
    "MemoryChannel": MEMORY_CHANNEL,
    "TreeletEntry": TREELET_ENTRY,
    "TreeletRay": TREELET_RAY,
    "TreeletQueue": TREELET_QUEUE,
    "QueueChunk": QUEUE_CHUNK,
}


def hardware_bytes(struct: str, two_level: bool = False) -> int:
    """Counted size of record ``struct`` (a C struct name): its fields but the simulator's. A
    stack entry's space word counts only on two-level images, where a ray needs it."""
    dt = C_STRUCTS[struct]
    skip = set(SIMULATOR_FIELDS.get(struct, ()))
    if struct == "TreeletEntry" and two_level:
        skip.discard("inst")
    return sum(dt.fields[f][0].itemsize for f in dt.names if f not in skip)


def counted_sizes(two_level: bool = False) -> dict[str, int]:
    """Bytes counted per record moved through a main-memory queue (the README's table)."""
    return {
        "queue_ray": hardware_bytes("QueueRay"),
        "result": hardware_bytes("Result"),
        "treelet_ray": hardware_bytes("TreeletRay"),
        "treelet_entry": hardware_bytes("TreeletEntry", two_level),
        "queue_pointer": QUEUE_POINTER.itemsize,
    }


def enum_defines() -> tuple[tuple[str, str], ...]:
    """Build-time macros of ``ENUMS``: ENGINE_STOP_LAUNCH=0, THREAD_IDLE=0, ..."""
    return tuple((f"{prefix}_{m.name}", str(int(m))) for prefix, e in ENUMS.items() for m in e)
