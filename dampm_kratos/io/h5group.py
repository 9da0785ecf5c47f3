"""The HDF5 particle group: the one writer and the one reader of ``/particles`` in every file.

Particle files (``dampm particles``), solver checkpoints and the distributed 3D converter all store a
particle set the same way, through this module, so that layout and checksums cannot drift apart:

- one dataset per schema field, shape ``(n,)`` or ``(n, k)``, attributes ``unit``, ``components``, ``doc``;
- **chunked** along the rows, ``chunk_rows(n)`` rows per chunk (at most :data:`CHUNK_ROWS`), the same
  for a given ``n`` whoever writes the file;
- a **Fletcher-32 checksum** on every chunk (HDF5's own filter: h5py, h5dump and every HDF5 reader
  check it and refuse a damaged chunk);
- a field whose elements are all equal (zero velocity, one material) is stored as its dataset's **fill
  value**, with no chunk written; readers get the full array;
- files are created with HDF5 1.10 object headers (:data:`LIBVER`), whose **metadata checksums** cover
  every attribute and dataset header (a flipped byte in a root attribute is refused when read).

The distributed writer (:func:`allocate_group`, :class:`ChunkWriter`) preallocates every chunk when
rank 0 creates the file and broadcasts the chunks' file offsets; each rank then writes whole chunks,
data and Fletcher-32 checksum (:func:`fletcher32`, HDF5's algorithm in numpy), straight into the file
at those offsets. Chunks that straddle two ranks' rows are completed by the rank that holds the
chunk's first row (:func:`complete_pieces`). The bytes of the file's chunks do not depend on the
number of ranks, nor on whether :func:`write_group` or the distributed writer wrote them.
"""
from __future__ import annotations

import contextlib
import os

import numpy as np

from ..errors import InputError
from ..particles.particleset import ParticleSet
from ..particles.schema import SCHEMAS

#: rows per chunk of a particle dataset (a chunk of 2D positions: 1 MiB)
CHUNK_ROWS = 1 << 16
#: HDF5 format versions of the files written (1.10 headers: checksummed metadata)
LIBVER = ("v110", "latest")
_MOD = 65535


def chunk_rows(n: int) -> int:
    """Rows per chunk of a dataset of ``n`` rows (at least 1)."""
    return int(max(1, min(int(n), CHUNK_ROWS)))


def create_file(path, mode: str = "w"):
    """Open a new HDF5 file with the toolkit's format versions (:data:`LIBVER`)."""
    import h5py
    return h5py.File(path, mode, libver=LIBVER)


@contextlib.contextmanager
def file_image(path, *, fsync: bool = False):
    """Build an HDF5 file in memory (:data:`LIBVER`), then write it to ``path`` with plain writes, flushed.

    HDF5 itself never writes to the disk: a full disk or another I/O error is a plain ``OSError`` of
    the final write, and no HDF5 file is left half-closed in the library (whose later clean-up, at the
    latest at exit, would fail again and again and end in a segmentation fault). Costs the size of the
    file in memory while it is written. ``fsync``: flush it to the disk before returning (checkpoints:
    they must survive a node crash; a derived file that can be made again is left to the page cache).
    """
    import io
    import h5py
    bio = io.BytesIO()
    h5 = h5py.File(bio, "w", libver=LIBVER)
    try:
        yield h5
    finally:
        h5.close()
    buf = bio.getbuffer()
    with open(path, "wb") as fh:
        step = 1 << 26
        for k in range(0, len(buf), step):
            fh.write(buf[k:k + step])
        fh.flush()
        if fsync:
            os.fsync(fh.fileno())
    del buf


def fletcher32(data) -> int:
    """HDF5's Fletcher-32 checksum of a byte buffer (``H5_checksum_fletcher32``), computed in numpy.

    Parameters
    ----------
    data : bytes-like
        The chunk's bytes as stored (native little-endian rows, padded to the full chunk).

    Returns
    -------
    int
        The 32-bit checksum HDF5 appends (little-endian) to the chunk.
    """
    a = np.frombuffer(memoryview(data).cast("B"), np.uint8)
    n = len(a) // 2
    w = (a[0:2 * n:2].astype(np.int64) << 8) | a[1:2 * n:2].astype(np.int64)
    tail = int(a[-1]) << 8 if len(a) % 2 else 0
    # sum1 = Σ w_i (+ tail), sum2 = Σ of the running sums; HDF5 folds them into 16 bits with end-around
    # carries, which keeps them congruent modulo 65535 and never turns a non-zero sum into 0
    s1 = int((w % _MOD).sum()) + tail
    weights = (np.arange(n, 0, -1, dtype=np.int64) + (1 if tail else 0)) % _MOD
    s2 = int(((w % _MOD) * weights % _MOD).sum()) + tail
    nonzero = bool(n and w.any()) or bool(tail)

    def fold(s):
        return ((s - 1) % _MOD) + 1 if nonzero else 0
    return (fold(s2) << 16) | fold(s1)


def _uniform(a) -> bool:
    if len(a) < 2:
        return False
    first = a.flat[0]
    if a.dtype.kind == "f" and not np.isfinite(first):
        return False
    head = a[:1024]     # most fields differ within their first rows: no pass over the whole array
    return bool(np.all(head == first)) and bool(np.all(a == first))


def _dcpl(shape, dtype, *, fill=None, early=False):
    """Dataset creation properties of a particle dataset: chunks, Fletcher-32, fill value."""
    import h5py
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_chunk((chunk_rows(shape[0]),) + tuple(shape[1:]))
    dcpl.set_fletcher32()
    dt = np.dtype(dtype)
    dcpl.set_fill_value(np.array(0 if fill is None else fill, dtype=dt))
    if early:
        dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
        dcpl.set_fill_time(h5py.h5d.FILL_TIME_NEVER)   # every chunk is written by the ranks
    return dcpl


def _create(g, name, shape, dtype, **kw):
    import h5py
    space = h5py.h5s.create_simple(tuple(shape))
    dsid = h5py.h5d.create(g.id, name.encode(), h5py.h5t.py_create(np.dtype(dtype)), space, dcpl=_dcpl(shape, dtype, **kw))
    return h5py.Dataset(dsid)


def _field_attrs(d, f):
    d.attrs["unit"] = f.unit
    d.attrs["components"] = ",".join(f.components)
    d.attrs["doc"] = f.doc


def write_group(h5, parts: ParticleSet, group: str = "particles", *, uniform=None):
    """Write a particle set into an open file (or group) as ``/<group>/<field>`` (module docstring).

    ``uniform``: the names of the fields known to hold one value (found by the caller already), or None
    to test each field here."""
    g = h5.require_group(group)
    n = len(parts)
    for f in parts.schema:
        a = np.ascontiguousarray(parts[f.name], dtype=f.dtype)
        if (_uniform(a) if uniform is None else f.name in uniform):
            d = _create(g, f.name, a.shape, f.dtype, fill=a.flat[0])   # no chunk written
        else:
            d = _create(g, f.name, a.shape, f.dtype)
            if n:
                d[...] = a
        _field_attrs(d, f)
    return g


def read_group(g, kind: str, fields=None, path=None) -> ParticleSet:
    """Read ``/<group>`` of a file into a :class:`ParticleSet`, checksums verified.

    A missing dataset or one whose checksum fails is an :class:`InputError` naming the file and the
    dataset.
    """
    schema = SCHEMAS[kind]
    names = fields or schema.names
    arrays = {}
    old_names = {new: old for old, new in schema.renamed}
    for name in names:
        stored = name if name in g or name not in old_names else old_names[name]   # written before the rename
        if stored not in g and schema[name].optional:
            continue                    # a file from before the field: zeros (ParticleSet fills them)
        if stored not in g:
            raise InputError(f"dataset '{g.name}/{name}' is missing", file=path, field=name,
                             fix="the file is incomplete or from another tool; regenerate it")
        try:
            arrays[name] = g[stored][()]
        except OSError as exc:
            raise InputError(f"dataset '{g.name}/{name}' is corrupted ({exc})", file=path, field=name,
                             fix="the file was damaged after it was written: use an older copy or regenerate it") from None
    return ParticleSet(schema, arrays)


# --- the distributed writer --------------------------------------------------------------------------
class _SparseFile:
    """A new file for h5py's file-object driver that leaves all-zero writes beyond its end as holes:
    HDF5 writes the fill of every chunk when it allocates them (filtered datasets, early allocation); the
    ranks write those chunks anyway, so their zeros are not written twice. Reads of a hole give zeros,
    as the write would have left."""

    MIN = 1 << 12

    def __init__(self, path):
        self.fh = open(path, "w+b")
        self.end = 0            # bytes written or skipped so far: beyond them the file is a hole

    def write(self, b):
        mv = memoryview(b).cast("B")
        pos = self.fh.tell()
        if pos >= self.end and len(mv) >= self.MIN and not np.frombuffer(mv, np.uint8).any():
            self.fh.seek(len(mv), 1)           # a fresh region of zeros: left as a hole (reads as zeros)
        else:
            self.fh.write(mv)
        self.end = max(self.end, pos + len(mv))
        return len(mv)

    def read(self, n=-1):
        return self.fh.read(n)

    def readinto(self, b):
        return self.fh.readinto(b)

    def seek(self, pos, whence=0):
        return self.fh.seek(pos, whence)

    def tell(self):
        return self.fh.tell()

    def truncate(self, size=None):
        size = self.fh.tell() if size is None else size
        self.end = min(self.end, size) if size < self.end else self.end
        return self.fh.truncate(size)

    def flush(self):
        return self.fh.flush()

    def close(self):
        self.fh.close()


@contextlib.contextmanager
def create_sparse(path):
    """A new HDF5 file (:data:`LIBVER`) for :func:`allocate_group`: the chunks it allocates are holes
    until the ranks write them (:class:`_SparseFile`)."""
    import h5py
    f = _SparseFile(path)
    try:
        with h5py.File(f, "w", libver=LIBVER) as h5:
            yield h5
        f.flush()
    finally:
        f.close()


def allocate_group(h5, schema, total: int, *, uniform: dict | None = None, group: str = "particles") -> dict:
    """Create ``/<group>`` for ``total`` rows of ``schema`` with every chunk allocated (rank 0).

    Fields named in ``uniform`` (name → value) are stored as fill values and get no chunks.

    Returns
    -------
    dict
        The layout the ranks write by: ``{"rows": chunk rows, "total": total, "fields":
        {name: (chunk file offsets (list of int), dtype str, row shape)}}`` (picklable, broadcast it).
    """
    uniform = uniform or {}
    g = h5.require_group(group)
    fields = {}
    for f in schema:
        shape = (total,) + f.shape
        if f.name in uniform:
            d = _create(g, f.name, shape, f.dtype, fill=uniform[f.name])
        else:
            d = _create(g, f.name, shape, f.dtype, early=bool(total))
            nchunks = d.id.get_num_chunks() if total else 0
            offs = [int(d.id.get_chunk_info(c).byte_offset) for c in range(nchunks)]
            fields[f.name] = (offs, np.dtype(f.dtype).str, tuple(f.shape))
        _field_attrs(d, f)
    return {"rows": chunk_rows(total), "total": int(total), "fields": fields}


def fletcher32_fast(body) -> int:
    """:func:`fletcher32` by the compiled kernel (``kernels/checksum.py``), about 1 GB/s."""
    from ..kernels.checksum import MAX_BYTES, fletcher32_bytes
    a = np.frombuffer(memoryview(body).cast("B"), np.uint8)
    return int(fletcher32_bytes(a)) if len(a) <= MAX_BYTES else fletcher32(a)


def _write_chunk(fd, layout, c: int, arrays: dict):
    """Write chunk ``c`` of every allocated field (its rows, padded with zeros to a full chunk), data and
    checksum."""
    rows = layout["rows"]
    for name, (offs, dtype, shape) in layout["fields"].items():
        a = np.ascontiguousarray(arrays[name], dtype=np.dtype(dtype))
        if len(a) != rows:                       # the last chunk of the dataset: HDF5 pads it with zeros
            buf = np.zeros((rows,) + tuple(shape), dtype=np.dtype(dtype))
            buf[:len(a)] = a
            a = buf
        body = memoryview(a).cast("B")
        ck = fletcher32_fast(body).to_bytes(4, "little")
        _pwrite_all(fd, body, offs[c])
        _pwrite_all(fd, ck, offs[c] + len(body))


def _pwrite_all(fd, data, pos):
    mv = memoryview(data)
    done = 0
    while done < len(mv):
        done += os.pwrite(fd, mv[done:done + (1 << 30)], pos + done)


class ChunkWriter:
    """Streams rows ``[start, stop)`` of the allocated datasets of :func:`allocate_group` into the file.

    Rows come in order, block by block (:meth:`write`); every chunk that lies wholly inside
    ``[start, stop)`` is written as soon as it is complete, with its checksum. The rows of the chunks
    this rank shares with its neighbours are kept and returned by :meth:`pieces`, to be completed by
    :func:`complete_pieces`.
    """

    def __init__(self, fd, layout: dict, start: int, stop: int):
        self.fd, self.layout = fd, layout
        self.start, self.stop, self.pos = int(start), int(stop), int(start)
        self.rows = layout["rows"]
        self._buf = {}          # the chunk being staged: {chunk index: {"row0", "n", "data": {field: array}}}
        self._stage = None      # the staging buffers of whole chunks, reused
        self._pieces = []

    def _chunk_whole(self, c):
        r = self.rows
        return c * r >= self.start and min((c + 1) * r, self.layout["total"]) <= self.stop

    def write(self, arrays: dict):
        """Append the next rows (``{field: array}``, every allocated field, equal lengths)."""
        fields = self.layout["fields"]
        n = len(arrays[next(iter(fields))]) if fields else 0
        r, total = self.rows, self.layout["total"]
        i = 0
        while i < n:
            row = self.pos + i
            c = row // r
            c0, c1 = c * r, min((c + 1) * r, total)
            end = min(c1, self.stop, self.pos + n)
            k = end - row
            if row == c0 and end == c1 and c not in self._buf and self._chunk_whole(c):
                # a whole chunk inside this block: written from the caller's arrays, no copy
                _write_chunk(self.fd, self.layout, c, {name: arrays[name][i:i + k] for name in fields})
            else:
                held = self._buf.get(c)
                if held is None:     # rows of this chunk come in several blocks: staged (one copy)
                    size = min(c1, self.stop) - row
                    if self._chunk_whole(c):         # one reused buffer (no fresh pages per chunk)
                        if self._stage is None:
                            self._stage = {name: np.empty((r,) + tuple(shape), dtype=np.dtype(dtype))
                                           for name, (_, dtype, shape) in fields.items()}
                        data = {name: a[:size] for name, a in self._stage.items()}
                    else:
                        data = {name: np.empty((size,) + tuple(shape), dtype=np.dtype(dtype))
                                for name, (_, dtype, shape) in fields.items()}
                    held = self._buf[c] = {"row0": row, "n": 0, "data": data}
                for name in fields:
                    held["data"][name][held["n"]:held["n"] + k] = arrays[name][i:i + k]
                held["n"] += k
                if end == c1 or end == self.stop:
                    done = self._buf.pop(c)
                    if self._chunk_whole(c):
                        _write_chunk(self.fd, self.layout, c, done["data"])
                    else:
                        self._pieces.append({"chunk": c, "row0": done["row0"], "data": done["data"]})
            i += k
        self.pos += n

    def pieces(self) -> list:
        """Parts of chunks shared with other ranks, ``[{"chunk", "row0", "data"}]`` (after the last write)."""
        if self.pos != self.stop:
            raise AssertionError(f"rows {self.pos}..{self.stop} were not written")
        return self._pieces


def chunk_owner(c: int, rows: int, starts) -> int:
    """The rank whose rows contain the first row of chunk ``c`` (``starts``: each rank's first row,
    ascending, with the total appended)."""
    first = c * rows
    r = int(np.searchsorted(np.asarray(starts), first, side="right")) - 1
    # ranks without rows share a start with the next: the owner is the last rank starting at or before
    return max(r, 0)


def route_pieces(pieces: list, layout: dict, starts, nranks: int) -> list:
    """``send`` list for an all-to-all exchange: each piece goes to the owner of its chunk."""
    send = [None] * nranks
    for p in pieces:
        dest = chunk_owner(p["chunk"], layout["rows"], starts)
        send[dest] = (send[dest] or []) + [p]
    return send


def complete_pieces(fd, layout: dict, pieces: list):
    """Assemble the shared chunks from their pieces (all the pieces of each chunk) and write them."""
    by_chunk = {}
    for p in pieces:
        by_chunk.setdefault(p["chunk"], []).append(p)
    for c, ps in sorted(by_chunk.items()):
        ps.sort(key=lambda p: p["row0"])
        rows0 = c * layout["rows"]
        expect = min(layout["rows"], layout["total"] - rows0)
        got = sum(len(next(iter(p["data"].values()))) for p in ps)
        if ps[0]["row0"] != rows0 or got != expect:
            raise AssertionError(f"chunk {c}: pieces cover {got} of {expect} rows from row {ps[0]['row0']}")
        data = {name: np.concatenate([p["data"][name] for p in ps]) for name in layout["fields"]}
        _write_chunk(fd, layout, c, data)


class _ReservedFile:
    """A file whose space was reserved beforehand (``posix_fallocate``), seen by HDF5's file-object driver as
    a new, empty file: its end is where the writes reached, and it is cut there when closed."""

    def __init__(self, path):
        self.fh = open(path, "r+b")
        self.end = 0

    def write(self, b):
        mv = memoryview(b).cast("B")
        self.fh.write(mv)
        self.end = max(self.end, self.fh.tell())
        return len(mv)

    def read(self, n=-1):
        n = self.end - self.fh.tell() if n is None or n < 0 else min(n, max(0, self.end - self.fh.tell()))
        return self.fh.read(n)

    def readinto(self, b):
        mv = memoryview(b).cast("B")
        n = max(0, min(len(mv), self.end - self.fh.tell()))
        return self.fh.readinto(mv[:n])

    def seek(self, pos, whence=0):
        return self.fh.seek(self.end + pos if whence == 2 else pos, 0 if whence == 2 else whence)

    def tell(self):
        return self.fh.tell()

    def truncate(self, size=None):
        self.end = self.fh.tell() if size is None else int(size)
        return self.end

    def flush(self):
        return self.fh.flush()

    def close(self):
        if not self.fh.closed:
            self.fh.truncate(self.end)
            self.fh.close()


def write_file_direct(path, parts: ParticleSet, *, before=None, group: str = "particles"):
    """Write a whole particle file at ``path`` (a new file: the caller's temporary of ``atomic_path``) straight
    to the disk: the space the file needs is reserved first (a full disk fails there, cleanly, before HDF5
    has written anything), then HDF5 writes through a Python file object over the reserved file
    (``before(h5)`` adds root attributes and other groups; :func:`write_group`: fill values for the fields
    that hold one value, the others chunked with Fletcher-32, HDF5's own filter). No image of the file in
    memory; the datasets read back as :func:`write_group`'s into a file image."""
    n = len(parts)
    uniform = {f.name for f in parts.schema if _uniform(np.asarray(parts[f.name], dtype=f.dtype))}
    need = (1 << 20) + sum(0 if f.name in uniform else n * f.itemsize + 4 * (n // CHUNK_ROWS + 1) + 4096
                           for f in parts.schema)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    try:
        if hasattr(os, "posix_fallocate"):
            try:
                os.posix_fallocate(fd, 0, need)
            except OSError as exc:
                if exc.errno not in (95, 22):          # EOPNOTSUPP / EINVAL: a file system without it
                    raise
    finally:
        os.close(fd)
    import h5py
    f = _ReservedFile(path)
    try:
        with h5py.File(f, "w", libver=LIBVER) as h5:
            if before is not None:
                before(h5)
            write_group(h5, parts, group, uniform=uniform)
    finally:
        f.close()


class StagedFile:
    """An HDF5 particle file that several ranks write at their own offsets, staged beside its final name
    (``.NAME.staged.tmp``) and renamed into place when it is complete: the final name holds the previous file
    or the complete new one, never a part (the distributed converter's output).

    Rank 0 calls :meth:`create` and, at the end, :meth:`finish` (or :meth:`discard`); every rank writes its
    rows through the descriptor of :meth:`open_rows` (:class:`ChunkWriter`, :func:`complete_pieces`).
    """

    def __init__(self, output):
        from pathlib import Path
        self.output = Path(output)
        self.tmp = self.output.with_name(f".{self.output.name}.staged.tmp")

    def create(self, schema, total: int, attrs: dict, uniform: dict) -> dict:
        """Create the staged file with every chunk allocated and the whole file reserved (a disk that fills
        up fails here, cleanly, not in the middle of the ranks' writes); the layout the ranks write by
        (:func:`allocate_group`). Fields in ``uniform`` (name → value) are stored as fill values."""
        import shutil
        from ..errors import OutputError, _bytes
        from .provenance import check_output
        check_output(self.output)
        try:
            self.output.parent.mkdir(parents=True, exist_ok=True)
            need = total * schema.bytes_per_particle + (1 << 20)
            free = shutil.disk_usage(self.output.parent).free
            if need > free:
                raise OutputError(f"cannot be written: the particles need about {_bytes(need)}, but only {_bytes(free)} "
                                  f"are free on its file system", file=self.output,
                                  fix="free space, write fewer particles (a region, a coarser spacing), or write elsewhere")
            with create_sparse(self.tmp) as h5:
                for k, v in attrs.items():
                    h5.attrs[k] = v
                layout = allocate_group(h5, schema, total, uniform=uniform)
                size = int(h5.id.get_filesize())
            fd = os.open(self.tmp, os.O_WRONLY)
            try:
                if hasattr(os, "posix_fallocate") and size:
                    try:
                        os.posix_fallocate(fd, 0, size)
                    except OSError as exc:
                        if exc.errno not in (95, 22):          # EOPNOTSUPP / EINVAL: a file system without it
                            raise
            finally:
                os.close(fd)
        except OutputError as exc:
            self.discard()
            raise OutputError(exc.message, file=self.output, fix=exc.fix) from None
        except OSError as exc:
            self.discard()
            raise OutputError.from_os(exc, self.output) from None
        return layout

    def open_rows(self) -> int:
        """A write descriptor of the staged file (every rank; close it with ``os.close``)."""
        return os.open(self.tmp, os.O_WRONLY)

    def discard(self):
        """Remove the staged file (a failed or interrupted write leaves nothing behind)."""
        with contextlib.suppress(OSError):
            self.tmp.unlink()

    def finish(self, attrs: dict):
        """Rank 0, after every rank wrote its rows: add the root attributes ``attrs`` and rename the file into
        place (atomic against a crash of the job; not fsync'd: it can be made again)."""
        import h5py
        from ..errors import OutputError
        try:
            with h5py.File(self.tmp, "r+") as h5:
                for k, v in attrs.items():
                    h5.attrs[k] = v
            os.replace(self.tmp, self.output)
        except OSError as exc:
            self.discard()
            raise OutputError.from_os(exc, self.output) from None
