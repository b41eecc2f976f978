"""``rtecl simulate``'s engine options, generated from ``EngineConfig``'s fields (as gem5 makes its
parameters' options from their declarations): one flag per field, ``--field-name``, with the
field's type, unit, help and default; a flag for every bool field has its ``--no-`` form; the
name fields take the values of the registry they are checked against. Each flag's default is
None, so that only the flags given override the configuration (a ``--config`` file's, else the
defaults). The combined flags that set both L1 caches at once stay as aliases (``ALIASES``).
``--preset`` takes a shipped preset (``rtecl.preset``) beneath whatever flags are given. The
options every command shares (``--device``, the builders', the formats', an AO frame's) are
declared here too, so that ``rtecl.cli`` holds the commands alone.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Sequence

import click

from rtecl.errors import InputError
from rtecl.engine.config import POWER_OF_TWO, UNLIMITED, EngineConfig, minimum, positive

#: Flags that set several fields at once: flag -> (fields, type, help).
ALIASES = {
    "l1_kb": (("l1_node_kb", "l1_vertex_kb"), int, "Size of each L1 cache (node and vertex) in kB."),
    "l1_ways": (("l1_node_ways", "l1_vertex_ways"), int, "Ways of each L1 cache."),
    "l1_line": (("l1_node_line", "l1_vertex_line"), int, "Line size of each L1 cache in bytes."),
}


class FiniteFloat(click.FloatRange):
    """A float range that also refuses NaN and infinities (click's FloatRange lets NaN through:
    every comparison with it is false)."""

    name = "finite float"

    def convert(self, value, param, ctx):
        rv = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return super().convert(rv, param, ctx)


class AOLength(FiniteFloat):
    """A positive finite AO ray length, or ``unbounded`` (inf)."""

    name = "AO length"

    def __init__(self):
        super().__init__(min=0, min_open=True)

    def convert(self, value, param, ctx):
        if isinstance(value, float) and value == math.inf or value == "unbounded":
            return math.inf
        return super().convert(value, param, ctx)


class LazyChoice(click.Choice):
    """A Choice whose values come from their registry when first needed (a command's help or its
    parsing), so that defining the command line imports no registry: ``rtecl --help`` loads
    neither numpy nor OpenCL."""

    def __init__(self, values: Callable[[], Sequence[str]]):
        self._values = values
        super().__init__((), case_sensitive=True)

    @property
    def choices(self) -> tuple[str, ...]:
        return tuple(self._values())

    @choices.setter
    def choices(self, _):
        pass  # click.Choice sets it on construction; the registry is the one source


class Rate(click.ParamType):
    """A positive whole number, or ``unlimited`` (None)."""

    name = "integer or unlimited"

    def __init__(self, unit: str):
        self.unit = unit

    def convert(self, value, param, ctx):
        if value is None or value == "unlimited":
            return value  # EngineConfig takes "unlimited" (None would mean: not given)
        try:
            n = int(value)
        except (TypeError, ValueError):
            n = 0
        if n < 1 or str(value).strip() != str(n):
            self.fail(f"{value!r}: expected a positive whole number of {self.unit}, or unlimited", param, ctx)
        return n


class PowerOfTwo(click.ParamType):
    """A whole number that is a power of two, at least ``low``."""

    name = "power of two"

    def __init__(self, low: int):
        self.low = low

    def convert(self, value, param, ctx):
        try:
            n = int(value)
        except (TypeError, ValueError):
            n = 0
        if n < self.low or n & (n - 1) or str(value).strip() != str(n):
            self.fail(f"{value!r}: expected a power of two, at least {self.low}", param, ctx)
        return n


def flag(name: str) -> str:
    """The option of field ``name``: ``--mem-row-bytes``."""
    return "--" + name.replace("_", "-")


def _option(f: dataclasses.Field):
    unit, text = f.metadata["unit"], f.metadata["help"]
    if f.name in UNLIMITED:
        default = "unlimited"
    elif isinstance(f.default, bool):
        default = "on" if f.default else "off"
    elif isinstance(f.default, int):
        default = f"{f.default:,}"
    else:
        default = str(f.default)
    help_ = f"{text[0].upper()}{text[1:]} [{unit}; default: {default}]"
    if f.type is bool:
        return click.option(f"{flag(f.name)}/--no-{flag(f.name)[2:]}", f.name, default=None, help=help_)
    if f.name in UNLIMITED:
        kind = Rate(UNLIMITED[f.name])
    elif f.name in EngineConfig.CHOICE_FIELDS:
        kind = LazyChoice(lambda name=f.name: EngineConfig.choices(name))
    elif f.name in POWER_OF_TWO:
        kind = PowerOfTwo(minimum(f.name) or 1)
    elif f.type is int:
        low = minimum(f.name)
        kind = click.IntRange(low) if low is not None else click.INT
    else:
        kind = FiniteFloat(min=0, min_open=positive(f.name))
    return click.option(flag(f.name), f.name, type=kind, default=None, help=help_)


def engine_options(command):
    """Decorate ``command`` with one option per EngineConfig field and the aliases; the command
    receives them as keyword arguments named after the fields (``config_overrides`` collects
    them)."""
    for name, (_, kind, text) in reversed(ALIASES.items()):
        command = click.option(flag(name), name, type=click.IntRange(1) if kind is int else kind, default=None,
                               help=f"{text} Alias: sets " + " and ".join(flag(n) for n in ALIASES[name][0]) + ".")(command)
    for f in reversed(dataclasses.fields(EngineConfig)):
        command = _option(f)(command)
    return command


def config_overrides(kwargs: dict) -> dict:
    """Take the engine options out of a command's keyword arguments: the EngineConfig fields
    they set (None: not given). A field's own flag wins over an alias that also sets it."""
    fields = {f.name for f in dataclasses.fields(EngineConfig)}
    out = {name: kwargs.pop(name) for name in fields if name in kwargs}
    for alias, (targets, _, _) in ALIASES.items():
        value = kwargs.pop(alias, None)
        for t in targets:
            if out.get(t) is None:
                out[t] = value
    return out


def preset_option(f):
    """``--preset NAME``: a shipped preset (rtecl.preset) of engine, workload and structure."""
    from rtecl.preset import names  # the standard library only: the help lists what is shipped

    return click.option("--preset", default=None, metavar="NAME",
                        help="A preset of engine, workload and structure settings shipped with rtecl: "
                             f"{', '.join(names())} (seed2010: the design's unpublished inputs as its own "
                             "invariants select them, docs/model.md); flags given with it override it.")(f)


def given_on_command_line(name: str) -> bool:
    """Whether the current command's parameter ``name`` came from the command line or the
    environment (not its default)."""
    from click.core import ParameterSource

    src = click.get_current_context().get_parameter_source(name)
    return src in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)


def preset_inputs(preset, **given) -> dict:
    """What a run takes from ``preset`` (None: nothing) where its flags in ``given`` were not
    given: the structure, the AO length and pattern, the vertex layout, the engine fields and
    the other build fields."""
    out = dict(given, engine={}, build={})
    if preset is None:
        return out
    from rtecl.preset import WORKLOAD_KEYS, load

    p = load(preset)
    build = dict(p.build)
    taken = {"accel": p.accel, "vertex_layout": build.pop("vertex_layout", None),
             **{flag: p.workload.get(field) for flag, field in WORKLOAD_KEYS.items()}}
    for name, value in taken.items():
        if value is not None and not given_on_command_line(name):
            out[name] = value
    # The build fields lie beneath the build flags, which the build applies after them (cli._params).
    out.update(engine=p.engine, build=build)
    return out


def accel_names() -> tuple[str, ...]:
    """Every structure, flat and two-level (a 2 suffix: bkd2 is the two-level B-KD tree)."""
    from rtecl.accel import ACCELS

    return tuple(ACCELS)


def registry(module: str, name: str):
    """A LazyChoice of the names of registry ``name`` in ``module``."""
    import importlib

    return LazyChoice(lambda: tuple(getattr(importlib.import_module(module), name)))


class SppRange(click.IntRange):
    """AO rays per pixel: 1 to SpawnWord.MAX (a ray's spawn count is packed in 15 bits), the
    bound read from the record when first needed."""

    def __init__(self):
        super().__init__(1)

    @property
    def max(self):
        from rtecl.queues import SpawnWord

        return SpawnWord.MAX

    @max.setter
    def max(self, _):
        pass


def device_option(f):
    """``--device``: an index from ``rtecl devices`` or a name substring (default: see rtecl.device)."""
    return click.option(
        "--device", "device", default=None, envvar="RTECL_DEVICE",
        help="OpenCL device: index from `rtecl devices` or a name substring (default: PYOPENCL_CTX, "
             "else the first that builds of a GPU, PoCL's CPU device, Intel's CPU runtime).",
    )(f)


def build_options(f):
    """Options of the structure builders and their on-disk cache."""
    f = click.option("--cache-dir", type=click.Path(file_okay=False), default=None,
                     help="Folder of cached builds (default: $RTECL_CACHE or the user cache folder).")(f)
    f = click.option("--leaf-size", type=int, default=None,
                     help="Maximum triangles per BVH leaf (default: BuildParams.max_leaf_size).")(f)
    f = click.option("--bins", type=int, default=None, help="SAH bins per axis (default: BuildParams.bins).")(f)
    f = click.option("--split", type=registry("rtecl.accel.params", "SPLITS"), default=None,
                     help="How a node is split: sah (default) or spatial-median (the middle of its "
                          "centroid bounds along their longest axis).")(f)
    return f


def format_options(f):
    """``--two-level`` and ``--vertex-layout``: what the functional commands build besides the
    structure's name."""
    f = click.option("--vertex-layout", type=registry("rtecl.accel.params", "VERTEX_LAYOUTS"), default="copies",
                     show_default=True,
                     help="copies: 48 B triangle records with their own vertices; indexed: 16 B index "
                          "records and shared 16 B vertices.")(f)
    f = click.option("--two-level", is_flag=True,
                     help="Two levels: the structure with a 2 suffix (instances share bottom trees).")(f)
    return f


def ao_frame_options(f):
    """Scene, structure, AO sampling and image size: what ``render`` and ``simulate`` share."""
    for opt in reversed([
        click.option("--scene", "scene_name", default=None, help="Scene (default: the built-in default)."),
        click.option("--accel", type=LazyChoice(accel_names), default="bkd", show_default=True),
        click.option("--spp", type=SppRange(), default=16, show_default=True,
                     help="AO rays per pixel (a ray's spawn count is packed in 15 bits)."),
        click.option("--width", type=click.IntRange(1), default=None, help="Default: the camera preset's."),
        click.option("--height", type=click.IntRange(1), default=None, help="Default: the camera preset's."),
        click.option("--seed", type=click.IntRange(0, 2**64 - 1), default=0, show_default=True,
                     help="Seed of the AO samples (0 to 2^64 - 1)."),
        click.option("--ao-length", type=AOLength(), default=0.1, show_default=True,
                     help="Maximum AO ray length as a fraction of the scene's bounding-box diagonal, or "
                          "unbounded."),
        click.option("--ao-pattern", type=registry("rtecl.host.sampling", "PATTERNS"), default="hashed",
                     show_default=True,
                     help="Where a pixel's AO samples lie: hashed (independent directions), stratified "
                          "(one per cell of a g x g grid, spp = g*g, a thread's 4 in neighbouring cells), "
                          "packet-floor (each 4 consecutive samples share one direction: the coherence floor)."),
        click.option("--ao-packets", type=click.Choice(("pixel", "interleaved")), default="pixel", show_default=True,
                     help="Tail shaders: which rays go side by side into the queue, so that a thread takes them "
                          "together: pixel (4 samples of one pixel) or interleaved (sample k of 4 neighbouring "
                          "pixels, stored when the last of their primary results comes back)."),
        click.option("--workload", type=registry("rtecl.host.diffuse", "WORKLOADS"), default="ao", show_default=True,
                     help="ao: SPP ambient-occlusion rays per primary hit; diffuse: SPP paths of --depth diffuse "
                          "bounces under a uniform sky (closest-hit rays, unbounded unless --ao-length is given; "
                          "rtecl.host.diffuse)."),
        click.option("--depth", type=int, default=None,
                     help="--workload diffuse: diffuse bounces per path (default 2)."),
        click.option("--albedo", type=FiniteFloat(min=0, max=1), default=None,
                     help="--workload diffuse: every surface's diffuse reflectance (default 0.7)."),
    ]):
        f = opt(f)
    return f


def frame_params(spp, seed, ao_length, ao_pattern, ao_packets, workload, depth, albedo):
    """The frame's workload parameters from the options ``ao_frame_options`` declares: AOParams,
    or DiffuseParams for ``--workload diffuse`` (its rays unbounded unless ``--ao-length`` is
    given); ``--depth`` and ``--albedo`` are refused beside AO."""
    from rtecl.host.ao import AOParams
    from rtecl.host.diffuse import DiffuseParams

    if workload == "ao":
        for name, value in (("depth", depth), ("albedo", albedo)):
            if value is not None:
                raise InputError(f"--{name} {value}: a diffuse path's setting (expected it with --workload diffuse)")
        return AOParams(spp=spp, length=ao_length, seed=seed, pattern=ao_pattern, packets=ao_packets)
    given = {k: v for k, v in (("depth", depth), ("albedo", albedo)) if v is not None}
    if given_on_command_line("ao_length"):
        given["length"] = ao_length
    return DiffuseParams(spp=spp, seed=seed, pattern=ao_pattern, packets=ao_packets, **given)
