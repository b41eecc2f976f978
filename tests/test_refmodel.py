"""The reference model (rtecl/refmodel, docs/reference_rules.md) beyond the matrix
(tests/test_reference_matrix.py): the scheduler's whole sequence of loads and switches with more
treelets than the kernel's QUEUE_SIZE events cover (tests/test_reference_matrix.py has treelets on
a two-level image)."""

import dataclasses

import pytest

from rtecl.engine.config import EngineConfig

def _load_sequence(events):
    """The kernel's loads, in order: the treelet of each (EventKind.LOAD)."""
    from rtecl.engine import records as R

    return [int(v) for v in events[events[:, 0] == R.EventKind.LOAD, 1]]


def _switch_sequence(events):
    """The kernel's switches, in order: (unit, treelet, its size) (SWITCH_UNIT, SWITCH,
    SWITCH_SIZE)."""
    from rtecl.engine import records as R

    at = list(events[events[:, 0] == R.EventKind.SWITCH_UNIT, 1])
    to = list(events[events[:, 0] == R.EventKind.SWITCH, 1])
    size = list(events[events[:, 0] == R.EventKind.SWITCH_SIZE, 1])
    return [(int(u), int(t), int(n)) for u, t, n in zip(at, to, size, strict=True)]


@pytest.mark.parametrize("scheduler", ["lazy", "lazy-per-unit", "largest"])
def test_every_treelet_load_equals_the_reference(rt, scheduler):
    """The scheduler check for any number of treelets: the whole sequence of loads (which
    queue each thread's load took), not only the switches, and every counter."""
    import numpy as np

    from rtecl.accel import build
    from rtecl.accel.treelets import partition
    from rtecl.camera import camera_for
    from rtecl.engine.engine import Engine
    from rtecl.engine.frame import machine_counters, run_frame
    from rtecl.host.ao import AOParams
    from rtecl.host.shaders import SHADERS
    from rtecl.procedural import BUILTIN_SCENES
    from rtecl.refmodel.engine import ReferenceEngine

    sc = BUILTIN_SCENES["room"](0.002)
    img, ao = build(sc, "bkd"), AOParams(spp=2, seed=0)
    cam = dataclasses.replace(camera_for(sc), width=10, height=10)
    relaid, tl = partition(img, 512, "greedy")
    assert tl.count > 64  # more than the kernel's QUEUE_SIZE events cover
    cfg = EngineConfig(treelets=True, scheduler=scheduler, units=2)
    eng = Engine(relaid, rt, cfg, event_capacity=1 << 22, treelets=tl)
    frame = run_frame(eng, SHADERS["tail"](sc, cam.rays(), ao), ahead=False)
    events = eng.events()
    assert len(events) < 1 << 22
    with np.errstate(all="ignore"):  # as the kernel's IEEE arithmetic: infinities are expected
        ref = ReferenceEngine(relaid, cfg, treelets=tl).run(SHADERS["tail"](sc, cam.rays(), ao))
    assert _load_sequence(events) == [t for _, _, t in ref.loads]
    assert len(ref.loads) == frame.counters["threads_loaded"] and len({t for _, _, t in ref.loads}) > 10
    assert _switch_sequence(events) == [(u, t, n) for _, u, t, n in ref.switches]
    assert len(ref.switches) == frame.counters["queue_switches"] > 10
    kc = machine_counters(frame.counters)
    assert {n: v for n, v in kc.items() if n in ref.counters and v != ref.counters[n]} == {}
    assert frame.unit_counters == ref.unit_counters
    assert frame.cycles == ref.cycles
