"""Shared fixtures: the OpenCL runtime under test, the other devices to compare it with, an
isolated cache, the benchmark scene folder.

The suite runs on one device: ``RTECL_DEVICE`` (an index or name part), else the devices
PyOpenCL's convention picks (``PYOPENCL_TEST=intel``, ``=portable``, ``=nvidia``: each picked
device runs the whole suite), else rtecl's default device. Every other device is compared with
it by ``test_cross_runtime.py``. A device that cannot build rtecl's kernels is not dropped: its
tests are reported as skipped with the driver's reason (PyOpenCL's convention: a gap is marked).
"""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_SCENES = REPO.parent / "shared" / "scenes"


def _param(i: int, dev):
    """A pytest parameter for device index ``i``: skipped, with the reason, where it cannot build."""
    from rtecl.device import label
    from rtecl.opencl.probe import is_emulator, probe

    ident = f"{dev.name.strip()}[{dev.platform.name.strip()}]".replace(" ", "_")
    found = probe(dev)
    if not found.ok:
        return pytest.param(str(i), id=ident, marks=pytest.mark.skip(
            reason=f"device {i}, {label(dev)}, cannot build rtecl's kernels: {found.reason}"))
    if is_emulator(dev):
        return pytest.param(str(i), id=ident, marks=pytest.mark.skip(
            reason=f"device {i}, {label(dev)}, is an emulator: never the default, and the engine does not "
                   f"build there (rtecl devices)"))
    return pytest.param(str(i), id=ident)


def _suite_devices() -> list:
    """Parameters of the devices the whole suite runs on (the module's docstring)."""
    from rtecl.device import all_devices, choose_device, find_device
    from rtecl.errors import RteclError

    try:
        devs = all_devices()
        if os.environ.get("RTECL_DEVICE"):
            i = find_device(os.environ["RTECL_DEVICE"], devs)[0]
            return [_param(i, devs[i])]
        if os.environ.get("PYOPENCL_TEST"):
            from pyopencl.tools import get_test_platforms_and_devices

            try:
                picked = {d.int_ptr for _, ds in get_test_platforms_and_devices() for d in ds}
            except RuntimeError as e:  # PYOPENCL_TEST names no device here
                raise pytest.UsageError(f"PYOPENCL_TEST={os.environ['PYOPENCL_TEST']!r}: {e}") from None
            return [_param(i, d) for i, d in enumerate(devs) if d.int_ptr in picked]
        chosen = choose_device(None)
    except RteclError as e:
        raise pytest.UsageError(f"no OpenCL device to test on: {e}") from None
    return [_param(next(i for i, d in enumerate(devs) if d.int_ptr == chosen.int_ptr), chosen)]


def _other_devices(suite: list) -> list:
    """Parameters of every device the suite does not run on, or one skipped parameter saying
    there is none."""
    from rtecl.device import all_devices, label

    on = {p.values[0] for p in suite}
    devs = all_devices()
    others = [_param(i, d) for i, d in enumerate(devs) if str(i) not in on]
    if others:
        return others
    names = "; ".join(f"{i}: {label(d)}" for i, d in enumerate(devs))
    return [pytest.param(None, id="none", marks=pytest.mark.skip(
        reason=f"no second OpenCL device to compare with ({names})"))]


SUITE_DEVICES = _suite_devices()
OTHER_DEVICES = _other_devices(SUITE_DEVICES)


@pytest.fixture(scope="session", params=SUITE_DEVICES)
def rt(request):
    """The runtime of each device the suite runs on: every test that takes it runs once per
    such device."""
    from rtecl.device import runtime

    return runtime(request.param)


@pytest.fixture(scope="session", params=OTHER_DEVICES)
def other_rt(request):
    """The runtime of each device the suite does not run on (compared with ``rt``)."""
    from rtecl.device import runtime

    return runtime(request.param)


#: The background run of PoCL under emulation (cross_runtime.EmulatedPoCL), or why there is none.
EMULATED_POCL = pytest.StashKey()


def pytest_collection_finish(session):
    """Start PoCL under emulation now, if its test is to run, so that it runs beside the others."""
    if any(item.originalname == "test_pocl_under_emulation_gives_the_same_frames" for item in session.items):
        import tempfile

        from cross_runtime import EmulatedPoCL

        folder = Path(tempfile.mkdtemp(prefix="rtecl-emulated-pocl-"))
        session.config.stash[EMULATED_POCL] = EmulatedPoCL.start(folder)


def pytest_sessionfinish(session):
    job = session.config.stash.get(EMULATED_POCL, None)
    if job is not None and not isinstance(job, str):
        job.stop()


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Builds and parsed scenes go to one cache per test session, never the user's folder."""
    monkeypatch.setenv("RTECL_CACHE", str(tmp_path_factory.getbasetemp() / "rtecl-cache"))


# The README's plain `pytest` must find the benchmark meshes where CI puts them.
os.environ.setdefault("RTECL_SCENES", str(SHARED_SCENES))
