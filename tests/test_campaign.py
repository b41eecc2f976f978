"""Campaigns: Dask execution (a real scheduler and workers), keys that change with everything a
run depends on, a model version, failed runs, and a results file that survives SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import rtecl.study.campaign as campaign
from rtecl.study.runs import design_runs
from rtecl import versioning
from rtecl.accel import BuildParams
from rtecl.camera import camera_for
from rtecl.catalog import load_scene
from rtecl.host.ao import AOParams
from test_cli import run

QUICK = ("reproduce", "--scenes", "tiny", "--quick", "--spp", "2")
REPO = Path(__file__).resolve().parents[1]


def _records(path):
    return [json.loads(line) for line in (path / "results.jsonl").read_text().splitlines()]


def _counters(path):
    recs = [r for r in _records(path) if r["status"] == "ok"]
    assert len({r["key"] for r in recs}) == len(recs)
    return {r["key"]: r["counters"] for r in recs}


def _wait_for(predicate, what, timeout=90):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


@pytest.fixture
def dask_address(tmp_path):
    """A real ``dask scheduler`` and two single-threaded ``dask worker`` processes on localhost."""
    from distributed import Client

    scheduler_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(scheduler_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        _wait_for(lambda: scheduler_file.exists() and scheduler_file.stat().st_size > 0, "the scheduler")
        address = json.loads(scheduler_file.read_text())["address"]
        for i in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--nthreads", "1",
                                           "--no-dashboard", "--name", f"w{i}"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=90)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_dask_scheduler_and_local_cluster_give_the_serial_records(capsys, tmp_path, dask_address, monkeypatch):
    serial, remote, local = tmp_path / "serial", tmp_path / "remote", tmp_path / "local"
    code, _, err = run(capsys, *QUICK, "--jobs", "1", "--out", str(serial))
    assert code == 0, err

    def not_here(task):
        raise AssertionError("a run of the remote campaign ran in the client")

    # The workers, started before this patch, ran the remote campaign's runs: a run in this
    # process would be recorded as failed. Only this process wrote the file: one line per run.
    with monkeypatch.context() as m:
        m.setattr(campaign, "execute", not_here)
        code, out, err = run(capsys, *QUICK, "--cluster", dask_address, "--out", str(remote))
    assert code == 0, err
    assert "dask dashboard:" in out and "failed 0" in err
    assert len(_records(remote)) == 16
    code, out, err = run(capsys, *QUICK, "--jobs", "2", "--out", str(local))
    assert code == 0, err
    assert "dask dashboard: http" in out
    a, b, c = _counters(serial), _counters(remote), _counters(local)
    assert len(a) == 16 and a == b == c


def _worker_settings():
    import dask

    return dask.config.get("distributed.worker.profile.enabled"), {k: os.environ.get(k) for k in campaign.PIN_CPU_RUNTIMES}


def test_local_cluster_workers_run_unprofiled_on_one_pocl_compute_unit():
    client = campaign._client("local", 1, lambda line: None)
    try:
        assert list(client.run(_worker_settings).values()) == [(False, campaign.PIN_CPU_RUNTIMES)]
    finally:
        cluster = client.cluster
        client.close()
        cluster.close()


def test_workers_get_the_longest_runs_first():
    runs = design_runs("a") + design_runs("b")
    tasks = [campaign.Task(r, True, 2, None, f"k{i}") for i, r in enumerate(runs)]
    order = campaign.longest_first(tasks, [])
    assert sorted(order, key=tasks.index) == tasks  # a permutation
    kinds = [(dict(t.run.options)["treelets"], t.run.shader == "continuation") for t in order]
    assert kinds == sorted(kinds, reverse=True)
    assert [t.key for t in order[:3]] == ["k4", "k5", "k20"]  # table order within a kind
    # Measured runs go by their host time, after the runs never measured.
    took = [{"key": "k3", "host_s": 1.0}, {"key": "k20", "host_s": 9.0}, {"key": "k5", "host_s": 4.0},
            {"key": "k7", "status": "failed"}]
    order = campaign.longest_first(tasks, took)
    assert [t.key for t in order[-3:]] == ["k20", "k5", "k3"] and order[0].key != "k7"


def test_unreachable_scheduler_and_bad_address(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(campaign, "CONNECT_TIMEOUT_S", 2)
    code, _, err = run(capsys, *QUICK, "--cluster", "tcp://127.0.0.1:1", "--out", str(tmp_path))
    assert code == 2 and "--cluster tcp://127.0.0.1:1: no Dask scheduler answered within 2 s" in err
    code, _, err = run(capsys, *QUICK, "--cluster", "my laptop", "--out", str(tmp_path))
    assert code == 2 and "expected local or a Dask scheduler address" in err


def test_key_holds_every_input():
    sc = load_scene("tiny")
    cam, ao, params = camera_for(sc), AOParams(spp=2), BuildParams()
    r = design_runs("tiny")[0]
    base = campaign.run_key(campaign.run_inputs(r, sc.digest(), cam, ao, params, r.config.as_dict()))
    import dataclasses

    variants = [
        campaign.run_inputs(r, sc.digest() + "x", cam, ao, params, r.config.as_dict()),
        campaign.run_inputs(r, sc.digest(), dataclasses.replace(cam, fov_deg=cam.fov_deg + 1), ao, params, r.config.as_dict()),
        campaign.run_inputs(r, sc.digest(), cam, AOParams(spp=2, seed=1), params, r.config.as_dict()),
        campaign.run_inputs(r, sc.digest(), cam, AOParams(spp=2, length=0.2), params, r.config.as_dict()),
        campaign.run_inputs(r, sc.digest(), cam, ao, BuildParams(bins=16), r.config.as_dict()),
        # A real EngineConfig field (the CLI's --l1-kb is only an alias setting both L1 sizes),
        # through EngineConfig, which refuses a name it does not have.
        campaign.run_inputs(r, sc.digest(), cam, ao, params, r.config.replace(l1_node_kb=64).as_dict()),
        campaign.run_inputs(dataclasses.replace(r, shader="tail"), sc.digest(), cam, ao, params, r.config.as_dict()),
    ]
    keys = {campaign.run_key(v) for v in variants}
    assert len(keys) == len(variants) and base not in keys
    assert variants[5]["engine"]["l1_node_kb"] == 64 != r.config.l1_node_kb
    # A run of the study that sets the field: its task's key is the variant's, and the engine
    # configuration it runs (the record's "config", which execute() hashes) has the field set.
    bigger = dataclasses.replace(r, options=tuple(dict(r.options, l1_node_kb=64).items()))
    assert bigger.config.l1_node_kb == 64 and bigger.config.as_dict() == variants[5]["engine"]
    assert campaign.plan(bigger, sc, False, 2, None).key == campaign.run_key(variants[5])
    task = campaign.plan(bigger, sc, True, 1, None)
    rec = campaign.execute(task)
    assert rec["config"]["l1_node_kb"] == 64 and rec["config"]["l1_vertex_kb"] == r.config.l1_vertex_kb
    assert rec["key"] == task.key != campaign.plan(r, sc, True, 1, None).key


def test_model_version_follows_the_model_sources(tmp_path, monkeypatch):
    names = [n for n, _ in versioning._sources()]
    for name in ("kernels/engine.cl", "kernels/engine_cache.h", "rtecl/engine/engine.py", "host/shaders.py",
                 "rtecl/accel/bkd.py"):
        assert name in names
    for name in ("rtecl/cli.py", "rtecl/study/design.py", "rtecl/study/campaign.py"):
        assert name not in names
    source = tmp_path / "k.h"
    source.write_text("int a;")
    monkeypatch.setattr(versioning, "_sources", lambda: [("kernels/k.h", source)])
    _clear_versions()
    try:
        before = versioning.model_version()
        source.write_text("int b;")
        _clear_versions()
        assert versioning.model_version() != before and before.startswith("0.")
    finally:
        _clear_versions()


def _clear_versions():
    versioning.source_version.cache_clear()
    versioning.model_version.cache_clear()


def _commit_source_version(commit: str) -> str:
    """What the model sources of git ``commit`` hash to, by that commit's own PRESENTATION: how
    ``versioning.source_version`` read that tree."""
    import ast
    from pathlib import PurePosixPath

    def git(*args):
        return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, check=True).stdout

    names = git("ls-tree", "-r", "--name-only", commit).decode().split("\n")
    tree = ast.parse(git("show", f"{commit}:rtecl/versioning.py").decode())
    assign = next(n for n in ast.walk(tree) if isinstance(n, ast.Assign)
                  and any(getattr(t, "id", None) == "PRESENTATION" for t in n.targets))
    listed = ast.literal_eval(assign.value.args[0])

    def presentation(name):
        return name in listed or any(name.startswith(p) for p in listed if p.endswith("/"))

    sources = []
    for folder in ("rtecl", "host", "kernels"):
        paths = sorted(PurePosixPath(n) for n in names if n.startswith(folder + "/")
                       and PurePosixPath(n).suffix in (".py", ".cl", ".h"))
        sources += [(str(p), git("show", f"{commit}:{p}")) for p in paths if not presentation(str(p))]
    return versioning.source_hash(sources)


def test_every_declared_equivalence_names_the_version_of_its_commit():
    # An entry keeps records of an older version current: that version must be the one its
    # commit's sources really had, and sources listed there must keep it.
    for raw, (old, commit, why) in versioning.EQUIVALENT.items():
        if subprocess.run(["git", "-C", str(REPO), "cat-file", "-e", f"{commit}^{{commit}}"],
                          capture_output=True).returncode:
            pytest.skip(f"commit {commit} is not in this checkout's history (a shallow clone?)")
        assert _commit_source_version(commit) == old, why
        if versioning.source_version() == raw:
            assert versioning.model_version() == old


def test_records_of_an_equivalent_version_are_not_run_again(capsys, tmp_path, monkeypatch):
    code, _, err = run(capsys, *QUICK, "--jobs", "1", "--out", str(tmp_path))
    assert code == 0, err
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    # The records say they were made by an older version, which these sources are declared to equal.
    older = [json.dumps(dict(json.loads(line), model_version="0.0.9+before-the-move")) for line in lines]
    (tmp_path / "results.jsonl").write_text("\n".join(older) + "\n")
    monkeypatch.setattr(versioning, "EQUIVALENT", {versioning.source_version(): ("0.0.9+before-the-move", "x", "a test")})
    monkeypatch.setattr(campaign, "model_version", versioning.model_version)
    _clear_versions()
    try:
        code, out, err = run(capsys, *QUICK, "--jobs", "1", "--out", str(tmp_path))
    finally:
        _clear_versions()
    assert code == 0 and f"0 runs to do ({len(lines)} already" in out and "older model" not in out


def test_changed_model_reruns_and_reuse_stale_keeps(capsys, tmp_path, monkeypatch):
    code, _, err = run(capsys, *QUICK, "--jobs", "1", "--out", str(tmp_path))
    assert code == 0, err
    first = _counters(tmp_path)
    monkeypatch.setattr(campaign, "model_version", lambda: "0.1.0+newer")
    code, out, err = run(capsys, *QUICK, "--jobs", "1", "--reuse-stale", "--out", str(tmp_path))
    assert code == 0 and "0 runs to do (16 already" in out and "16 of them from an older model" in out
    tables = (tmp_path / "tables.md").read_text()
    assert "bkd tail L2 on †" in tables and "Results kept from an older model version" in tables
    code, out, err = run(capsys, *QUICK, "--jobs", "1", "--out", str(tmp_path))
    assert code == 0 and "16 runs to do" in out and "16 re-run because the model changed" in out
    recs = _records(tmp_path)
    assert len(recs) == 32 and {r["model_version"] for r in recs[16:]} == {"0.1.0+newer"}
    assert {r["key"]: r["counters"] for r in recs[16:]} == first  # the same code gives the same counters
    assert "†" not in (tmp_path / "tables.md").read_text()


def test_a_failed_run_is_recorded_and_retried(capsys, tmp_path, monkeypatch):
    real = campaign.execute

    def flaky(task):
        if task.run.label == "bkd tail L2 on treelets on":
            raise RuntimeError("injected failure\nsecond line")
        return real(task)

    monkeypatch.setattr(campaign, "execute", flaky)
    code, out, err = run(capsys, *QUICK, "--jobs", "1", "--out", str(tmp_path))
    assert code == 1 and "rtecl: error: 1 of 16 runs failed" in err and "failed 1" in err
    assert "failed: tiny bkd tail L2 on treelets on: RuntimeError: injected failure" in out
    recs = _records(tmp_path)
    bad = [r for r in recs if r["status"] == "failed"]
    assert len(recs) == 16 and len(bad) == 1 and bad[0]["error"] == "RuntimeError: injected failure"
    assert "Runs that failed" in (tmp_path / "tables.md").read_text()
    monkeypatch.setattr(campaign, "execute", real)
    code, out, err = run(capsys, *QUICK, "--jobs", "1", "--out", str(tmp_path))
    assert code == 0 and "1 runs to do (15 already" in out
    assert len(_counters(tmp_path)) == 16


def test_torn_last_line_is_dropped_and_a_damaged_line_refused(capsys, tmp_path):
    code, _, err = run(capsys, *QUICK, "--jobs", "1", "--out", str(tmp_path))
    assert code == 0, err
    path = tmp_path / "results.jsonl"
    whole = path.read_bytes()
    lines = whole.splitlines(keepends=True)
    path.write_bytes(b"".join(lines[:-1]) + lines[-1][:40])  # the last append cut short
    code, out, err = run(capsys, *QUICK, "--jobs", "1", "--out", str(tmp_path))
    assert code == 0 and "dropped a torn last line (40 bytes)" in out and "1 runs to do (15 already" in out
    assert len(_counters(tmp_path)) == 16 and path.read_bytes().endswith(b"\n")
    path.write_bytes(lines[0] + b"{not json\n" + b"".join(lines[1:]))
    code, _, err = run(capsys, *QUICK, "--jobs", "1", "--out", str(tmp_path))
    assert code == 2 and f"{path}: line 2 is not a JSON record" in err


def test_sigkill_mid_campaign_then_resume_runs_each_once(tmp_path):
    path = tmp_path / "results.jsonl"
    cmd = [sys.executable, "-m", "rtecl.cli", *QUICK, "--jobs", "1", "--out", str(tmp_path)]
    # Caches of their own: a process killed while it holds a compiler cache's lock (PyOpenCL's,
    # PoCL's) would leave the lock to every later build of the session.
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "xdg"), POCL_CACHE_DIR=str(tmp_path / "pocl"))
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        _wait_for(lambda: path.exists() and path.read_bytes().count(b"\n") >= 3, "three results", timeout=180)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    kept = path.read_bytes().count(b"\n")
    assert 3 <= kept < 16, "the campaign finished before it could be killed"
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr
    assert f"{16 - kept} runs to do ({kept} already" in done.stdout
    assert len(_counters(tmp_path)) == 16 and len(_records(tmp_path)) == 16
