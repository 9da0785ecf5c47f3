"""Compile every numba kernel into numba's on-disk cache: ``python -m dampm_kratos.warmup``.

The kernels are compiled with ``cache=True``: the first process that calls one compiles it (seconds) and
stores the machine code beside the source (or in ``NUMBA_CACHE_DIR``); every later process loads it.
``scripts/bootstrap.sh`` runs this once after installing, so that a user's first ``dampm`` command does
not pay the compilation. It runs the chain of a tiny generated case — particles, a few steps of the
runout with each shape-function order and each thickness mode, the conversion — in a temporary folder,
which calls each kernel with the argument types the commands use. Prints the wall time it took.

Then it builds the runout's kernels ahead of time (:func:`build_ahead_of_time`, :mod:`.kernels.aot`): one
extension module with every signature the chain called them with, so that ``dampm run`` starts without
importing numba (~0.4 s less per process). ``--no-aot`` skips that build; where it cannot be made (no C
compiler) the warm-up says so and the numba cache serves.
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
    k = mpm.split_plan(idx, pos, fp, ids, valid, nx=5, ny=5, edge=1, max_levels=2, reach=0.5, **geo)
    both = np.concatenate([np.arange(n), idx[:k]])
    mpm.split_apply(idx[:k], n, pos[both], fp[both], ids[both], np.ones(n + k), np.ones(n + k), np.ones(n + k),
                    np.zeros(n + k, np.uint8), np.zeros(n + k, np.int64), np.zeros(1, np.int64), axis=0,
                    own_lo=-(2 ** 62), own_hi=2 ** 62, **geo)
    mask = np.ones((2, 2), np.uint8)
    out = (np.empty((n, 2)), np.empty(n), np.empty(n))
    _lattice_columns(mask, 0.0, 2.0, 1.0, np.zeros((3, 3)), 0.0, 0.0, 1.0, 1.0, True, *out)
    _column_state(out[2], out[1], 1000.0, 1.0, columns.GRAVITY, np.empty(n), np.empty(n), np.empty((n, 3)),
                  np.empty(n, np.int64), 0, np.empty(n, np.int32), 0)
    # the raster filters (a DTM's nodata fill, a release's extension, the curvature's smoothing), compiled
    # in this process (numba is loaded): the tiny case's DTM has no nodata
    from .kernels import filters
    some = np.zeros((6, 5), bool)
    some[2, 3] = True
    filters.nearest_valid_index(some, (1.0, 2.0))
    filters.gaussian_smooth(np.ones((6, 5)), (1.0, 1.5))


def _writable_folder():
    import os
    from .kernels import aot
    for cand in aot.folders():
        try:
            cand.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(cand, os.W_OK):
            return cand
    raise RuntimeError("no writable folder for the ahead-of-time kernels: " + ", ".join(map(str, aot.folders())))


def build_ahead_of_time(folder: Path | None = None, *, verbose: bool = False) -> Path:
    """Compile every kernel of :data:`.kernels.aot.KERNELS`, with each signature it has been called with in
    this process (run the warm-up chain first), into one extension module in ``folder`` (the first writable
    of :func:`.kernels.aot.folders`), with the spec file :mod:`.kernels.aot` reads. Each kernel is compiled
    with its own ``numba.njit`` options (fastmath, error model) and for this machine's CPU and features, as
    numba's JIT compiles it. Returns the spec file's path. Raises RuntimeError where the build cannot be
    made (no C compiler, no Python headers)."""
    import importlib
    import json
    import os

    import llvmlite.binding as ll
    from numba.core import codegen, compiler as nb_compiler
    from numba.pycc import CC
    from numba.pycc import compiler as pycc_compiler

    from .io.atomic import write_text
    from .kernels import aot
    folder = Path(folder) if folder is not None else _writable_folder()
    folder.mkdir(parents=True, exist_ok=True)
    tag = aot.stamp()
    ext_name = f"{aot.EXTENSION}_{tag[:12]}"
    cc = CC(ext_name)
    cc.verbose = verbose
    cc.target_cpu = "host"
    table = {}
    by_func = {}
    for modname, names in aot.KERNELS.items():
        mod = importlib.import_module(f"{aot.__package__}.{modname}")
        table[modname] = {}
        for name in names:
            disp = getattr(mod, name)
            sigs = []
            for sig in disp.signatures:
                spec = [aot.argument_spec(t) for t in sig]
                if any(s is None for s in spec):
                    continue
                res = disp.overloads[sig].signature.return_type
                cc.export(f"{name}__{len(sigs)}", res(*sig))(disp.py_func)
                sigs.append(spec)
            if sigs:
                table[modname][name] = {"n_args": len(sigs[0]), "signatures": sigs}
                by_func[disp.py_func] = disp
    if not by_func:
        raise RuntimeError("no kernel has been called in this process: run the warm-up chain before building")

    # each entry compiled with its own njit options (fastmath, error model), as the JIT compiles it
    orig_compile_extra = pycc_compiler.compile_extra

    def compile_extra(typingctx, targetctx, func, args, return_type, flags, locals, library=None, **kw):
        disp = by_func.get(func)
        if disp is not None:
            own = nb_compiler.Flags()
            disp._compiler.targetdescr.options.parse_as_flags(own, disp.targetoptions)
            for attr in ("no_compile", "no_cpython_wrapper", "no_cfunc_wrapper", "nrt"):
                setattr(own, attr, getattr(flags, attr))
            flags = own
        return orig_compile_extra(typingctx, targetctx, func, args, return_type, flags, locals, library=library, **kw)

    # the host's CPU features, as the JIT targets them (pycc's default takes the CPU model's defaults)
    orig_features = codegen.AOTCPUCodegen._customize_tm_features
    host_features = ll.get_host_cpu_features().flatten()
    pycc_compiler.compile_extra = compile_extra
    codegen.AOTCPUCodegen._customize_tm_features = lambda self: host_features
    try:
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            cc.output_dir = tmp
            try:
                cc.compile()
            except Exception as exc:           # the C compiler's or the linker's errors, whatever their type
                raise RuntimeError(f"the ahead-of-time build failed: {exc}") from exc
            built = [p for p in Path(tmp).iterdir() if p.name.startswith(ext_name) and p.suffix in (".so", ".pyd")]
            if not built:
                raise RuntimeError("the ahead-of-time build wrote no extension module")
            target = folder / built[0].name
            os.replace(built[0], target)          # atomic: a running process keeps its mapped copy
    finally:
        pycc_compiler.compile_extra = orig_compile_extra
        codegen.AOTCPUCodegen._customize_tm_features = orig_features
    spec_path = folder / aot.SPEC
    old = None
    if spec_path.exists():
        try:
            old = json.loads(spec_path.read_text()).get("extension")
        except (OSError, ValueError):
            old = None
    write_text(spec_path, json.dumps({"stamp": tag, "module": ext_name, "extension": target.name,
                                      "kernels": table}, indent=1))
    if old and old != target.name:
        try:
            (folder / old).unlink()
        except OSError:
            pass
    return spec_path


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
    t1 = time.perf_counter()
    try:
        spec = build_ahead_of_time()
    except Exception as exc:             # optional: whatever stops the build (no compiler, no numba.pycc), say it
        exc = f"{type(exc).__name__}: {exc}"
        print(f"dampm-kratos: the runout's kernels were not built ahead of time ({exc}); numba's cache serves "
              "them (each run then spends ~0.4 s more starting)", file=sys.stderr)
        return 0
    print(f"dampm-kratos: the runout's kernels built ahead of time in {time.perf_counter() - t1:.1f} s "
          f"({spec.parent})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
