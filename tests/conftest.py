"""Shared fixtures: the OpenCL runtime under test, an isolated cache, the benchmark scene folder."""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_SCENES = REPO.parent / "shared" / "scenes"


@pytest.fixture(scope="session")
def rt():
    """The runtime of the device the suite runs on (PYOPENCL_CTX / RTECL_DEVICE / default)."""
    from rtecl.device import runtime

    return runtime(os.environ.get("RTECL_DEVICE"))


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Builds and parsed scenes go to one cache per test session, never the user's folder."""
    monkeypatch.setenv("RTECL_CACHE", str(tmp_path_factory.getbasetemp() / "rtecl-cache"))


# The README's plain `pytest` must find the benchmark meshes where CI puts them.
os.environ.setdefault("RTECL_SCENES", str(SHARED_SCENES))
