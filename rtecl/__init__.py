"""rtecl: a simulator of a hardware ray traversal engine (RTE) on OpenCL.

The package is laid out by the architecture of the machine it models:

- ``rtecl.scene`` / ``rtecl.loaders`` / ``rtecl.procedural`` / ``rtecl.camera``: input scenes and views;
- ``rtecl.accel``: host-side builders of the B-KD tree and the two BVHs, serialized into byte images;
- ``rtecl.layouts``: every memory record as a numpy dtype, mirrored in ``kernels/layouts.h``;
- ``rtecl.kernels``: the OpenCL sources (functional traversal now, the cycle model later);
- ``rtecl.host``: what the general-purpose cores do (ray generation, shading);
- ``rtecl.cli``: the ``rtecl`` command.
"""

__version__ = "0.1.0"
