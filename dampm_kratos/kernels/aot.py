"""The runout's compiled kernels built ahead of time into one extension module (numba.pycc).

Why: a ``dampm run`` that loads its kernels from numba's cache first imports numba (0.25-0.3 s on this
machine) and sets up its typing and lowering registries on the first call (0.1-0.2 s): about 0.4 s of a
small run's 1.5-3 s as a whole process (benchmarks/RESULTS.md, "Whole processes"). The same kernels
compiled ahead of time into an extension module load in milliseconds and need no numba at run time.

What: the kernels named in :data:`KERNELS` (the solver's step, the bilinear interpolation, the column
state of Algorithm 1, the raster filters of a run's start), each exported once per argument signature
that the warm-up chain (:mod:`dampm_kratos.warmup`) called it with, with the same compiler flags as its ``numba.njit``
(fastmath included) and for this machine's CPU and its features: the machine code is the JIT's, the
results are the same bit for bit (tests/test_aot.py).

How it is chosen: :func:`module` gives the namespace a dispatcher module uses (``mpm._c``). When a built
module is present and its stamp (:func:`stamp`: the kernels' sources, numba, numpy, Python and the CPU)
is this process's, the namespace holds guarded entry points: each checks that its arguments have the
types of one exported signature (dtype, dimensions, C order, writeable; Python scalars) and calls it,
and otherwise falls back to the numba dispatcher (importing numba then). A missing, stale or foreign
build, or ``DAMPM_AOT=0``, gives the numba module itself, as before. Nothing else changes.

Built by ``python -m dampm_kratos.warmup`` (:func:`dampm_kratos.warmup.build_ahead_of_time`;
``scripts/bootstrap.sh`` runs it after installing), into ``dampm_kratos/kernels/_aot/`` where the package
folder is writable, else ``~/.cache/dampm-kratos/aot`` (or ``$DAMPM_AOT_DIR``); it needs a C compiler and
Python's headers, and where they are missing the warm-up says so and the numba cache serves (the build is
an optimisation, never a requirement). This module only finds, checks and loads a build.
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

#: the exported kernels, by module of this package (``dampm_kratos.kernels.<module>``)
KERNELS = {
    "mpm_compiled": ("p2g_o1", "p2g_o2", "grid_update", "g2p_o1", "g2p_o2", "update_peaks", "column_stats",
                     "split_plan", "split_apply"),
    "interp_compiled": ("_bilinear_numba",),
    "columns_compiled": ("_lattice_columns", "_column_state"),
    "filters_compiled": ("smooth_axis", "nearest_along_rows", "lower_envelope"),
}
#: the sources whose text the machine code depends on (the kernels, what they inline, this file, and the
#: builder in ../warmup.py, which sets the flags and the CPU features), relative to this folder
SOURCES = ("mpm_compiled.py", "simd.py", "basal.py", "layout.py", "jit.py", "interp_compiled.py", "columns_compiled.py",
           "filters_compiled.py", "aot.py", "../warmup.py")
EXTENSION = "_dampm_aot"
SPEC = "_dampm_aot.json"
_HERE = Path(__file__).resolve().parent
_loaded: dict = {}      # the namespace of each kernels module, by module name
_build: dict = {}       # this process's build, looked for once: {"spec": dict, "ext": module} or {}


def enabled() -> bool:
    """False where ``DAMPM_AOT=0`` (then every kernel comes from numba's JIT and its cache)."""
    return os.environ.get("DAMPM_AOT", "1") != "0"


def folders() -> list[Path]:
    """Where a build is looked for, in order: ``$DAMPM_AOT_DIR``, the package's ``kernels/_aot``, the user cache."""
    out = []
    if os.environ.get("DAMPM_AOT_DIR"):
        out.append(Path(os.environ["DAMPM_AOT_DIR"]))
    out.append(_HERE / "_aot")
    out.append(Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dampm-kratos" / "aot")
    return out


def _cpu() -> str:
    """The CPU's identity as the machine code depends on it: model and feature flags (Linux), else the platform."""
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read(1 << 16)
        keep = [ln for ln in info.splitlines()[:40] if ln.startswith(("vendor_id", "model name", "flags"))]
        return "\n".join(keep) or platform.processor()
    except OSError:
        return platform.machine() + platform.processor()


def stamp() -> str:
    """A hash of everything the built machine code depends on: the kernels' sources and the builder's, the
    versions of numba, llvmlite, numpy and Python, and the CPU. A build whose stamp differs is not used."""
    h = hashlib.sha256()
    for name in SOURCES:
        h.update((_HERE / name).read_bytes())
    for pkg in ("numba", "llvmlite"):
        spec = importlib.util.find_spec(pkg)           # located, not imported
        if spec is None or spec.origin is None:
            h.update(f"no {pkg}".encode())
            continue
        ver = Path(spec.origin).parent / "_version.py"
        h.update(ver.read_bytes() if ver.exists() else spec.origin.encode())
    h.update(np.__version__.encode())
    h.update(sys.version.encode())
    h.update(_cpu().encode())
    return h.hexdigest()[:32]


# --- loading -----------------------------------------------------------------------------------------------
def _find():
    """The valid build (extension path, spec dict) or None."""
    if not enabled():
        return None
    want = None
    for folder in folders():
        spec_file = folder / SPEC
        if not spec_file.exists():
            continue
        try:
            spec = json.loads(spec_file.read_text())
        except (OSError, ValueError):
            continue
        want = want or stamp()
        ext = folder / spec.get("extension", "")
        if spec.get("stamp") == want and ext.is_file() and spec.get("module"):
            return ext, spec
    return None


def _load_extension(path: Path, name: str):
    import importlib.machinery
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    spec = importlib.util.spec_from_file_location(name, str(path), loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


_TYPES = {"f": "(float, np.float64)", "i": "(int, np.int64)", "b": "(bool, np.bool_)"}


def argument_spec(t):
    """The plain description of a numba argument type that the guards check (the build's spec file holds
    one per argument of each exported signature): ``["a", dtype, ndim, "C" | "A", mutable]`` for an aligned
    array, ``"f"`` / ``"i"`` / ``"b"`` for a float64 / int64 / boolean scalar, None for a type the guards
    cannot check (the signature is then not exported). Needs numba (the builder calls it)."""
    from numba.core import types
    if isinstance(t, types.Array):
        if not t.aligned:
            return None
        return ["a", str(t.dtype), t.ndim, t.layout if t.layout == "C" else "A", bool(t.mutable)]
    if isinstance(t, types.Boolean):
        return "b"
    if isinstance(t, types.Integer) and t.signed and t.bitwidth == 64:
        return "i"
    if isinstance(t, types.Float) and t.bitwidth == 64:
        return "f"
    return None


def _guard_source(name, n_args, sigs):
    """Python source of the guarded entry point ``name``: the first signature whose argument types match is
    called, else the numba dispatcher."""
    args = ", ".join(f"a{k}" for k in range(n_args))
    lines = [f"def {name}({args}):"]
    for s, sig in enumerate(sigs):
        conds = []
        for k, t in enumerate(sig):
            if t[0] == "a":
                _, dtype, ndim, layout, mutable = t
                c = (f"type(a{k}) is nd and (a{k}.dtype is D_{dtype} or a{k}.dtype == D_{dtype}) and a{k}.ndim == {ndim} "
                     f"and (f{k} := a{k}.flags).aligned")
                if layout == "C":
                    c += f" and f{k}.c_contiguous"
                if mutable:
                    c += f" and f{k}.writeable"
                conds.append(c)
            else:
                conds.append(f"type(a{k}) in {_TYPES[t]}")
        lines.append(f"    if {' and '.join(conds)}:")
        lines.append(f"        return E{s}({args})")
    lines.append(f"    return jit()({args})")
    return "\n".join(lines) + "\n"


class _Namespace:
    """A kernels module as its dispatcher sees it: the guarded ahead-of-time entry points, and every other
    name (and a kernel whose arguments match no exported signature) from the numba module, imported then."""

    def __init__(self, modname, ext, table):
        self._modname = modname
        for name, entry in table.items():
            env = {"np": np, "nd": np.ndarray, "jit": (lambda n=name: getattr(self._jit(), n))}
            for s, sig in enumerate(entry["signatures"]):
                env[f"E{s}"] = getattr(ext, f"{name}__{s}")
                for t in sig:
                    if t[0] == "a":
                        env[f"D_{t[1]}"] = np.dtype(t[1])
            exec(_guard_source(name, entry["n_args"], entry["signatures"]), env)
            setattr(self, name, env[name])

    def _jit(self):
        return importlib.import_module(f"{__package__}.{self._modname}")

    def __getattr__(self, name):
        return getattr(self._jit(), name)


def _extension():
    """This process's valid build, loaded: ``(spec, extension module)``, or ``(None, None)``."""
    if not _build:
        found = _find()
        if found is not None:
            try:
                _build.update(spec=found[1], ext=_load_extension(found[0], found[1]["module"]))
            except ImportError:
                pass
        _build.setdefault("spec", None)
        _build.setdefault("ext", None)
    return _build["spec"], _build["ext"]


def module(modname: str):
    """The namespace of the kernels module ``modname`` (a key of :data:`KERNELS`): the ahead-of-time build's
    guarded entry points where a valid build exists, else the numba module itself."""
    if modname not in _loaded:
        spec, ext = _extension()
        if ext is not None and modname in spec.get("kernels", {}):
            _loaded[modname] = _Namespace(modname, ext, spec["kernels"][modname])
        else:
            _loaded[modname] = importlib.import_module(f"{__package__}.{modname}")
    return _loaded[modname]


def active() -> bool:
    """Whether this process runs ahead-of-time kernels (some module was taken from a valid build)."""
    return any(isinstance(v, _Namespace) for v in _loaded.values())
