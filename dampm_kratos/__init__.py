"""dampm-kratos: depth-averaged MPM runout from a DTM and a release zone, and its hand-off to KRATOS.

The one import package. Rooms: :mod:`.config` (validated case files), :mod:`.io` (every file read or
written), :mod:`.particles` (schema, particle sets, Algorithm 1), :mod:`.kernels` (compiled numerical
kernels with numpy references), :mod:`.plots`, :mod:`.info` and :mod:`.cli` (the ``dampm`` command).
"""
__version__ = "0.1.0"
