"""OpenCL sources of rtecl, shipped as package data; ``KERNEL_DIR`` is passed to the compiler with -I."""

from importlib import resources

KERNEL_DIR = resources.files(__name__)
