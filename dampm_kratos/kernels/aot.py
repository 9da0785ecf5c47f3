"""The runout's compiled kernels built ahead of time into one extension module (numba.pycc).

Why: a ``dampm run`` that loads its kernels from numba's cache first imports numba (0.25-0.3 s on this
machine) and sets up its typing and lowering registries on the first call (0.1-0.2 s): about 0.4 s of a
small run's 1.5-3 s as a whole process (benchmarks/RESULTS.md, "Whole processes"). The same kernels
compiled ahead of time into an extension module load in milliseconds and need no numba at run time.

What: the kernels named in :data:`KERNELS` (the solver's step, the bilinear interpolation and the column
state of Algorithm 1), each exported once per argument signature that the warm-up chain
(:mod:`dampm_kratos.warmup`) called it with, with the same compiler flags as its ``numba.njit``
(fastmath included) and for this machine's CPU and its features: the machine code is the JIT's, the
results are the same bit for bit (tests/test_aot.py).

How it is chosen: :func:`module` gives the namespace a dispatcher module uses (``mpm._c``). When a built
module is present and its stamp (:func:`stamp`: the kernels' sources, numba, numpy, Python and the CPU)
is this process's, the namespace holds guarded entry points: each checks that its arguments have the
types of one exported signature (dtype, dimensions, C order, writeable; Python scalars) and calls it,
and otherwise falls back to the numba dispatcher (importing numba then). A missing, stale or foreign
build, or ``DAMPM_AOT=0``, gives the numba module itself, as before. Nothing else changes.

Built by ``python -m dampm_kratos.warmup`` (``scripts/bootstrap.sh`` runs it after installing), into
``dampm_kratos/kernels/_aot/`` where the package folder is writable, else ``~/.cache/dampm-kratos/aot``
(or ``$DAMPM_AOT_DIR``); it needs a C compiler and Python's headers, and where they are missing the
warm-up says so and the numba cache serves (the build is an optimisation, never a requirement).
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
}
#: the sources whose text the machine code depends on (the kernels, what they inline, this file)
SOURCES = ("mpm_compiled.py", "basal.py", "layout.py", "jit.py", "interp_compiled.py", "columns_compiled.py",
           "aot.py")
EXTENSION = "_dampm_aot"
SPEC = "_dampm_aot.json"
_HERE = Path(__file__).resolve().parent
_loaded: dict = {}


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
    """A hash of everything the built machine code depends on: the kernels' sources, the versions of numba,
    llvmlite, numpy and Python, and the CPU. A build whose stamp differs is not used."""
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
        self.ahead_of_time = True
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


def module(modname: str):
    """The namespace of the kernels module ``modname`` (a key of :data:`KERNELS`): the ahead-of-time build's
    guarded entry points where a valid build exists, else the numba module itself."""
    if modname not in _loaded:
        found = _find()
        ns = None
        if found is not None and modname in found[1].get("kernels", {}):
            key = str(found[0])
            ext = _loaded.get(key)
            if ext is None:
                try:
                    ext = _loaded[key] = _load_extension(found[0], found[1]["module"])
                except ImportError:
                    ext = None
            if ext is not None:
                ns = _Namespace(modname, ext, found[1]["kernels"][modname])
        _loaded[modname] = ns if ns is not None else importlib.import_module(f"{__package__}.{modname}")
    return _loaded[modname]


def active() -> bool:
    """Whether this process runs ahead-of-time kernels (some module was taken from a valid build)."""
    return any(isinstance(v, _Namespace) for v in _loaded.values())


# --- building ----------------------------------------------------------------------------------------------
def _spec_of(t):
    from numba.core import types
    if isinstance(t, types.Array):
        return ["a", str(t.dtype), t.ndim, t.layout if t.layout == "C" else "A", bool(t.mutable)]
    if isinstance(t, types.Boolean):
        return "b"
    if isinstance(t, types.Integer) and t.signed and t.bitwidth == 64:
        return "i"
    if isinstance(t, types.Float) and t.bitwidth == 64:
        return "f"
    return None


def build(folder: Path | None = None, *, verbose: bool = False) -> Path:
    """Compile every kernel of :data:`KERNELS` with each signature it has been called with in this process
    (run the warm-up chain first) into ``folder`` (the first writable of :func:`folders`). Returns the spec
    file's path. Raises RuntimeError where the build cannot be made (no C compiler, no headers)."""
    import tempfile

    import llvmlite.binding as ll
    from numba.core import codegen, compiler as nb_compiler
    from numba.pycc import CC
    from numba.pycc import compiler as pycc_compiler

    from ..io.atomic import write_text
    if folder is None:
        for cand in folders():
            try:
                cand.mkdir(parents=True, exist_ok=True)
                probe = cand / ".write-probe"
                probe.write_text("")
                probe.unlink()
                folder = cand
                break
            except OSError:
                continue
        if folder is None:
            raise RuntimeError("no writable folder for the ahead-of-time kernels: " + ", ".join(map(str, folders())))
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tag = stamp()
    ext_name = f"{EXTENSION}_{tag[:12]}"
    cc = CC(ext_name)
    cc.verbose = verbose
    cc.target_cpu = "host"
    table = {}
    by_func = {}
    for modname, names in KERNELS.items():
        mod = importlib.import_module(f"{__package__}.{modname}")
        table[modname] = {}
        for name in names:
            disp = getattr(mod, name)
            sigs = []
            for sig in disp.signatures:
                spec = [_spec_of(t) for t in sig]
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

    # the host's CPU features, as the JIT targets them (pycc's default leaves the model's defaults)
    orig_features = codegen.AOTCPUCodegen._customize_tm_features
    host_features = ll.get_host_cpu_features().flatten()
    pycc_compiler.compile_extra = compile_extra
    codegen.AOTCPUCodegen._customize_tm_features = lambda self: host_features
    try:
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            cc.output_dir = tmp
            try:
                cc.compile()
            except Exception as exc:           # distutils / compiler errors
                raise RuntimeError(f"the ahead-of-time build failed: {exc}") from exc
            built = [p for p in Path(tmp).iterdir() if p.name.startswith(ext_name) and p.suffix in (".so", ".pyd")]
            if not built:
                raise RuntimeError("the ahead-of-time build wrote no extension module")
            target = folder / built[0].name
            os.replace(built[0], target)          # atomic: a running process keeps its mapped copy
    finally:
        pycc_compiler.compile_extra = orig_compile_extra
        codegen.AOTCPUCodegen._customize_tm_features = orig_features
    spec_path = folder / SPEC
    old = None
    if spec_path.exists():
        try:
            old = json.loads(spec_path.read_text()).get("extension")
        except (OSError, ValueError):
            old = None
    write_text(spec_path, json.dumps({"stamp": tag, "module": ext_name, "extension": target.name, "kernels": table}, indent=1))
    if old and old != target.name:
        try:
            (folder / old).unlink()
        except OSError:
            pass
    return spec_path
