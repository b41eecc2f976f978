"""``rtecl reproduce``: a study (``rtecl.study.runs``) as one resumable campaign.

Every run appends its ``rtecl simulate`` record to ``results.jsonl`` with a key (the scene's
content hash and everything else the run depends on, ``run_inputs``) and the model version
(``rtecl.versioning``), so that a run already there from the same code is never repeated,
whichever study asked for it. Runs execute in this process or as Dask tasks (a LocalCluster, or
any scheduler by address), these the longest first (``longest_first``) so that no worker is left
with a long run at the end; either way only this process writes the file.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import sys
import time
import traceback
from pathlib import Path

from tqdm import tqdm

from rtecl.errors import InputError, RteclError
from rtecl.study.runs import QUICK_SIZE, STUDIES, Run, fidelity_runs, load_sweep, with_preset
from rtecl.study.energy import format_energy_tables, write_energy_plot
from rtecl.study.formats import heat_map_run
from rtecl.versioning import model_version


def run_inputs(run: Run, scene_hash: str, camera, ao, build_params, config: dict, seeds: int = 1) -> dict:
    """Everything a run's figures depend on besides the model's code: the scene's content, the
    structure and its build parameters, the shader, the camera, the AO settings (seed included),
    the whole engine configuration and, above 1, the seeds it is run with (``--seeds``)."""
    inputs = {"scene_hash": scene_hash, "accel": run.accel, "build": build_params.as_dict(),
              "shader": run.shader, "camera": dataclasses.asdict(camera), "ao": dataclasses.asdict(ao),
              "engine": config}
    if seeds > 1:  # one seed keeps the key it always had
        inputs["seeds"] = seeds
    return inputs


def run_key(inputs: dict) -> str:
    """``run_inputs`` hashed: a current record with this key need not be run again."""
    blob = json.dumps(inputs, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def _camera(scene, quick: bool, view: str = "preset"):
    """The scene's camera preset (or its documented ``view``), at the quick resolution in quick
    mode."""
    from rtecl.camera import view_for

    cam = view_for(scene, view)
    return dataclasses.replace(cam, width=QUICK_SIZE[0], height=QUICK_SIZE[1]) if quick else cam


@dataclasses.dataclass(frozen=True)
class Task:
    """A run with everything needed to simulate it anywhere, and its key."""

    run: Run
    quick: bool
    spp: int
    device: str | None
    key: str
    seeds: int = 1  #: exact frames with seeds 0 .. seeds - 1, each figure their mean (``--seeds``)
    #: Where the run keeps its per-pixel L1 node bytes (<key>.npy, for the formats study's heat
    #: maps; None: not kept)
    heat_dir: str | None = None


def plan(run: Run, scene, quick: bool, spp: int, device: str | None, seeds: int = 1,
         heat_dir: str | None = None) -> Task:
    """The task of ``run`` on the loaded ``scene``."""
    inputs = run_inputs(run, scene.digest(), _camera(scene, quick, run.view), run.ao(spp), run.build_params,
                        run.config.as_dict(), seeds)
    return Task(run, quick, spp, device, run_key(inputs), seeds, heat_dir)


def execute(task: Task) -> dict:
    """Simulate one task; its record."""
    from rtecl.accel import build
    from rtecl.catalog import load_scene
    from rtecl.device import runtime
    from rtecl.engine import simulate

    run = task.run
    sc = load_scene(run.scene)
    cam, cfg, ao, params = _camera(sc, task.quick, run.view), run.config, run.ao(task.spp), run.build_params
    img = build(sc, run.accel, params)
    result = simulate(sc, img, runtime(task.device), cam, ao, cfg, shader=run.shader, seeds=task.seeds,
                      costs=task.heat_dir is not None and task.seeds == 1)
    rec = result.record
    key = run_key(run_inputs(run, sc.digest(), cam, ao, params, rec["config"], task.seeds))
    if result.costs is not None:
        import numpy as np

        from rtecl.engine import heat

        nodes = heat.pixel_values(heat.ray_values(result.costs, "nodes", cfg, 0, None), result.pixel_of,
                                  cam.width * cam.height)
        path = Path(task.heat_dir) / f"{key}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, nodes.reshape(cam.height, cam.width).astype(np.float32))
        rec["heatmap"] = str(path)
    if key != task.key:  # the scene file changed between planning and running
        raise InputError(f"scene {run.scene}: its content changed while the campaign ran")
    rec.update(status="ok", key=key, model_version=model_version(), scene_hash=sc.digest(),
               label=run.label, study_options=dict(run.options), study_build=dict(run.build),
               study_workload=dict(run.workload), view=run.view, preset=run.preset or None,
               study_accel=run.study_accel or run.accel)
    return rec


def failure(task: Task, error: BaseException) -> dict:
    """The record of a run that failed: kept in results.jsonl, run again on resume; with where it
    ran, if the device could be opened."""
    from rtecl.device import runtime

    rec = {"status": "failed", "key": task.key, "model_version": model_version(), "scene": task.run.scene,
           "label": task.run.label, "error": f"{type(error).__name__}: {error}".splitlines()[0]}
    try:
        rec["provenance"] = runtime(task.device).provenance()
    except RteclError:
        pass  # the device itself is what failed: the error says so
    return rec


def execute_or_fail(task: Task) -> dict:
    """``execute``, or the failure record if the run raises."""
    try:
        return execute(task)
    except Exception as e:  # a run that fails must not stop the campaign
        rec = failure(task, e)
        rec["traceback"] = traceback.format_exc()
        return rec


#: The CPU runtimes run one thread per core; a campaign worker gets one, so that workers do not
#: oversubscribe the cores: PoCL (POCL_MAX_PTHREAD_COUNT is its pre-3.0 name) and Intel's
#: (its TBB workers).
PIN_CPU_RUNTIMES = {"POCL_CPU_MAX_CU_NUM": "1", "POCL_MAX_PTHREAD_COUNT": "1", "CL_CONFIG_CPU_TBB_NUM_WORKERS": "1"}


def execute_on_worker(task: Task) -> dict:
    """``execute_or_fail`` in a Dask worker, pinning the CPU runtimes to one thread before the
    worker's first OpenCL call (a worker the user started keeps any setting of its own)."""
    for name, value in PIN_CPU_RUNTIMES.items():
        os.environ.setdefault(name, value)
    return execute_or_fail(task)


class Results:
    """``results.jsonl``: one JSON record per line, appended one whole line at a time.

    Each append is flushed and fsynced, so a crash loses at most the line being written; such a
    torn last line is detected on opening, reported and cut off. A damaged line anywhere else
    is an error (the file is not ours to repair).
    """

    def __init__(self, path: Path, echo=print):
        self.path = Path(path)
        self.records = self._read(echo)

    def _read(self, echo) -> list[dict]:
        if not self.path.exists():
            return []
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1  # whatever follows the last newline is a torn append
        out = []
        for number, line in enumerate(data[:end].splitlines(), 1):
            try:
                out.append(json.loads(line))
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise InputError(f"{self.path}: line {number} is not a JSON record") from None
        if end < len(data):
            echo(f"{self.path}: dropped a torn last line ({len(data) - end} bytes) of an interrupted run")
            with open(self.path, "r+b") as f:
                f.truncate(end)
                os.fsync(f.fileno())
        return out

    def append(self, sink, rec: dict) -> None:
        """Write ``rec`` as one line of the open ``sink`` and make it durable."""
        sink.write((json.dumps(rec) + "\n").encode())
        sink.flush()
        os.fsync(sink.fileno())
        self.records.append(rec)


def _client(cluster: str, jobs: int, echo):
    """A Dask client: of a LocalCluster with ``jobs`` single-threaded workers (``local``), or of
    the scheduler at the address ``cluster``."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    if cluster == "local":
        # Dask's statistical profiler samples a worker's task thread every 10 ms; on a run that
        # is one long numpy and OpenCL loop it cost 4-5% of the run's host time, for a profile
        # nobody reads. The workers inherit this configuration through their nannies.
        with dask.config.set({"distributed.worker.profile.enabled": False}):
            lc = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, env=dict(PIN_CPU_RUNTIMES),
                              silence_logs=logging.ERROR, dashboard_address=":0")
        client = Client(lc)
    else:
        try:
            client = Client(cluster, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError(f"--cluster {cluster}: no Dask scheduler answered within "
                             f"{CONNECT_TIMEOUT_S} s ({type(e).__name__}); expected local or tcp://host:port") from None
    echo(f"dask dashboard: {client.dashboard_link}")
    return client


#: How long to wait for a scheduler given by address.
CONNECT_TIMEOUT_S = 10


def _run_on_dask(tasks: list[Task], cluster: str, jobs: int, keep, echo) -> None:
    """Run ``tasks`` as Dask tasks, handing each record to ``keep`` as it arrives."""
    from distributed import as_completed

    client = _client(cluster, jobs, echo)
    try:
        futures = {client.submit(execute_on_worker, t, pure=False, key=f"run-{t.key}"): t for t in tasks}
        for future, result in as_completed(futures, with_results=True, raise_errors=False):
            task = futures.pop(future)
            # A worker that died (or a task that could not be sent) raises here, not in the run.
            keep(result if isinstance(result, dict) else failure(task, result), running=_running(client))
    finally:
        cluster_obj = client.cluster
        client.close()
        if cluster_obj is not None:
            cluster_obj.close()


def _running(client) -> int:
    """Tasks the workers are running now (a worker may hold more than its threads, queued)."""
    try:
        threads = client.nthreads()
        return sum(min(len(v), threads.get(w, 1)) for w, v in client.processing().items())
    except (OSError, TimeoutError):
        return 0


def longest_first(tasks: list[Task], records: list[dict]) -> list[Task]:
    """``tasks`` in the order that keeps every worker busy to the end (longest first): by the
    host time of an earlier record of the same run (same key, from any model version), then,
    where there is none, runs with treelets before runs without and continuation shaders
    before tail ones, as they take longer on every scene measured, each group in table order.
    Runs without a record go before those with one, as one of them may be the longest."""
    took = {r["key"]: r["host_s"] for r in records if r.get("status", "ok") == "ok" and "host_s" in r}

    def order(task: Task):
        o = dict(task.run.options)
        if task.key in took:
            return (1, -took[task.key])
        return (0, -bool(o.get("treelets")), -(task.run.shader == "continuation"))

    return sorted(tasks, key=order)  # stable: table order within a group


def reproduce(scenes: list[str], out: Path, jobs: int = 1, quick: bool = False, spp: int = 16,
              device: str | None = None, echo=print, study: str = "design", cluster: str | None = None,
              reuse_stale: bool = False, preset: str | None = None, sweep: str | None = None,
              only=None, seeds: int = 1) -> list[dict]:
    """Run every configuration of ``study`` without a current record in ``out/results.jsonl``;
    write its tables and plots.

    ``cluster``: None runs in this process (the default for ``jobs`` 1), ``local`` on a Dask
    LocalCluster of ``jobs`` workers (the default for more), anything else is a Dask scheduler's
    address. A record is current when its key matches and it was computed by this model version;
    ``reuse_stale`` also takes a record of an older model (marked in tables.md). ``preset``
    (rtecl.preset) sets every run's inputs beneath the study's own (``runs.with_preset``);
    ``sweep``, a sweep file (``runs.load_sweep``), replaces the fidelity study's values;
    ``only(run)`` keeps a subset of the study's runs (a benchmark's); ``seeds`` above 1 runs each
    configuration with that many seeds, and the studies report whether each comparison they draw
    exceeds the seed-to-seed spread (rtecl.study.spread). Raises
    ``CampaignFailed`` at the end if any run failed (they are recorded and retried on resume).
    """
    from rtecl.catalog import load_scene

    if study not in STUDIES:
        raise InputError(f"--study {study!r}: expected one of {', '.join(STUDIES)}")
    if cluster is None and jobs > 1:
        cluster = "local"
    runs_of = STUDIES[study]
    if sweep is not None:
        if study != "fidelity":
            raise InputError(f"--sweep {sweep}: only the fidelity study takes a sweep file (got --study {study})")
        runs_of = functools.partial(fidelity_runs, values=load_sweep(sweep))
    chosen_preset = None
    if preset is not None:
        from rtecl.preset import load

        chosen_preset = load(preset)

    out.mkdir(parents=True, exist_ok=True)
    results = Results(out / "results.jsonl", echo)
    current = model_version()
    ok = {}  # key -> the record to use (a current one wins over a stale one)
    for rec in results.records:
        if rec.get("status", "ok") == "ok" and (rec.get("model_version") == current or reuse_stale):
            if rec.get("model_version") == current or rec["key"] not in ok:
                ok[rec.get("key")] = rec
    tasks, skipped, chosen, outdated = [], [], {}, 0
    computed = {r.get("key") for r in results.records if r.get("status", "ok") == "ok"}
    for name in scenes:
        try:
            sc = load_scene(name)
        except InputError as e:
            skipped.append(name)
            echo(f"skipping scene {name}: {e}")
            continue
        for run in runs_of(name):
            if only is not None and not only(run):
                continue
            if chosen_preset is not None:
                run = with_preset(run, chosen_preset)
            heat_dir = str(out / "heat") if study == "formats" and heat_map_run(run) else None
            task = plan(run, sc, quick, spp, device, seeds, heat_dir)
            if task.key in chosen:
                continue
            chosen[task.key] = ok.get(task.key)
            if task.key not in ok:
                tasks.append(task)
                outdated += task.key in computed
    stale = sum(1 for r in chosen.values() if r is not None and r.get("model_version") != current)
    echo(f"{len(tasks)} runs to do ({len(chosen) - len(tasks)} already in {results.path}"
         + (f", {stale} of them from an older model (--reuse-stale)" if stale else "")
         + (f"; {outdated} re-run because the model changed" if outdated else "") + ")")
    start, failed = time.perf_counter(), []
    with open(results.path, "ab") as sink, tqdm(total=len(tasks), desc="reproduce", unit="run",
                                                 file=sys.stderr) as bar:
        def keep(rec, running=0):
            results.append(sink, rec)
            if rec["status"] == "ok":
                chosen[rec["key"]] = rec
            else:
                failed.append(rec)
            bar.set_postfix_str(f"running {running}, failed {len(failed)}; last: {rec['scene']} {rec['label']}")
            bar.update(1)

        if cluster is None:
            for task in tasks:
                keep(execute_or_fail(task), running=1)
        else:
            _run_on_dask(longest_first(tasks, results.records), cluster, jobs, keep, echo)
    # Tables and plots show this campaign's runs (the file may also hold other resolutions).
    records = [dict(r, stale=r.get("model_version") != current) for r in chosen.values() if r is not None]
    if records:
        write_tables, write_plots = _writers(study)
        write_tables(records, out / "tables.md")
        write_plots(records, out)
        write_energy_plot(records, out)
        with open(out / "tables.md", "a") as f:
            f.write(format_energy_tables(records))
            f.write(notes(records, failed, current))
    echo(f"{len(tasks)} runs in {time.perf_counter() - start:.1f} s; wrote {results.path}, "
         f"{out / 'tables.md'} and plots in {out}" + (f"; skipped {', '.join(skipped)}" if skipped else ""))
    if failed:
        for rec in failed:
            echo(f"failed: {rec['scene']} {rec['label']}: {rec['error']}")
        raise CampaignFailed(f"{len(failed)} of {len(tasks)} runs failed (recorded in {results.path}; "
                             f"run the same command again to retry them)")
    return records


def _writers(study: str):
    """(write_tables(records, path), write_plots(records, folder)) of ``study``'s report."""
    if study == "units":
        from rtecl.study.units import write_unit_plots, write_unit_tables

        return write_unit_tables, write_unit_plots
    if study == "formats":
        from rtecl.study.formats import write_format_plots, write_format_tables

        return write_format_tables, write_format_plots
    if study == "fidelity":
        from rtecl.study.fidelity import write_fidelity_plots, write_fidelity_tables

        return write_fidelity_tables, write_fidelity_plots
    if study == "calibration":
        from rtecl.study.calibration import write_calibration_plots, write_calibration_tables

        return write_calibration_tables, write_calibration_plots
    from rtecl.study.design import write_plots, write_tables

    return write_tables, write_plots


def notes(records: list[dict], failed: list[dict], current: str) -> str:
    """tables.md's closing section: results kept from older models (their columns are marked
    †) and runs that failed."""
    from rtecl.provenance import describe

    stale = [r for r in records if r["stale"]]
    lines = ["", "## Notes", "", f"Model version {current}."]
    where: dict[str, int] = {}
    for r in records + failed:
        if r.get("provenance"):
            line = describe(r["provenance"])
            where[line] = where.get(line, 0) + 1
    if where:
        lines += ["", "Where the runs ran (device, OpenCL platform and driver, host CPU, rtecl commit):", ""]
        lines += [f"- {n} run{'s' if n > 1 else ''}: {line}" for line, n in where.items()]
    if stale:
        lines += ["", "† Results kept from an older model version with --reuse-stale:", ""]
        lines += [f"- {r['scene']} {r['label']}: {r.get('model_version') or 'unversioned'}" for r in stale]
    if failed:
        lines += ["", "Runs that failed (recorded in results.jsonl, retried on the next run):", ""]
        lines += [f"- {r['scene']} {r['label']}: {r['error']}" for r in failed]
    return "\n".join(lines) + "\n"


class CampaignFailed(RteclError):
    """Some runs of a campaign failed; the others were recorded."""

    exit_code = 1
