"""The OpenCL runtimes rtecl runs on: registering Intel's CPU runtime with the ICD loader
(``icd``), probing which devices can build the kernels (``probe``) and the host CPU's identity
(``cpu``). Device choice and program building are ``rtecl.device``'s."""
