"""``rtecl simulate``: the cycle-level engine on an AO frame, a sampled frame or a ray stream (its
options, their checks and what it prints and writes)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from rtecl.config_options import (FiniteFloat, ao_frame_options, build_options, config_overrides, device_option, engine_options,
                                  format_options, preset_inputs, preset_option, registry)
from rtecl.cli_common import accel_name, build_image, check_cache_dir, load_rays
from rtecl.errors import InputError
from rtecl.outputs import check_output, write_output, write_text


#: What a ray stream has no use for: the AO frame's and the shader's parameters.
_NOT_WITH_RAYS = ("shader", "in_flight", "spp", "width", "height", "seed", "ao_length", "ao_pattern", "ao_packets",
                  "workload", "depth", "albedo")


def _stream_rays(path, image_path):
    """``rtecl simulate --rays``: the stream's rays, checked as ``rtecl trace`` checks them; the
    AO frame's options and ``--image`` are refused beside it."""
    from rtecl.config_options import given_on_command_line

    for name in _NOT_WITH_RAYS:
        if given_on_command_line(name):
            raise InputError(f"--{name.replace('_', '-')}: a ray stream is submitted as it is, with no camera, AO or "
                             "shading (expected no such option with --rays)")
    if image_path:
        raise InputError("--image: a ray stream makes no image (expected no --image with --rays)")
    rays = load_rays(path)
    if not len(rays):
        raise InputError(f"--rays {path}: holds no rays (expected at least one)")
    return rays


@click.command()
@ao_frame_options
@click.option("--shader", type=registry("rtecl.host.shaders", "SHADERS"), default="tail", show_default=True,
              help="Shader model: tail recursion or continuations (SPEC §4).")
@click.option("--in-flight", type=click.IntRange(1), default=1, show_default=True,
              help="Continuations: AO rays a pixel has in flight at once.")
@click.option("--batch", type=click.IntRange(1), default=None,
              help="Pixels per batch (bounds memory; default: the whole frame).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="TOML file of engine parameters (rtecl.engine.config.EngineConfig fields).")
@preset_option
@engine_options
@click.option("--shading", type=registry("rtecl.engine.host_shading", "SHADING"), default="ahead", show_default=True,
              help="The shader makes its rays ahead from the functional primary hits where it can, "
                   "or as each result comes back (the same figures; ahead the engine does not stop "
                   "for the host).")
@click.option("--parts", type=click.IntRange(1), default=1, show_default=True,
              help="APPROXIMATE for more than 1: cut the frame into this many bands of pixels, each "
                   "simulated by an engine of its own, as many at once as the host has cores, and "
                   "merge their figures as if one engine had run them one after another from cold "
                   "caches (rtecl.engine.bands; the image and the rays stay exact). 1 is the exact model.")
@click.option("--sample-tiles", "sample_tiles", type=FiniteFloat(min=0, min_open=True, max=1), default=1.0,
              show_default=True,
              help="APPROXIMATE below 1: simulate this stratified random fraction of the frame's 8x8 tiles "
                   "(one per stratum of about 1/F neighbouring tiles), in --replicates independent samples, "
                   "and report each figure as the full frame's estimate with a 95% interval "
                   "(rtecl.engine.tiles). 1 is the exact frame.")
@click.option("--replicates", type=click.IntRange(1), default=4, show_default=True,
              help="With --sample-tiles: independent samples of tiles, whose spread gives the intervals.")
@click.option("--sample-queue", type=registry("rtecl.engine.tiles", "QUEUES"), default="full", show_default=True,
              help="With --sample-tiles: the input queue's capacity, as configured (full) or scaled by the "
                   "sampled fraction (scaled).")
@click.option("--seeds", type=click.IntRange(1), default=1, show_default=True,
              help="Simulate the exact frame with this many seeds (--seed, --seed + 1, ...) and report each "
                   "figure as their mean, with its spread and a 95% interval (the image is the first seed's).")
@click.option("--model", type=registry("rtecl.engine.simulation", "MODELS"), default="opencl", show_default=True,
              help="opencl: the cycle-level OpenCL engine; reference: the plain Python reference model "
                   "that checks it counter for counter (rtecl.refmodel; no device; frames of up to "
                   "12,000 rays, about a minute).")
@click.option("--rays", "rays_path", type=click.Path(dir_okay=False), default=None,
              help="Simulate this ray stream instead of an AO frame: a .npy of float32 (N, 8) rays in "
                   "rtecl trace's format, submitted in file order (--batch: rays per batch), with no "
                   "shading; the figures are any frame's.")
@click.option("--any-hit", is_flag=True, help="With --rays: occlusion rays (any hit within [tmin, tmax]).")
@click.option("--energy-preset", "energy_presets", multiple=True, type=registry("rtecl.engine.energy", "PRESETS"),
              help="Report the frame's energy under this preset of rtecl.engine.energy (repeatable; "
                   "default: every preset).")
@click.option("--energy", "energy_path", type=click.Path(dir_okay=False), default=None,
              help="TOML file of energy parameters (rtecl.engine.energy.EnergyConfig fields, pJ; a "
                   "'preset' key names the preset they override), reported beside the presets.")
@click.option("--heatmap", "heatmap_path", type=click.Path(dir_okay=False), default=None,
              help="Write a false-colour heat map (.png with a colour bar, or .exr of the values) of each "
                   "pixel's --heatmap-of, summed over its rays, a packet's shared costs split over its rays "
                   "(rtecl.engine.heat).")
@click.option("--heatmap-of", type=registry("rtecl.engine.heat", "QUANTITIES"), default="nodes", show_default=True,
              help="nodes / vertices: bytes from the L1 node / vertex cache; misses: L1 misses and merged misses; latency: "
                   "cycles from store to result; energy: nJ of the caches, memory fills and tests (the first "
                   "--energy-preset; leakage and ray records not per pixel).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Write the record (figures, raw counters, config) as JSON.")
@click.option("--image", "image_path", type=click.Path(dir_okay=False), default=None,
              help="Write the AO image (.png or .exr).")
@click.option("--stats", "stats_path", type=click.Path(dir_okay=False), default=None,
              help="Write every raw counter as text, one a line: name, value, unit, description.")
@build_options
@format_options
@device_option
def simulate(scene_name, accel, shader, in_flight, spp, width, height, seed, ao_length, ao_pattern, ao_packets, workload,
             depth, albedo, batch, config_path, preset, shading, parts, sample_tiles, replicates, sample_queue, seeds,
             model, rays_path, any_hit, energy_presets, energy_path, heatmap_path, heatmap_of, json_path, image_path,
             stats_path, bins, split,
             leaf_size, cache_dir, two_level, vertex_layout, device, **engine):
    """Simulate the ray traversal engine cycle by cycle on an AO frame and report SPEC §5's figures."""
    import dataclasses

    from rtecl.camera import camera_for
    from rtecl.catalog import load_scene
    from rtecl.device import runtime
    from rtecl.engine import EngineConfig, simulate as run
    from rtecl.engine.simulation import check_frames
    from rtecl.engine.limits import check_frame
    from rtecl.engine.report import format_column
    from rtecl.engine.tiles import SampleParams, strata
    from rtecl.config_options import frame_params, given_on_command_line
    from rtecl.imagefile import check_image_path, write_image

    for path, option in ((json_path, "--json"), (image_path, "--image"), (stats_path, "--stats")):
        if path:
            check_output(path, option)
    if image_path:
        check_image_path(image_path, "--image")
    if heatmap_path is None and given_on_command_line("heatmap_of"):
        raise InputError(f"--heatmap-of {heatmap_of}: expected --heatmap F.png beside it (the file the heat map "
                         "goes to)")
    if heatmap_path is not None:
        from rtecl.heatmap import check_heatmap_path

        check_heatmap_path(heatmap_path, "--heatmap")
        if rays_path:
            raise InputError("--heatmap: a ray stream has no pixels (expected no --heatmap with --rays)")
    check_cache_dir(cache_dir)
    stream = _stream_rays(rays_path, image_path) if rays_path else None
    if any_hit and stream is None:
        raise InputError("--any-hit: only a ray stream's rays are flagged (expected it with --rays)")
    from rtecl.engine import energy

    custom = energy.load(energy_path) if energy_path else None
    chosen = preset_inputs(preset, accel=accel, ao_length=ao_length, ao_pattern=ao_pattern, ao_packets=ao_packets,
                           bins=bins, vertex_layout=vertex_layout)
    accel, ao_length, ao_pattern, ao_packets, vertex_layout = (
        chosen[k] for k in ("accel", "ao_length", "ao_pattern", "ao_packets", "vertex_layout"))
    fields = dict(chosen["engine"])
    if config_path:
        fields.update(EngineConfig.toml_fields(config_path))
    cfg = EngineConfig.from_fields(fields, config_path).replace(**config_overrides(engine))
    rt = runtime(device) if model == "opencl" else None
    sc = load_scene(scene_name)
    cam = camera_for(sc)
    cam = dataclasses.replace(cam, width=width or cam.width, height=height or cam.height)
    if shader == "continuation" and in_flight > spp:
        raise InputError(f"--in-flight {in_flight}: expected at most --spp ({spp}), the AO rays a pixel has")
    sample = SampleParams(sample_tiles, replicates, sample_queue)
    check_frames(sample, seeds, parts, stream is not None)
    if heatmap_path is not None and (parts != 1 or not sample.exact or seeds > 1):
        raise InputError("--heatmap: an exact frame's pixels (expected no --parts, --sample-tiles or --seeds)")
    ao = frame_params(spp, seed, ao_length, ao_pattern, ao_packets, workload, depth, albedo)
    # Rays per primary hit: AO samples, or every bounce of every path.
    rays_per_hit = spp * getattr(ao, "depth", 1)
    if stream is None:
        check_frame(cam.width, cam.height, rays_per_hit, batch, parts)
        if not sample.exact:
            strata(cam.width, cam.height, sample.fraction)  # a frame too small is refused before the build
    if model == "reference":  # before the build: what it cannot run is refused at once
        from rtecl.engine.limits import check_reference_frame, check_reference_rays

        if stream is None:
            check_reference_frame(cam.width, cam.height, rays_per_hit,
                                  seeds if sample.exact else sample.fraction * sample.replicates)
        else:
            check_reference_rays(len(stream))
    img = build_image(sc, accel, bins, leaf_size, cache_dir, two_level=two_level, vertex_layout=vertex_layout,
                      extra=chosen["build"], split=split)
    result = run(sc, img, rt, cam, ao, cfg, shader=shader, in_flight=in_flight, batch=batch, progress=True,
                 shading=shading, parts=parts, model=model, rays=stream, any_hit=any_hit, sample=sample, seeds=seeds,
                 costs=heatmap_path is not None)
    rec = result.record
    paths = f", diffuse paths of {ao.depth} bounces" if workload == "diffuse" else ""
    frame = (f"{cam.width}x{cam.height}x{spp}{paths}, {shader}" if stream is None else
             f"the {len(stream):,} {'occlusion ' if any_hit else ''}rays of {rays_path}, unshaded")
    if stream is not None:
        rec["stream_path"] = str(rays_path)
    click.echo(f"{sc.name} ({sc.triangle_count:,} triangles), {accel_name(accel, two_level)}, "
               f"{vertex_layout} vertices, L2 {'on' if cfg.l2 else 'off'}, "
               f"treelets {'on' if cfg.treelets else 'off'}, {cfg.units} unit{'s' if cfg.units > 1 else ''}, "
               f"{frame} on {rt.label if rt else 'the reference model'}"
               + (f", preset {preset}" if preset else ""))
    rec["preset"] = preset
    approx = rec["approximate"]
    if approx and approx["method"] == "bands":
        click.echo(f"APPROXIMATE: {parts} bands simulated apart and merged (--parts; the image and the rays "
                   f"are exact, the other figures not: see README)")
    elif approx:
        sampled = sum(approx["sampled_pixels"]) / len(approx["sampled_pixels"]) / (cam.width * cam.height)
        loose = approx["unbounded"]
        click.echo(f"APPROXIMATE: {approx['replicates']} replicates of {approx['strata']:,} of the frame's "
                   f"{approx['tiles']:,} tiles ({sampled:.1%} of its pixels, --sample-tiles {approx['fraction']:g}); "
                   f"each figure the full frame's estimate ± the half-width of its 95% interval; "
                   + ("no validation vouches for this fraction (benchmarks/sampling.py)" if loose is None else
                      f"not bounded at F = {approx['validated_at']:g} in the validation: {', '.join(loose) or 'none'}"))
    elif rec.get("seeds"):
        click.echo(f"MEAN of {seeds} exact frames, seeds {rec['seeds']['seeds'][0]} to {rec['seeds']['seeds'][-1]}: "
                   f"each figure ± the half-width of its 95% interval (sd: the seed-to-seed spread)")
    click.echo(format_column(rec))
    if energy_presets:
        rec["energy"] = {n: rec["energy"][n] for n in dict.fromkeys(energy_presets)}
    if custom is not None:
        name = Path(energy_path).stem
        rec["energy"][name] = energy.record_energy(rec, custom)
        rec["energy_config"] = {name: dataclasses.asdict(custom)}
    click.echo(energy.format_energy(rec["energy"]))
    if json_path:
        write_text(json_path, "--json", json.dumps(rec, indent=2))
    if image_path:
        write_output(image_path, "--image", lambda p: write_image(p, result.image))
    if stats_path:
        from rtecl.engine.counters import dump

        write_text(stats_path, "--stats", dump(rec["counters"]) + "\n")
    if heatmap_path:
        _write_heatmap(heatmap_path, heatmap_of, result, cfg, img, cam, sc, energy_presets, shader)


def _write_heatmap(path, quantity, result, cfg, img, cam, sc, energy_presets, shader):
    """``--heatmap``: the frame's per-pixel ``quantity`` as a heat map, and one line on it."""
    from rtecl.engine import energy, heat
    from rtecl.engine.engine import PLANE_TESTS
    from rtecl.heatmap import read_heatmap_scale, write_heatmap

    preset = (energy_presets or tuple(energy.PRESETS))[0]
    values = heat.ray_values(result.costs, quantity, cfg, PLANE_TESTS[img.layout], energy.PRESETS[preset])
    per_pixel = heat.pixel_values(values, result.pixel_of, cam.width * cam.height).reshape(cam.height, cam.width)
    unit = heat.QUANTITIES[quantity] + (f", {preset}" if quantity == "energy" else "")
    title = f"{sc.name}, {result.record['accel']}, {shader}: {quantity} per pixel (engine)"
    write_output(path, "--heatmap", lambda p: write_heatmap(p, per_pixel, quantity, unit, title=title))
    scale = read_heatmap_scale(path)
    extra = ""
    if quantity == "energy":
        extra = (f"; {heat.dynamic_share(per_pixel, result.record['energy'][preset]):.0%} of the frame's energy "
                 "(leakage and ray records are no pixel's)")
    click.echo(f"{path}: heat map of {quantity} ({unit} per pixel), scale {scale['scale_min']:g} to "
               f"{scale['scale_max']:g}; {per_pixel.sum():,.0f} in all, {per_pixel.mean():,.1f} a pixel{extra}")
