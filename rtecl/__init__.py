"""rtecl: a simulator of a hardware ray traversal engine (RTE) on OpenCL.

The package is laid out by the architecture of the machine it models:

- ``rtecl.scene`` / ``rtecl.loaders`` / ``rtecl.procedural`` / ``rtecl.camera``: input scenes and views;
- ``rtecl.accel``: host-side builders of the B-KD trees and the BVHs (binary, 4-wide, compressed
  8-wide; flat and two-level), serialized into byte images;
- ``rtecl.layouts``: every image record as a numpy dtype, mirrored in ``kernels/layouts.h``;
- ``rtecl.kernels``: the OpenCL sources: the functional traversal and the cycle-level engine;
- ``rtecl.queues``: the records the shader cores and the engine exchange;
- ``rtecl.host``: what the general-purpose cores do (ray generation, shading, treelet scheduling);
- ``rtecl.engine``: the engine's host side, its counters and report;
- ``rtecl.study``: the studies of ``rtecl reproduce``;
- ``rtecl.opencl`` / ``rtecl.device``: the OpenCL runtimes and the device the kernels run on;
- ``rtecl.cli``: the ``rtecl`` command.

Importing the package registers Intel's CPU runtime with the OpenCL ICD loader
(``rtecl.opencl.icd``): it must happen before the process's first OpenCL call.
"""

from rtecl.opencl import icd as _icd

__version__ = "0.1.0"

#: What importing rtecl did about Intel's CPU runtime (``rtecl devices`` prints it).
ICD_REGISTRATION = _icd.register()
