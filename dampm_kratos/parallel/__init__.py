"""The decomposition object: the only room of the package that imports mpi4py."""
from .decomposition import Decomposition, SerialDecomposition, make_decomposition, strip_bounds

__all__ = ["Decomposition", "SerialDecomposition", "make_decomposition", "strip_bounds"]
