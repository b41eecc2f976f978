"""The cycle-level model of the ray traversal engine (SPEC §1, §4, §5).

``simulate`` runs one frame of ambient occlusion through the engine and returns the record that
``rtecl simulate`` prints and writes as JSON (``rtecl.engine.simulation``). The modules, by job:
``config`` (the parameters), ``records`` and ``counters`` (what the kernel keeps), ``report``
(figures from counters), ``engine`` (one engine resident on a device), ``memory`` (where its
records live in main memory), ``launches`` (running it), ``limits`` (what a frame may ask),
``frame`` (the host's loop of launch, shade, submit), ``host_shading`` and ``shading_ahead``
(the shader beside the engine), ``bands`` (one frame on several cores, approximately).

Importing this package loads no OpenCL: the names below are looked up on first use, so that
the configuration, the records and the report need no device.
"""

from __future__ import annotations

import importlib

#: Where each name of the package's surface lives.
_SURFACE = {
    "EngineConfig": "rtecl.engine.config", "Engine": "rtecl.engine.engine", "FrameResult": "rtecl.engine.frame",
    "SHADING": "rtecl.engine.host_shading", "SimulationRun": "rtecl.engine.simulation",
    "simulate": "rtecl.engine.simulation",
}

__all__ = sorted(_SURFACE)


def __getattr__(name: str):
    if name in _SURFACE:
        return getattr(importlib.import_module(_SURFACE[name]), name)
    raise AttributeError(f"module 'rtecl.engine' has no attribute {name!r}")
