"""Atomic writes: write to a temporary file in the target's folder, then rename over the target.

A crash during a write leaves the previous file untouched; the rename is atomic on POSIX file systems.
Every write first asks the active output guard (:mod:`dampm_kratos.io.provenance`) whether the target
may be replaced; a write that fails for lack of space or another I/O error becomes an
:class:`~dampm_kratos.errors.OutputError` naming the file and the free space, with the temporary file
removed and the previous file of that name intact.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from ..errors import DampmError, OutputError
from .provenance import check_output


#: errno values of a write that failed for want of space, permission or a working device (errors.WRITE_ERRNOS)
from ..errors import WRITE_ERRNOS  # noqa: E402


def _io_error(exc: BaseException) -> bool:
    """A failed write: an OSError with one of :data:`WRITE_ERRNOS`, or an error of the HDF5 / GDAL /
    image libraries whose text carries one (h5py: ``errno = 28, error message = ...``)."""
    if isinstance(exc, DampmError):
        return False
    code = getattr(exc, "errno", None)
    if code in WRITE_ERRNOS:
        return True
    text = str(exc)
    return any(f"errno = {c}," in text or os.strerror(c) in text for c in WRITE_ERRNOS) or \
        (isinstance(exc, OSError) and "write failed" in text)


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path beside ``path``; on success rename it to ``path``, on error delete it.

    Parameters
    ----------
    path : str or Path
        Final file name.
    suffix : str, optional
        Suffix of the temporary file (defaults to that of ``path``, which some writers need).
    """
    path = Path(path)
    check_output(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=(path.suffix if suffix is None else suffix) + ".tmp",
                                   dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise OutputError.from_os(exc, path) from None
    umask = os.umask(0)
    os.umask(umask)
    tmp = Path(tmp)
    try:
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the permissions a plain open() would
        yield tmp
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if _io_error(exc):
            raise OutputError.from_os(exc, path) from None
        raise


def write_text(path, text: str) -> None:
    """Write a text file atomically (flushed to disk before the rename)."""
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
