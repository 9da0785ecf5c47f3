"""Compiled numerical kernels (numba), each beside a plain-numpy reference of the same signature."""
