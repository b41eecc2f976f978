"""One frame of ambient occlusion simulated on the engine: the record ``rtecl simulate`` prints and
writes as JSON, the image, and the frame's raw result."""

from __future__ import annotations

import dataclasses

import numpy as np

from rtecl.accel import accel_name
from rtecl.engine.config import EngineConfig
from rtecl.engine.energy import PRESETS as ENERGY_PRESETS, frame_energy
from rtecl.engine.frame import FrameResult, run_frame
from rtecl.engine.host_shading import SHADING
from rtecl.engine.tiles import SampleParams
from rtecl.host.diffuse import DiffuseParams
from rtecl.engine.report import channel_figures, figures, latency_percentile, units_detail
from rtecl.engine.engine import PLANE_TESTS
from rtecl.errors import InputError
from rtecl import queues as Q


@dataclasses.dataclass
class SimulationRun:
    """A simulated frame: the JSON record, the image (H, W) and the frame's raw result."""

    record: dict
    image: np.ndarray
    frame: FrameResult
    #: A sampled frame's replicates (rtecl.engine.tiles), ``frame`` the first; else empty.
    replicates: list = dataclasses.field(default_factory=list)
    #: With ``simulate(costs=True)``: each ray id's costs (uint32 (ids, RayCost)) and pixel.
    costs: np.ndarray | None = None
    pixel_of: np.ndarray | None = None


#: The models a frame may run on: the OpenCL engine, or the plain Python reference model
#: (rtecl.refmodel) that checks it.
MODELS = ("opencl", "reference")


def simulate(scene, image, rt, camera, ao, config: EngineConfig, shader: str = "tail",
             in_flight: int = 1, batch: int | None = None, progress: bool = False,
             shading: str = "ahead", parts: int = 1, model: str = "opencl",
             rays: np.ndarray | None = None, any_hit=False, sample: SampleParams | None = None,
             seeds: int = 1, costs: bool = False) -> SimulationRun:
    """One AO frame of ``scene`` (structure ``image``) on the engine with ``config``, or with
    ``rays`` (validated, ``rtecl.trace.validate_rays``) the frame of that ray stream, submitted
    in order with no shading (``host.shaders.RayStream``; ``any_hit``: one flag or one per ray;
    ``camera``, ``ao`` and ``shader`` unused; ``batch``: rays per batch); ``shading``
    "ahead" lets the shader prepare its rays where it can (rtecl.engine.shading_ahead), "online" has it
    make each when its parent's result comes back (the same figures). ``parts`` > 1 cuts the
    frame into that many bands simulated apart on the host's cores, whose figures are
    approximate (rtecl.engine.bands); 1 is the exact model. ``sample`` (below a fraction of 1)
    simulates replicates of a stratified sample of the frame's tiles instead, whose figures are
    estimates with error bars (rtecl.engine.tiles). ``seeds`` > 1 simulates the exact frame with
    seeds ``ao.seed`` + 0 .. ``seeds`` - 1 and reports each figure's mean and spread
    (rtecl.engine.replicates; the image is the first seed's). ``model`` "reference" runs the
    frame on the reference model instead (``rt`` unused), which the OpenCL engine equals counter
    for counter. ``costs`` keeps each ray's costs for heat maps (rtecl.engine.heat; an exact
    frame of pixels only)."""
    if model not in MODELS:
        raise InputError(f"model={model!r}: expected one of {', '.join(MODELS)}")
    if rays is not None and parts != 1:
        raise InputError(f"--parts {parts}: a ray stream runs as one exact frame (expected --parts 1 with --rays)")
    sampled = check_frames(sample, seeds, parts, rays is not None)
    if costs and (sampled or seeds > 1 or parts != 1 or rays is not None):
        raise InputError("--heatmap: an exact frame's pixels (expected no --rays, --parts, --sample-tiles or --seeds)")
    if model == "opencl" and shading not in SHADING:
        raise InputError(f"shading={shading!r}: expected one of {', '.join(SHADING)}")
    if isinstance(parts, bool) or not isinstance(parts, int) or parts < 1:
        raise InputError(f"parts={parts!r}: expected a whole number of bands, at least 1")
    if model == "reference":
        _reference_limits(camera, ao, parts, batch, rays, sample.fraction * sample.replicates if sampled else seeds)
    from rtecl.host.diffuse import DIFFUSE_SHADERS, DiffuseParams
    from rtecl.host.shaders import SHADERS, RayStream

    kwargs = {"in_flight": in_flight} if shader == "continuation" else {}
    primary = camera.rays() if rays is None else None
    # The workload is the parameters': AO, or diffuse paths (rtecl.host.diffuse).
    models = DIFFUSE_SHADERS if isinstance(ao, DiffuseParams) else SHADERS

    def make_shader(params=ao):
        return models[shader](scene, primary, params, **kwargs) if rays is None else RayStream(rays, any_hit)

    if sampled or seeds > 1:
        from rtecl.engine.replicates import run_replicates, sampled_plans, seed_plans

        plans = sampled_plans(camera, ao, config, sample) if sampled else seed_plans(camera, ao, config, seeds)
        rec, img, frames = run_replicates(scene, image, rt, camera, ao, config, shader, make_shader, plans, batch,
                                          progress, shading, model, _record, sample if sampled else None)
        return SimulationRun(rec, img, frames[0], frames)
    if model == "reference":
        from rtecl.refmodel.engine import ReferenceEngine

        sh = make_shader()
        engine = ReferenceEngine(image, config, costs=sh.id_count if costs else 0)
        with np.errstate(all="ignore"):  # as the kernel's IEEE arithmetic: infinities are expected
            frame = engine.run(sh)
        rec = _record(scene, image, camera, ao, config, shader, frame, engine.sizes, "reference",
                      {"model": "reference (rtecl.refmodel, plain Python)"}, engine.treelets,
                      sh if rays is not None else None)
        rec.update(in_flight=sh.in_flight if rec["shader"] == "continuation" else None, shading="online",
                   batch=None, approximate=None, counters=frame.counters, config=config.as_dict())
        return SimulationRun(rec, _image(frame, camera, rays), frame, **_costs(engine, sh, costs))
    from rtecl.engine.bands import run_split_frame

    if parts == 1:
        from rtecl.engine.engine import Engine

        sh = make_shader()
        engine = Engine(image, rt, config, costs=sh.id_count if costs else 0)
        frame = run_frame(engine, sh, batch=batch, progress=progress, ahead=shading == "ahead")
    else:
        frame, engine, sh = run_split_frame(image, rt, config, make_shader, parts, batch=batch,
                                            progress=progress, ahead=shading == "ahead")
    rec = _record(scene, image, camera, ao, config, shader, frame, engine.counted_sizes(), rt.name, rt.provenance(),
                  engine.treelets, sh if rays is not None else None)
    if engine.treelets is not None:
        rec["defer_onchip_bytes"] = engine.defer_onchip_bytes
    rec["in_flight"] = sh.in_flight if rec["shader"] == "continuation" else None
    rec["shading"] = "ahead" if shading == "ahead" and sh.can_prepare else "online"
    rec["batch"] = batch
    # Approximate figures are marked where every reader of the record finds them.
    rec["approximate"] = {"method": "bands", "parts": parts, "bands": frame.parts} if parts > 1 else None
    rec["counters"] = frame.counters
    rec["config"] = config.as_dict()
    return SimulationRun(rec, _image(frame, camera, rays), frame, **_costs(engine, sh, costs and parts == 1))


def _costs(engine, shader, wanted: bool) -> dict:
    """``SimulationRun``'s per-ray costs and pixels, where they were kept."""
    if not wanted:
        return {}
    return {"costs": engine.ray_costs(), "pixel_of": shader.pixel_of(np.arange(shader.id_count))}


def check_frames(sample: SampleParams | None, seeds: int, parts: int, stream: bool) -> bool:
    """Refuse two ways of running several frames at once (before any work); whether ``sample``
    samples the frame."""
    sampled = sample is not None and not sample.exact
    if sampled and parts != 1:
        raise InputError(f"--sample-tiles {sample.fraction} with --parts {parts}: two approximations at once "
                         "(expected one of them)")
    if sampled and stream:
        raise InputError(f"--sample-tiles {sample.fraction}: a ray stream has no tiles (expected it without --rays)")
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise InputError(f"--seeds {seeds!r}: expected a whole number of seeds, at least 1")
    if seeds > 1 and (sampled or parts != 1 or stream):
        what = "--sample-tiles (its replicates are its samples)" if sampled else \
            "--parts" if parts != 1 else "--rays (a ray stream has no seed)"
        raise InputError(f"--seeds {seeds}: exact frames with {seeds} seeds; not with {what}")
    return sampled


def _reference_limits(camera, ao, parts, batch, rays, share):
    """Refuse what the reference model cannot run: bands, batches, large frames (``share``: the
    frames it runs, as a multiple of the whole one)."""
    from rtecl.engine.limits import check_reference_frame, check_reference_rays

    if parts != 1:
        raise InputError(f"--parts {parts}: the reference model runs the exact frame only (expected --parts 1)")
    if batch is not None:
        raise InputError(f"--batch {batch}: the reference model submits the whole frame at once (expected no --batch)")
    if rays is not None:
        check_reference_rays(len(rays))
    else:
        check_reference_frame(camera.width, camera.height, ao.spp, share)


def _image(frame, camera, rays):
    """The frame's image: (H, W) of AO, or for a ray stream 1/0 by ray (hit or not)."""
    return frame.image if rays is not None else frame.image.reshape(camera.height, camera.width)


def _record(scene, image, camera, ao, config, shader, frame, record_bytes, device, provenance, treelets,
            stream=None) -> dict:
    """The figures of a frame, whichever model ran it; ``stream``: a ray stream's shader
    (RayStream), whose frame has no camera, AO or shader model."""
    rec = {
        "scene": scene.name, "triangles": scene.triangle_count, "accel": accel_name(image),
        "vertex_layout": image.vertex_layout.name.lower(), "shader": shader, "l2": config.l2, "treelets": config.treelets, "width": camera.width,
        "height": camera.height, "spp": ao.spp, "seed": ao.seed, "ao_length": ao.length, "ao_pattern": ao.pattern, "ao_packets": ao.packets,
        "device": device,
        "provenance": provenance, "workload": "ao",
    }
    if isinstance(ao, DiffuseParams):
        lit = scene.lights is not None
        rec.update(workload="diffuse", depth=ao.depth, albedo=ao.albedo, next_event_rays=lit,
                   sky=None if lit else ao.sky, ambient=None if lit else ao.ambient)
    if stream is not None:
        rec.update(dict.fromkeys(("width", "height", "spp", "seed", "ao_length", "ao_pattern", "ao_packets")),
                   shader=stream.name, workload="rays", stream_rays=stream.n_pixels,
                   stream_any_hit=int(np.count_nonzero(stream.records["flags"] & Q.QUEUE_RAY_ANY_HIT)))
    if treelets is not None:
        rec["treelet_summary"] = treelets.summary()
    rec["record_bytes"] = record_bytes
    rec.update(figures(frame.counters, frame.cycles, config, frame.host_s, rec["record_bytes"]))
    rec["mem_latency_p99"] = latency_percentile(frame.latency_histogram, 99)
    rec.update(channel_figures(frame.channel_bytes, frame.cycles, config))
    if rec["mem_latency_mean"] is not None:
        rec["mem_latency_text"] = f"{rec['mem_latency_mean']:,.0f} / {rec['mem_latency_p99']:,.0f}"
    rec["units_detail"] = units_detail(frame.unit_counters, frame.cycles)
    # The frame's energy under every named preset (rtecl.engine.energy), from its counters.
    c = {**frame.counters, "ray_bytes": rec["ray_bytes"]}
    planes = PLANE_TESTS[image.layout]
    rec["energy"] = {name: frame_energy(c, frame.cycles, config.units, config.l2, planes, e,
                                        config.treelet_prefetch)
                     for name, e in ENERGY_PRESETS.items()}
    return rec
