"""Two OpenCL runtimes, one answer: the frames of ``cross_runtime.FRAMES`` give every counter,
every pixel and every functional hit bit for bit the same on every device that builds.

Three ways, by what the machine has:
- live, on every other device that builds (PoCL and Intel's CPU runtime where both build; a GPU);
- against PoCL under user-mode emulation of an older CPU, where PoCL cannot build natively (AMD
  family 26) and qemu-user is installed (``apt-get install qemu-user``): started in the
  background when the session's tests are collected (conftest.py), so it runs beside them;
- against PoCL's record (tests/data/cross_runtime_pocl.json), everywhere: a guard that also
  flags a change of the model's counters (re-record it then: cross_runtime.py's docstring).
"""

import json
from pathlib import Path

import pytest

import conftest
import cross_runtime

HERE = Path(__file__).resolve().parent
RECORD = HERE / "data" / "cross_runtime_pocl.json"


@pytest.fixture(scope="module")
def suite_outcomes(rt):
    """The frames on the suite's device, once per module."""
    return cross_runtime.outcomes(rt)


def test_every_runtime_gives_the_same_frames(rt, other_rt, suite_outcomes):
    diff = cross_runtime.differences(suite_outcomes, cross_runtime.outcomes(other_rt))
    assert not diff, f"{rt.label} against {other_rt.label}:\n" + "\n".join(diff[:20])


def test_frames_match_pocls_record(rt, suite_outcomes):
    rec = json.loads(RECORD.read_text())
    assert rec["frames"] == list(cross_runtime.FRAMES), "the frames changed: re-record (cross_runtime.py)"
    diff = cross_runtime.differences(rec["outcomes"], cross_runtime.compact(suite_outcomes))
    where = rec["provenance"]
    assert not diff, (f"{rt.label} against PoCL's record ({where['runtime']} on {where['cpu']}, model "
                      f"{rec['model_version']}; if the model's counters changed on purpose, re-record it):\n"
                      + "\n".join(diff[:20]))


def test_pocl_under_emulation_gives_the_same_frames(rt, suite_outcomes, request):
    job = request.config.stash.get(conftest.EMULATED_POCL, None)
    if job is None:
        pytest.skip("the emulated run was not started (conftest.py)")
    if isinstance(job, str):
        pytest.skip(job)
    emulated = job.record()
    assert emulated["provenance"]["platform"] == "Portable Computing Language"
    diff = cross_runtime.differences(emulated["outcomes"], cross_runtime.compact(suite_outcomes))
    assert not diff, f"PoCL under emulation against {rt.label}:\n" + "\n".join(diff[:20])
