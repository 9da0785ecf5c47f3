"""Compile every numba kernel into numba's on-disk cache: ``python -m dampm_kratos.warmup``.

The kernels are compiled with ``cache=True``: the first process that calls one compiles it (seconds) and
stores the machine code beside the source (or in ``NUMBA_CACHE_DIR``); every later process loads it.
``scripts/bootstrap.sh`` runs this once after installing, so that a user's first ``dampm`` command does
not pay the compilation. It runs the chain of a tiny generated case — particles, a few steps of the
runout with each shape-function order and each thickness mode, the conversion — in a temporary folder,
which calls each kernel with the argument types the commands use. Prints the wall time it took.
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

CASE = """
[terrain]
expression = "0.2 * x + 0.05 * y"
extent = [0, 0, 40, 30]
cell = 1.0
crs = "EPSG:32632"

[release]
path = "release.geojson"
thickness = 1.0

[particles]
n = 400

[time]
end = "0.5 s"

[outputs]
png = false
snapshot_interval = "0.25 s"

[checkpoint]
wall_interval = 0

[convert]
spacing_z = 0.25
"""

RELEASE = ('{"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "EPSG:32632"}}, "features": '
           '[{"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": '
           '[[[6, 11], [14, 11], [14, 19], [6, 19], [6, 11]]]}}]}')


def _kernels_the_tiny_case_skips():
    """Call the kernels the tiny chain may not reach, with the argument types the commands use: the column
    splits (its columns may never grow long) and the compiled lattice and column state (sets of fewer
    than ``kernels.columns.COMPILED_MIN`` columns take the numpy paths)."""
    import numpy as np
    from .kernels import columns, mpm
    from .kernels.columns_compiled import _column_state, _lattice_columns
    n = 4
    pos = np.full((n, 2), 2.5)
    fp = np.full((n, 4), 0.1, np.float32)
    ids = np.arange(n, dtype=np.int64)
    idx = np.arange(n, dtype=np.int64)
    valid = np.ones((4, 4), bool)
    geo = dict(x0=0.0, y0=0.0, dx=1.0, dy=1.0)
    k = mpm.split_plan(idx, pos, fp, ids, valid, nx=5, ny=5, edge=1, max_levels=2, **geo)
    both = np.concatenate([np.arange(n), idx[:k]])
    mpm.split_apply(idx[:k], n, pos[both], fp[both], ids[both], np.ones(n + k), np.ones(n + k), np.ones(n + k),
                    np.zeros(n + k, np.uint8), np.zeros(n + k, np.int64), np.zeros(1, np.int64), axis=0,
                    own_lo=-(2 ** 62), own_hi=2 ** 62, **geo)
    mask = np.ones((2, 2), np.uint8)
    out = (np.empty((n, 2)), np.empty(n), np.empty(n))
    _lattice_columns(mask, 0.0, 2.0, 1.0, np.zeros((3, 3)), 0.0, 0.0, 1.0, 1.0, True, *out)
    _column_state(out[2], out[1], 1000.0, 1.0, columns.GRAVITY, np.empty(n), np.empty(n), np.empty((n, 3)),
                  np.empty(n, np.int64), 0, np.empty(n, np.int32), 0)


def main(argv=None) -> int:
    import os
    os.environ["DAMPM_AOT"] = "0"         # the chain below runs numba's JIT: it records the signatures to build
    from .chain import Chain
    from .config.chain import ChainCase
    from .io.atomic import write_text
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        case_file = Path(tmp) / "case.toml"
        write_text(case_file, CASE)
        write_text(Path(tmp) / "release.geojson", RELEASE)
        for k, (shape, thickness) in enumerate((("quadratic", "grid"), ("linear", "grid"),
                                                ("quadratic", "particles"), ("linear", "particles"))):
            case = ChainCase.load(case_file, [f'solver.shape="{shape}"', f'solver.thickness="{thickness}"'])
            Chain(case, Path(tmp) / f"out{k}", stages=None if k == 0 else ["run"]).run()
        _kernels_the_tiny_case_skips()
    print(f"dampm-kratos: numba kernels compiled and cached in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    if "--no-aot" in (argv or []):
        return 0
    from .kernels import aot
    t1 = time.perf_counter()
    try:
        spec = aot.build()
    except RuntimeError as exc:
        print(f"dampm-kratos: the runout's kernels were not built ahead of time ({exc}); numba's cache serves "
              "them (each run then spends ~0.4 s more starting)", file=sys.stderr)
        return 0
    print(f"dampm-kratos: the runout's kernels built ahead of time in {time.perf_counter() - t1:.1f} s "
          f"({spec.parent})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
