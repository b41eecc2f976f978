"""Builds split over forked processes (``rtecl.accel.sah_parts``, ``RTECL_BUILD_PROCESSES``) give the
very trees and image bytes of a build in one process."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

from rtecl.accel import ACCELS, STRUCTURES, BuildParams, forked, sah, sah_parts
from rtecl.errors import InputError
from rtecl.procedural import BUILTIN_SCENES

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.fixture(scope="module")
def forest():
    return BUILTIN_SCENES["foliage"](0.05)  # 10k triangles, 4 shared meshes


@pytest.fixture
def fork_any_size(monkeypatch):
    """Fork even for the small test scenes."""
    monkeypatch.setattr(sah, "FORK_MIN_TRIANGLES", 0)


def _fields(tree):
    return {f.name: getattr(tree, f.name) for f in dataclasses.fields(tree)}


@pytest.mark.parametrize("effective_boxes,leaf", [(True, 1), (False, 4), (False, 16)])
def test_trees_equal_for_any_process_count(forest, fork_any_size, effective_boxes, leaf):
    model = sah.CostModel(effective_boxes, leaf, 1.0, 1.0)
    one = _fields(sah.build_tree(forest.triangles, model, 32, processes=1))
    for processes in (2, 3):
        reached = []
        other = _fields(sah.build_tree(forest.triangles, model, 32, on_level=reached.append,
                                       processes=processes))
        for name, value in one.items():
            assert value.dtype == other[name].dtype and np.array_equal(value, other[name]), name
        assert sum(reached) == forest.triangle_count and min(reached) >= 0


def test_images_equal_for_any_process_count(forest, fork_any_size, monkeypatch):
    params = BuildParams(bins=8)
    for name in ACCELS:
        images = []
        for processes in ("1", "2"):
            monkeypatch.setenv(sah_parts.PROCESSES_ENV, processes)
            images.append(ACCELS[name](forest, params))
        assert np.array_equal(images[0].to_bytes(), images[1].to_bytes()), name
    assert set(STRUCTURES) < set(ACCELS)  # the two-level variants were built too


def test_a_failing_worker_raises_in_the_caller(forest, fork_any_size, monkeypatch):
    caller, split, fork = os.getpid(), sah._split_level, forked.Forked.__init__
    workers = []

    def split_level(*args):
        if os.getpid() != caller:
            raise ArithmeticError("worker failed")
        return split(*args)

    def forking(self, fn):
        fork(self, fn)
        workers.append(self.pid)

    monkeypatch.setattr(sah, "_split_level", split_level)
    monkeypatch.setattr(forked.Forked, "__init__", forking)
    with pytest.raises(ArithmeticError, match="worker failed"):
        sah.build_tree(forest.triangles, sah.CostModel(False, 4, 1.0, 1.0), 32, processes=2)
    assert len(workers) == 1
    with pytest.raises(ChildProcessError):
        os.waitpid(workers[0], os.WNOHANG)  # reaped: no zombie left behind


def test_without_a_fork_to_spare_the_caller_grows_every_part(forest, fork_any_size, monkeypatch):
    model = sah.CostModel(False, 4, 1.0, 1.0)
    one = _fields(sah.build_tree(forest.triangles, model, 32, processes=1))

    def no_fork():
        raise BlockingIOError("fork: resource temporarily unavailable")

    monkeypatch.setattr(os, "fork", no_fork)
    reached = []
    other = _fields(sah.build_tree(forest.triangles, model, 32, on_level=reached.append, processes=2))
    assert all(np.array_equal(one[name], other[name]) for name in one)
    assert sum(reached) == forest.triangle_count


def test_process_count_default_and_documented(monkeypatch):
    monkeypatch.delenv(sah_parts.PROCESSES_ENV, raising=False)
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert sah_parts.build_processes() == (2 if cpus >= 2 else 1)
    monkeypatch.setenv(sah_parts.PROCESSES_ENV, "3")
    assert sah_parts.build_processes() == 3
    for bad in ("0", "two"):
        monkeypatch.setenv(sah_parts.PROCESSES_ENV, bad)
        with pytest.raises(InputError, match=sah_parts.PROCESSES_ENV):
            sah_parts.build_processes()
    readme = README.read_text()
    assert sah_parts.PROCESSES_ENV in readme and "default 2" in readme
