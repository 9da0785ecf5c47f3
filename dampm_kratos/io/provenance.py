"""Where files come from: content hashes of inputs, and the guard that keeps outputs off other files.

Inputs
    :func:`input_files` lists the files a case reads (terrain, release with a Shapefile's side files,
    a start file, the case file itself); :func:`digest_inputs` gives each one's SHA-256 and size. Run
    folders and checkpoints record them, and a restart compares them: a DTM changed at the same path is
    found by its contents, not only by its name.

Outputs
    Every toolkit write goes through :func:`dampm_kratos.io.atomic.atomic_path`, which asks the active
    :class:`OutputGuard` (set by the ``dampm`` commands, :func:`guarded`) before it writes. The guard
    refuses, naming the file,

    - to replace an **input of the same command** (``-o zone.h5 --format json`` beside ``zone.json``,
      ``dampm convert CKPT.h5 -o CKPT.h5``);
    - to replace a file that **this toolkit did not write** (:func:`toolkit_file`: every format carries
      a marker: HDF5 and JSON ``format = "dampm-kratos"``, GeoTIFF and PNG a ``Software`` tag, VTU a
      ``dampm_kratos`` field, PVD a comment, CSV its header);
    - to replace a file that belongs to a **run folder** other than the one the command writes (listed
      in that folder's ``run_manifest.json``).

    Without an active guard (library use) :func:`check_output` does nothing.
"""
from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
import os
from pathlib import Path

from ..errors import InputError

FORMAT = "dampm-kratos"
#: the run-folder manifest's file name (``dampm_kratos.dampm.runfolder``)
RUN_MANIFEST = "run_manifest.json"
#: header of the run's time series (``timeseries.csv``)
TIMESERIES_HEADER = "time,dt,step,mass,outflow,kinetic_energy,max_speed,centroid_x,centroid_y"
SHAPEFILE_SIDES = (".shp", ".shx", ".dbf", ".prj", ".cpg")


def software() -> str:
    from .. import __version__
    return f"{FORMAT} {__version__}"


# --- inputs ------------------------------------------------------------------------------------------
def file_digest(path, block: int = 1 << 20) -> str:
    """SHA-256 (hex) of a file's contents."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            b = fh.read(block)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def input_files(case) -> dict:
    """The files a case reads, ``{role: [paths]}`` (a Shapefile with its side files)."""
    out = {}

    def add(role, p):
        if p is None:
            return
        p = Path(p)
        if p.suffix.lower() == ".shp":
            out[role] = [q for q in (p.with_suffix(s) for s in SHAPEFILE_SIDES) if q.exists()] or [p]
        else:
            out[role] = [p]
    if getattr(case, "source", None) is not None:
        add("case", case.source)
    t = getattr(case, "terrain", None)
    if t is not None:
        add("terrain.path", t.path)
    r = getattr(case, "release", None)
    if r is not None:
        add("release.path", r.path)
    s = getattr(case, "solver", None)
    if s is not None:
        add("solver.start", s.start)
    return out


def digest_inputs(case) -> dict:
    """``{role: [{"path", "sha256", "bytes"}]}`` of :func:`input_files` (missing files left out)."""
    out = {}
    for role, paths in input_files(case).items():
        items = []
        for p in paths:
            if p.is_file():
                try:
                    items.append({"path": str(p.resolve()), "sha256": file_digest(p), "bytes": p.stat().st_size})
                except OSError as exc:
                    raise InputError(f"cannot read the file ({exc.strerror})", file=p, field=role,
                                     fix="check its permissions") from None
        if items:
            out[role] = items
    return out


def compare_inputs(recorded: dict, current: dict, *, ignore=("case",)) -> list[str]:
    """Differences between two :func:`digest_inputs` results, one line each (the case file itself is
    compared by its resolved configuration, not its bytes)."""
    diffs = []
    for role in sorted(set(recorded) | set(current)):
        if role in ignore:
            continue
        a = {Path(i["path"]).suffix.lower(): i for i in recorded.get(role, [])}
        b = {Path(i["path"]).suffix.lower(): i for i in current.get(role, [])}
        for suf in sorted(set(a) | set(b)):
            x, y = a.get(suf), b.get(suf)
            if x is None or y is None:
                diffs.append(f"{role}: {(x or y)['path']} {'is new' if x is None else 'is gone'}")
            elif x["sha256"] != y["sha256"]:
                diffs.append(f"{role}: the contents of {y['path']} changed (sha256 {x['sha256'][:12]}... when "
                             f"the checkpoint was written, {y['sha256'][:12]}... now)")
    return diffs


# --- is this a file the toolkit wrote? -------------------------------------------------------------------
def _png_software(path) -> str | None:
    import struct
    with open(path, "rb") as fh:
        if fh.read(8) != b"\x89PNG\r\n\x1a\n":
            return None
        while True:
            head = fh.read(8)
            if len(head) < 8:
                return None
            length, kind = struct.unpack(">I4s", head)
            if kind in (b"IDAT", b"IEND"):
                return None
            data = fh.read(length)
            fh.read(4)
            if kind == b"tEXt" and data.startswith(b"Software\x00"):
                return data.split(b"\x00", 1)[1].decode("latin-1")


def _tiff_software(path) -> str | None:
    """The ``Software`` tag (305) of a TIFF's first image directory: ``""`` where the file has none, None where
    the file is not a TIFF this parser reads (then the caller asks GDAL). Classic and BigTIFF, either byte
    order; reading it takes ~0.1 ms where opening the file through rasterio takes ~9 ms."""
    import struct
    with open(path, "rb") as fh:
        head = fh.read(16)
        if head[:2] == b"II":
            e = "<"
        elif head[:2] == b"MM":
            e = ">"
        else:
            return None
        magic = struct.unpack(e + "H", head[2:4])[0]
        if magic == 42:
            ifd, count_fmt, entry, value_size = struct.unpack(e + "I", head[4:8])[0], "H", e + "HHI4s", 4
        elif magic == 43:
            ifd, count_fmt, entry, value_size = struct.unpack(e + "Q", head[8:16])[0], "Q", e + "HHQ8s", 8
        else:
            return None
        fh.seek(ifd)
        raw = fh.read(struct.calcsize(e + count_fmt))
        if len(raw) < struct.calcsize(e + count_fmt):
            return None
        n = struct.unpack(e + count_fmt, raw)[0]
        size = struct.calcsize(entry)
        table = fh.read(n * size)
        if len(table) < n * size:
            return None
        for k in range(n):
            tag, typ, count, value = struct.unpack(entry, table[k * size:(k + 1) * size])
            if tag != 305:
                continue
            if typ != 2:                       # not ASCII: not a tag this toolkit wrote
                return ""
            if count <= value_size:
                data = value[:count]
            else:
                fh.seek(struct.unpack(e + ("I" if value_size == 4 else "Q"), value)[0])
                data = fh.read(count)
            return data.split(b"\x00", 1)[0].decode("latin-1")
        return ""


def toolkit_file(path) -> bool:
    """Whether an existing file carries the marker of a file this toolkit wrote (module docstring)."""
    path = Path(path)
    suf = path.suffix.lower()
    try:
        if suf in (".h5", ".hdf5"):
            import h5py
            with open(path, "rb") as fh:
                if fh.read(8) != b"\x89HDF\r\n\x1a\n":
                    return False
            with h5py.File(path, "r") as h5:
                return h5.attrs.get("format") in (FORMAT, FORMAT.encode())
        if suf == ".json":
            doc = json.loads(path.read_text())
            return isinstance(doc, dict) and doc.get("format") == FORMAT
        if suf == ".png":
            return (_png_software(path) or "").startswith(FORMAT)
        if suf in (".tif", ".tiff"):
            sw = _tiff_software(path)
            if sw is None:                     # not a TIFF the parser reads: GDAL decides
                import rasterio
                with rasterio.open(path) as src:
                    sw = src.tags().get("TIFFTAG_SOFTWARE", "")
            return sw.startswith(FORMAT)
        if suf in (".vtu", ".pvd"):
            with open(path, "rb") as fh:
                head = fh.read(1 << 16)
            return b'Name="dampm_kratos"' in head or b"<!-- written by dampm-kratos" in head
        if suf == ".csv":
            with open(path) as fh:
                line = fh.readline().strip()
            return line == TIMESERIES_HEADER or line in _particle_csv_headers()
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    except Exception:  # a reader library's own error on a foreign file: not ours
        return False
    return False


def legacy_run_file(path) -> bool:
    """A file at a run-output name written by an older dampm-kratos (before the markers)."""
    path = Path(path)
    if toolkit_file(path):
        return True
    suf = path.suffix.lower()
    try:
        if suf == ".png":
            return (_png_software(path) or "").startswith("Matplotlib")
        if suf == ".vtu" or suf == ".pvd":
            with open(path, "rb") as fh:
                head = fh.read(4096)
            return b"created by meshio" in head or b'<VTKFile type="Collection"' in head
        if suf == ".tif":
            import rasterio
            with rasterio.open(path) as src:
                d = (src.descriptions[0] or "")
            return d.startswith(("peak ", "first arrival", "terrain elevation"))
        if suf == ".json":
            doc = json.loads(path.read_text())
            return isinstance(doc, dict) and {"status", "case_hash", "final_checkpoint"} <= set(doc)
    except Exception:
        return False
    return False


def _particle_csv_headers() -> set:
    from ..particles.schema import SCHEMAS
    out = set()
    for schema in SCHEMAS.values():
        for legacy in (False, True):                  # today's names and those before a rename
            old = {new: o for o, new in schema.renamed} if legacy else {}
            cols = []
            for f in schema:
                name = old.get(f.name, f.name)
                names = [f"{name}_{c}" for c in f.components] if f.components else [name]
                cols += [f"{n} [{f.unit}]" if f.unit else n for n in names]
            out.add(",".join(cols))
    return out


def manifest_owner(path) -> Path | None:
    """The run folder whose manifest lists ``path`` (looked up in its folder and the two above it)."""
    path = Path(os.path.abspath(path))
    for folder in list(path.parents)[:3]:
        m = folder / RUN_MANIFEST
        if m.is_file():
            try:
                doc = json.loads(m.read_text())
            except (OSError, ValueError):
                continue
            rel = path.relative_to(folder).as_posix()
            if rel in (doc.get("files") or []) or rel in (doc.get("checkpoints") or []):
                return folder
    return None


# --- the guard -------------------------------------------------------------------------------------------
class OutputGuard:
    """What the current command may write (see the module docstring).

    Parameters
    ----------
    inputs : iterable of path
        The command's input files: never replaced.
    owns : callable(Path) -> bool, optional
        Files the command may replace whatever their contents (a run folder's own files).
    folder : path, optional
        The run folder the command writes (its files are not "another run's").
    """

    def __init__(self, inputs=(), *, owns=None, folder=None):
        self.inputs = [Path(os.path.abspath(p)) for p in inputs if p is not None]
        self.owns = owns or (lambda p: False)
        self.folder = Path(os.path.abspath(folder)) if folder is not None else None

    def check(self, path):
        path = Path(os.path.abspath(path))
        for inp in self.inputs:
            same = path == inp
            if not same and path.exists() and inp.exists():
                with contextlib.suppress(OSError):
                    same = os.path.samefile(path, inp)
            if same:
                raise InputError("this output would replace an input of the same command", file=path,
                                 field="output", fix="write the output under another name (-o / --out)")
        if not path.exists():
            return
        if self.owns(path):
            return
        owner = manifest_owner(path)
        if owner is not None and owner != self.folder:
            raise InputError(f"this file belongs to the run in {owner} (listed in its {RUN_MANIFEST})", file=path,
                             field="output", fix="write the output somewhere else")
        if not toolkit_file(path):
            raise InputError("a file of this name exists and was not written by dampm-kratos: it is not replaced",
                             file=path, field="output",
                             fix="move or rename that file, or choose another output name")


_GUARD: contextvars.ContextVar = contextvars.ContextVar("dampm_output_guard", default=None)


@contextlib.contextmanager
def guarded(guard: OutputGuard):
    """Make ``guard`` the active output guard inside the ``with`` block."""
    token = _GUARD.set(guard)
    try:
        yield guard
    finally:
        _GUARD.reset(token)


def active_guard() -> OutputGuard | None:
    return _GUARD.get()


def check_output(path):
    """Ask the active guard whether ``path`` may be written (no guard: anything may)."""
    g = _GUARD.get()
    if g is not None:
        g.check(path)
