"""numba as the package's compiled kernels import it: ``from dampm_kratos.kernels.jit import numba``.

The one difference from ``import numba``: numba's first compilation or cache load in a process imports
``numba.np.arraymath``, whose import probes for a BLAS by importing ``scipy.linalg.cython_blas`` — with
scipy's array-API layer and ``numpy.f2py`` that is 0.13-0.26 s of every short run's start on this
machine (benchmarks/RESULTS.md, "Whole processes"), for a result (``arraymath._HAVE_BLAS``) that only
chooses how a compiled ``np.convolve`` / ``np.correlate`` takes its inner product (BLAS or a loop). No
kernel of this package calls either, or any other BLAS routine. So :func:`_arraymath_without_blas_probe`
imports ``numba.np.arraymath`` once, here, with that one scipy module marked absent for the duration of
the import, then unmarks it: scipy and ``scipy.linalg`` import normally afterwards (and numba's own
``ensure_blas``, which a compiled ``np.dot`` or ``np.linalg`` call runs when it is typed, finds it).
Where scipy's BLAS module is already imported the probe is free and nothing is changed.
"""
from __future__ import annotations

import sys

import numba

_PROBED = "scipy.linalg.cython_blas"


def _arraymath_without_blas_probe() -> None:
    if "numba.np.arraymath" in sys.modules or _PROBED in sys.modules:
        return
    sys.modules[_PROBED] = None          # an import of it raises ImportError: numba's probe says "no BLAS"
    try:
        import numba.np.arraymath  # noqa: F401
    except ImportError:                  # a numba whose modules are laid out otherwise: it probes as it likes
        pass
    finally:
        if sys.modules.get(_PROBED, False) is None:
            del sys.modules[_PROBED]


_arraymath_without_blas_probe()

__all__ = ["numba"]
