"""Presets: named TOML files shipped in the package (``rtecl/presets/NAME.toml``) that set what a
run's figures depend on besides the scene: the engine (EngineConfig fields), the workload (the
AO length, sample pattern and packet formation) and the structure (its name and BuildParams fields).

``--config`` stays a flat file of EngineConfig fields; a preset has sections because it also sets
what is not an engine field. Whatever a command's flags give explicitly overrides the preset.
"""

from __future__ import annotations

import dataclasses
from importlib import resources

from rtecl.errors import InputError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

#: A preset's sections and the keys each takes (engine: every EngineConfig field).
WORKLOAD_KEYS = {"ao_length": "length", "ao_pattern": "pattern", "ao_packets": "packets"}
SECTIONS = ("engine", "workload", "structure")


def names() -> tuple[str, ...]:
    """The presets shipped in the package, by name."""
    folder = resources.files("rtecl").joinpath("presets")
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml")))


@dataclasses.dataclass(frozen=True)
class Preset:
    """A loaded preset: its name, engine fields, AOParams fields (``length``, ``pattern``), the
    structure's name (None: the command's) and its BuildParams fields."""

    name: str
    engine: dict
    workload: dict
    accel: str | None
    build: dict

    def engine_config(self, **overrides):
        """The preset's EngineConfig with ``overrides`` (None: keep) applied."""
        from rtecl.engine.config import EngineConfig

        return EngineConfig(**self.engine).replace(**overrides)


def load(name: str) -> Preset:
    """The preset ``name``; an unknown name, section or key, or a bad value, is a one-line error
    naming the preset's file and the field."""
    known = names()
    if name not in known:
        raise InputError(f"--preset {name!r}: no such preset; the presets: {', '.join(known)}")
    path = f"rtecl/presets/{name}.toml"
    data = tomllib.loads(resources.files("rtecl").joinpath("presets", f"{name}.toml").read_text(encoding="utf-8"))
    for section in data:
        if section not in SECTIONS or not isinstance(data[section], dict):
            raise InputError(f"{path}: unknown section [{section}]; expected {', '.join(SECTIONS)}")
    return parse(path, name, data)


def parse(path: str, name: str, data: dict) -> Preset:
    """A Preset from the tables of its file ``path``, each field checked where it is used."""
    from rtecl.accel import ACCELS
    from rtecl.accel.params import BuildParams
    from rtecl.engine.config import EngineConfig
    from rtecl.host.ao import AOParams

    engine, workload = dict(data.get("engine", {})), dict(data.get("workload", {}))
    structure = dict(data.get("structure", {}))
    fields = {f.name for f in dataclasses.fields(EngineConfig)}
    for key, section, allowed in (*((k, "engine", fields) for k in engine),
                                  *((k, "workload", WORKLOAD_KEYS) for k in workload),
                                  *((k, "structure", {"accel"} | {f.name for f in dataclasses.fields(BuildParams)})
                                    for k in structure)):
        if key not in allowed:
            raise InputError(f"{path}: [{section}] {key}: unknown field; expected one of {', '.join(sorted(allowed))}")
    ao = {WORKLOAD_KEYS[k]: AOParams.length_from(v) if k == "ao_length" else v for k, v in workload.items()}
    accel = structure.pop("accel", None)
    if accel is not None and accel not in ACCELS:
        raise InputError(f"{path}: [structure] accel={accel!r}: expected one of {', '.join(ACCELS)}")
    try:
        EngineConfig(**engine)
        AOParams(**ao)
        BuildParams(**structure)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    return Preset(name, engine, ao, accel, structure)
