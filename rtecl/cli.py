"""The ``rtecl`` command line.

Every command but ``devices`` takes ``--device``; errors in the input are one line on stderr and
exit status 2. Defining the commands imports no registry, numpy nor OpenCL: their choices are
looked up when a command's help or arguments need them (``LazyChoice``).
"""

from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

import click

from rtecl.config_options import (FiniteFloat, LazyChoice, accel_names, ao_frame_options, build_options,
                                  device_option, format_options, preset_option, registry)
from rtecl.errors import InputError, RteclError
from rtecl.cli_common import accel_name, build_image, check_cache_dir, load_rays
from rtecl.outputs import check_output, check_output_folder, write_output, write_text

#: More campaign workers than this per core only slow each other down.
MAX_JOBS_PER_CORE = 4


@click.group()
@click.version_option(package_name="rtecl")
def cli():
    """rtecl: simulate a hardware ray traversal engine on your scene (OpenCL, PoCL or GPU)."""


@cli.command()
def devices():
    """List OpenCL platforms and devices: compute units, memory, and whether each can build
    rtecl's kernels (with the driver's reason where it cannot)."""
    import rtecl
    from rtecl.device import all_devices, default_device, describe
    from rtecl.opencl.probe import is_emulator, probe, runtime_label

    devs = all_devices()
    try:
        default = default_device(devs).int_ptr
    except RteclError:
        default = None  # listed below with each device's reason
    for i, d in enumerate(devs):
        found = probe(d)
        if found.ok:
            status = runtime_label(d) + (" (default)" if d.int_ptr == default else
                                         ", emulator: never the default" if is_emulator(d) else "")
        else:
            status = f"cannot build: {found.reason}"
        click.echo(f"{i}: {describe(d)}; {status}")
    click.echo(rtecl.ICD_REGISTRATION.line())
    if default is None:
        default_device(devs)  # the one-line error: why nothing builds, and what to install


@cli.group()
def scene():
    """Inspect scenes."""


@scene.command("info")
@click.argument("name", required=False)
@click.option("--accel", "accels", multiple=True, type=LazyChoice(lambda: accel_names() + ("all",)),
              default=("all",), show_default=True,
              help="Structures to build and describe (all: every structure, and its two-level variant "
                   "where the scene has shared meshes).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Also write the report as JSON.")
@click.option("--treelet-kb", type=click.IntRange(1), default=None,
              help="Treelet budget for the treelet report (default: the engine's, EngineConfig.treelet_bytes).")
@click.option("--treelet-charge", type=FiniteFloat(min=0), default=None,
              help="Charge per treelet of the cost cut (default: EngineConfig.treelet_charge).")
@build_options
@format_options
@device_option
def scene_info(name, accels, json_path, treelet_kb, treelet_charge, bins, split, leaf_size, cache_dir, two_level,
               vertex_layout, device):
    """Triangles, dropped triangles, bounds and, per structure, nodes, leaves, depth, bytes,
    SAH cost and build seconds. NAME: a built-in, a name in $RTECL_SCENES, or a file."""
    import numpy as np

    from rtecl.accel import STRUCTURES, two_level_name
    from rtecl.accel.treelets import PARTITIONS, partition
    from rtecl.accel.twolevel import shared_meshes
    from rtecl.catalog import load_scene
    from rtecl.device import runtime
    from rtecl.engine.config import EngineConfig

    if json_path:
        check_output(json_path, "--json")
    check_cache_dir(cache_dir)
    rt = runtime(device)
    charge = EngineConfig().treelet_charge if treelet_charge is None else treelet_charge
    treelet_kb = treelet_kb or EngineConfig().treelet_bytes // 1024
    sc = load_scene(name)
    lo, hi = sc.bounds
    report = {
        "scene": sc.name, "source": sc.source, "input_triangles": sc.input_triangles,
        "triangles": sc.triangle_count, "dropped_degenerate": sc.dropped_degenerate,
        "instances": len(sc.instances), "bounds": [lo.tolist(), hi.tolist()], "accels": {},
    }
    click.echo(f"scene      {sc.name}  ({sc.source})")
    click.echo(f"triangles  {sc.triangle_count:,} of {sc.input_triangles:,} "
               f"({sc.dropped_degenerate:,} degenerate dropped), {len(sc.instances)} instances")
    click.echo(f"bounds     {np.round(lo, 4).tolist()} .. {np.round(hi, 4).tolist()}")
    if "all" in accels:
        names = [*STRUCTURES, *(map(two_level_name, STRUCTURES) if shared_meshes(sc) else ())]
    else:
        names = [accel_name(a, two_level) for a in accels]
    click.echo(f"{'accel':6} {'nodes':>10} {'leaves':>10} {'depth':>6} {'MiB':>8} {'SAH':>9} {'build s':>8}  fits {rt.label}")
    for a in names:
        img = build_image(sc, a, bins, leaf_size, cache_dir, vertex_layout=vertex_layout, split=split)
        s = img.stats
        fits = img.nbytes <= rt.device.max_mem_alloc_size
        report["accels"][a] = {**s.as_dict(), "params": img.params, "fits_device": fits}
        click.echo(f"{a:6} {s.nodes:>10,} {s.leaves:>10,} {s.max_depth:>6} "
                   f"{s.bytes / 2**20:>8.2f} {s.sah_cost:>9.2f} {s.build_s:>8.2f}  {'yes' if fits else 'NO'}")
        if len(img.instances):
            click.echo(f"       {len(img.instances):,} instances of shared bottom trees")
        report["accels"][a]["treelets"] = {}
        for method in PARTITIONS:
            tl = partition(img, treelet_kb * 1024, method, charge)[1].summary()
            report["accels"][a]["treelets"][method] = tl
            if tl["treelets"]:
                click.echo(f"       {method:6} treelets of {treelet_kb} kB: {tl['treelets']:>7,}, mean fill "
                           f"{tl['mean_fill']:6.1%}, bytes quartiles {tl['bytes_p25']:.0f} / "
                           f"{tl['bytes_median']:.0f} / {tl['bytes_p75']:.0f} (min {tl['bytes_min']}, "
                           f"max {tl['bytes_max']})")
    if json_path:
        write_text(json_path, "--json", json.dumps(report, indent=2))


@cli.command()
@click.option("--scene", "scene_name", default=None, help="Scene (default: the built-in default).")
@click.option("--accel", type=LazyChoice(accel_names), default="bkd", show_default=True)
@click.option("--rays", "rays_path", required=True, type=click.Path(dir_okay=False),
              help="float32 .npy of shape (N, 8): ox oy oz tmin dx dy dz tmax.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False),
              help="Output .npz with t, prim, u, v (and nodes, tris counters).")
@click.option("--any-hit", is_flag=True, help="Occlusion within [tmin, tmax] instead of closest hit.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Timing report: rays, build_s, trace_s, mrays_per_s, device.")
@build_options
@format_options
@device_option
def trace(scene_name, accel, rays_path, out_path, any_hit, json_path, bins, split, leaf_size, cache_dir, two_level,
          vertex_layout, device):
    """Trace a ray file with the functional kernels (the stable external interface)."""
    import numpy as np

    from rtecl.catalog import load_scene
    from rtecl.device import runtime
    from rtecl.trace import Tracer

    check_output(out_path, "--out", suffix=".npz")  # np.savez would silently add .npz
    if json_path:
        check_output(json_path, "--json")
    check_cache_dir(cache_dir)
    rt = runtime(device)
    rays = load_rays(rays_path)
    if len(rays) == 0:
        raise InputError(f"--rays {rays_path}: no rays (expected shape (N, 8) with N at least 1)")
    sc = load_scene(scene_name)
    img = build_image(sc, accel, bins, leaf_size, cache_dir, two_level=two_level, vertex_layout=vertex_layout, split=split)
    tracer = Tracer(img, rt)
    tracer.trace(rays[: min(len(rays), 4096)], any_hit=any_hit)  # warm-up: compile, first touch
    res = tracer.trace(rays, any_hit=any_hit)
    write_output(out_path, "--out", lambda p: np.savez(p, t=res.t, prim=res.prim, u=res.u, v=res.v,
                                                       nodes=res.nodes, tris=res.tris))
    report = {
        "scene": sc.name, "accel": accel_name(accel, two_level), "vertex_layout": vertex_layout,
        "any_hit": any_hit, "rays": int(len(rays)),
        "hits": int(res.hit.sum()), "build_s": img.stats.build_s, "trace_s": res.kernel_s,
        "mrays_per_s": len(rays) / res.kernel_s / 1e6 if res.kernel_s > 0 else None,
        "device": rt.name, "provenance": rt.provenance(),
    }
    if json_path:
        write_text(json_path, "--json", json.dumps(report, indent=2))
    click.echo(f"{report['rays']:,} rays, {report['hits']:,} hits, {res.kernel_s * 1e3:.1f} ms kernel "
               f"({report['mrays_per_s'] or 0:.2f} Mrays/s) on {rt.label}")


@cli.command()
@ao_frame_options
@click.option("--out", "out_path", default="ao.png", show_default=True, type=click.Path(dir_okay=False),
              help="Image file: .png (8-bit sRGB) or .exr (float).")
@click.option("--heatmap", "heatmap_path", type=click.Path(dir_okay=False), default=None, metavar="F.png",
              help="Also write a heat map of --heatmap-of: .png (false colour with a colour bar) or .exr (raw "
                   "values), its scale in the file's metadata.")
@click.option("--heatmap-of", type=registry("rtecl.render", "WORK_COUNTS"), default="nodes", show_default=True,
              help="What --heatmap shows: node visits or triangle tests per pixel, summed over the pixel's primary "
                   "and AO rays, from the functional kernels.")
@build_options
@format_options
@device_option
def render(scene_name, accel, spp, width, height, seed, ao_length, ao_pattern, ao_packets, workload, depth, albedo,
           out_path, heatmap_path, heatmap_of, bins, split, leaf_size, cache_dir, two_level, vertex_layout, device):
    """Render an ambient-occlusion image (1 primary ray + SPP AO rays per pixel), or with
    --workload diffuse SPP paths of --depth diffuse bounces per pixel."""
    import dataclasses

    from rtecl.camera import camera_for
    from rtecl.catalog import load_scene
    from rtecl.config_options import given_on_command_line
    from rtecl.device import runtime
    from rtecl.heatmap import check_heatmap_path, read_heatmap_scale, write_heatmap
    from rtecl.config_options import frame_params
    from rtecl.imagefile import check_image_path, write_image
    from rtecl.host.diffuse import DiffuseParams
    from rtecl.render import check_render, render_ao, render_diffuse
    from rtecl.trace import Tracer

    check_image_path(out_path, "--out")
    check_output(out_path, "--out")
    if heatmap_path is None and given_on_command_line("heatmap_of"):
        raise InputError(f"--heatmap-of {heatmap_of}: expected --heatmap F.png beside it (the file the heat map "
                         "goes to)")
    if heatmap_path is not None:
        check_heatmap_path(heatmap_path, "--heatmap")
        if Path(heatmap_path).resolve() == Path(out_path).resolve():
            raise InputError(f"--heatmap {heatmap_path}: the same file as --out (expected another file)")
    check_cache_dir(cache_dir)
    ao = frame_params(spp, seed, ao_length, ao_pattern, ao_packets, workload, depth, albedo)
    rt = runtime(device)
    sc = load_scene(scene_name)
    cam = camera_for(sc)
    cam = dataclasses.replace(cam, width=width or cam.width, height=height or cam.height)
    check_render(cam.width, cam.height, spp)
    img = build_image(sc, accel, bins, leaf_size, cache_dir, two_level=two_level, vertex_layout=vertex_layout, split=split)
    diffuse = isinstance(ao, DiffuseParams)
    res = (render_diffuse if diffuse else render_ao)(sc, Tracer(img, rt), cam, ao, progress=True)
    write_output(out_path, "--out", lambda p: write_image(p, res.image))
    rays = res.primary_rays + res.ao_rays
    click.echo(f"{out_path}: {cam.width}x{cam.height}, {sc.name} ({sc.triangle_count:,} triangles, "
               f"{accel_name(accel, two_level)}, {vertex_layout} vertices), "
               f"{rays:,} rays in {res.trace_s:.2f} s kernel / {res.wall_s:.2f} s wall "
               f"({rays / max(res.trace_s, 1e-9) / 1e6:.2f} Mrays/s) on {rt.label}")
    if heatmap_path is not None:
        values, unit = res.work_counts(heatmap_of)
        rays_of = f"{spp} paths of {ao.depth} bounces" if diffuse else f"{spp} AO rays"
        title = f"{sc.name}, {accel_name(accel, two_level)}: {heatmap_of}, 1 primary + {rays_of} a pixel"
        write_output(heatmap_path, "--heatmap", lambda p: write_heatmap(p, values, heatmap_of, unit, title=title))
        scale = read_heatmap_scale(heatmap_path)  # as the file holds it
        click.echo(f"{heatmap_path}: heat map of {heatmap_of} ({unit} per pixel), scale {scale['scale_min']:g} to "
                   f"{scale['scale_max']:g}; {int(values.sum()):,} in all, {values.mean():.1f} a pixel")


@cli.command()
@click.option("--study", type=registry("rtecl.study.runs", "STUDIES"), default="design", show_default=True,
              help="design: SPEC §6's study; units: several units and finite memory bandwidth (SPEC §7); "
                   "formats: every node format with copied and indexed vertices (bytes per ray, hit rates, "
                   "traffic, throughput); fidelity: the design's unpublished inputs one at a time against "
                   "the invariants its tables imply; calibration: the grid the seed2010 preset is read from.")
@click.option("--scenes", default=None,
              help="Comma-separated scenes (default, design: conference, sponza, sibenik from "
                   "RTECL_SCENES, the built-in foliage, and fairyforest and kitchen when present; "
                   "units: conference and foliage; formats: conference, sponza and foliage; fidelity and "
                   "calibration: conference).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="reproduce", show_default=True,
              help="Folder for results.jsonl, tables.md and the plots.")
@click.option("--jobs", type=click.IntRange(1), default=os.cpu_count() or 1, show_default="the number of cores",
              help="Runs at once: with more than 1, on a Dask LocalCluster of this many single-threaded "
                   "workers; 1 runs them one after another in this process.")
@click.option("--cluster", default=None, metavar="local|ADDRESS",
              help="Run on Dask: local (the default when --jobs > 1) starts a LocalCluster; an address "
                   "(tcp://host:8786) uses a running scheduler and its workers.")
@click.option("--reuse-stale", is_flag=True,
              help="Keep results computed by an older version of the model instead of re-running them "
                   "(marked † in tables.md).")
@click.option("--quick", is_flag=True, help="Every run at a small resolution: a smoke test of the campaign.")
@click.option("--spp", type=click.IntRange(1), default=16, show_default=True, help="AO rays per pixel.")
@click.option("--sweep", "sweep_path", type=click.Path(dir_okay=False), default=None,
              help="Fidelity study: a TOML file of inputs, each a list of values replacing the study's "
                   "(ao_length, view, ao_pattern, node_layout, traversal_cost, split, vertex_layout, "
                   "queue_capacity).")
@preset_option
@device_option
@click.option("--seeds", type=click.IntRange(1), default=1, show_default=True,
              help="Run every configuration with this many seeds and report, for each comparison a study "
                   "draws, whether it exceeds the seed-to-seed spread.")
def reproduce(study, scenes, out_dir, jobs, cluster, reuse_stale, quick, spp, sweep_path, preset, device, seeds):
    """Run a whole study (resumable): results.jsonl, tables.md, plots."""
    from rtecl.study.campaign import reproduce as run_campaign
    from rtecl.study.runs import DEFAULT_SCENES, OPTIONAL_SCENES
    from rtecl.catalog import find_scene_file
    from rtecl.device import runtime

    runtime(device)  # an unknown device fails before any work
    check_output_folder(out_dir, "--out")
    if jobs > MAX_JOBS_PER_CORE * (os.cpu_count() or 1):
        raise InputError(f"--jobs {jobs}: expected at most {MAX_JOBS_PER_CORE * (os.cpu_count() or 1)} "
                         f"({MAX_JOBS_PER_CORE} per core: each job is a process running one engine)")
    if scenes is not None and (not scenes.strip() or any(not n.strip() for n in scenes.split(","))):
        raise InputError(f"--scenes {scenes!r}: expected comma-separated scene names, none empty")
    names = [n.strip() for n in scenes.split(",")] if scenes else list(DEFAULT_SCENES[study]) + (
        [s for s in OPTIONAL_SCENES if find_scene_file(s)] if study == "design" else [])
    if cluster is not None and cluster != "local" and not re.fullmatch(r"(tcp|tls|ucx|inproc)://\S+|[\w.-]+:\d+", cluster):
        raise InputError(f"--cluster {cluster!r}: expected local or a Dask scheduler address such as tcp://host:8786")
    run_campaign(names, Path(out_dir), jobs=jobs, quick=quick, spp=spp, device=device, echo=click.echo,
                 study=study, cluster=cluster, reuse_stale=reuse_stale, preset=preset, sweep=sweep_path, seeds=seeds)


# ``rtecl simulate`` lives in a module of its own (it has most options); it joins the group here.
from rtecl.cli_simulate import simulate  # noqa: E402

cli.add_command(simulate)


def _opencl_step(tb) -> str:
    """The innermost rtecl function of a traceback: the step an OpenCL error happened in."""
    import traceback

    import rtecl.host
    import rtecl.kernels

    roots = [Path(m.__file__).resolve().parent for m in (sys.modules["rtecl"], rtecl.host, rtecl.kernels)]
    frames = [f for f in traceback.extract_tb(tb) if any(Path(f.filename).resolve().is_relative_to(r) for r in roots)]
    if not frames:
        return "an OpenCL call"
    f = frames[-1]
    return f"{f.name} ({Path(f.filename).name}:{f.lineno})"


def main(argv=None):
    """Entry point: run the CLI. Errors in the input are one line and exit status 2, and so is an
    OpenCL error at run time (naming the device and the step); anything else is a bug in rtecl:
    one line saying so and exit status 3 (the traceback with RTECL_DEBUG=1)."""
    from rtecl.errors import InternalError

    debug = os.environ.get("RTECL_DEBUG", "0") not in ("", "0")
    try:
        cli.main(args=argv, prog_name="rtecl", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("rtecl: aborted", err=True)
        sys.exit(130)
    except click.ClickException as e:
        # One line like every other error; `--help` still shows the usage.
        click.echo(f"rtecl: error: {' '.join(e.format_message().split())}", err=True)
        sys.exit(e.exit_code)
    except RteclError as e:
        click.echo(f"rtecl: error: {e}", err=True)
        sys.exit(e.exit_code)
    except OSError as e:
        click.echo(f"rtecl: error: {e.filename or ''}: {e.strerror or e}", err=True)
        sys.exit(2)
    except Exception as e:  # noqa: BLE001 - an OpenCL error at run time, else a bug
        if debug:
            raise
        cl = sys.modules.get("pyopencl")  # imported by whatever used a device; --help needs none
        if cl is not None and isinstance(e, cl.Error):
            from rtecl.device import ACTIVE

            where = ", ".join(dict.fromkeys(rt.label for rt in ACTIVE)) or "the OpenCL runtime"
            what = " ".join(str(e).split())
            click.echo(f"rtecl: error: OpenCL error on {where} in {_opencl_step(e.__traceback__)}: {what}", err=True)
            sys.exit(2)
        kind = "internal consistency check failed" if isinstance(e, InternalError) else type(e).__name__
        msg = " ".join(str(e).split())
        click.echo(f"rtecl: internal error (a bug in rtecl, please report it): {kind}: {msg} "
                   f"(RTECL_DEBUG=1 shows the traceback)", err=True)
        sys.exit(InternalError.exit_code)


if __name__ == "__main__":
    main()
