"""Triton kernels and their launchers (installed as ``fastsweep.kernels``).

Importing a submodule imports triton: set ``TRITON_INTERPRET=1`` before that to run the kernels
on CPU tensors (tests do this; see ``fastsweep.backend``).
"""
