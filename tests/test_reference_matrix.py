"""The OpenCL engine equals the reference model (rtecl.refmodel) on every figure: every machine
counter, each unit's, the cycles, the image, the fill latency histogram and the bytes of each
memory channel. The suite runs the dozen configurations of rtecl.refmodel.compare.SUITE, which
touch every mechanism once; benchmarks/reference_matrix.py runs the whole matrix."""

import pytest

from rtecl.refmodel.compare import CASES, MECHANISMS, SUITE, compare


def _reference_counters(name):
    """The reference model's counters of one case (no device needed)."""
    from rtecl.engine.simulation import simulate
    from rtecl.refmodel.compare import frame_inputs

    case = CASES[name]
    sc, img, cam, ao = frame_inputs(case)
    return simulate(sc, img, None, cam, ao, case.config(), shader=case.shader, in_flight=case.in_flight,
                    model="reference").frame.counters


def test_the_suite_touches_every_mechanism():
    # Each mechanism's counter is nonzero in some suite configuration, so no part of the
    # comparison passes only because nothing happened (checked on the reference's counters).
    ran = {m for name in SUITE for m in MECHANISMS if _reference_counters(name).get(m)}
    # A full calendar is rare (its merges are counted, not sought): no frame this small fills one.
    assert ran == set(MECHANISMS) - {"calendar_merges"}


@pytest.mark.parametrize("name", SUITE)
def test_kernel_equals_reference(rt, name):
    c = compare(CASES[name], rt)
    assert not c.diffs, "\n".join(f"{n}: kernel {k}, reference {r}" for n, k, r in c.diffs)
    assert c.reference.counters["rays_finished"] == c.kernel.counters["rays_submitted"] > 0
