"""Numba kernels: small free functions over flat arrays (outputs last, marked `# outputs`)."""
