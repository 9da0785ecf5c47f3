"""Errors the toolkit raises for bad input, each naming the file, the field and the fix.

Every check on user input raises :class:`InputError` (or a subclass). The command line turns it into
one message and exit code 2; library users catch it like any exception.
"""
from __future__ import annotations

import errno as _errno


class DampmError(Exception):
    """Base class of every error this package raises on purpose."""


class InputError(DampmError, ValueError):
    """Bad input: a file, a key of a case file, a flag or an array that cannot be used.

    Parameters
    ----------
    message : str
        What is wrong, in one sentence.
    file : str or os.PathLike, optional
        The file the problem is in.
    field : str, optional
        The key, band, attribute or dataset concerned (``particles.n``, ``thickness``...).
    fix : str, optional
        What the user can do about it.
    """

    def __init__(self, message: str, *, file=None, field: str | None = None, fix: str | None = None):
        self.message = message
        self.file = None if file is None else str(file)
        self.field = field
        self.fix = fix
        super().__init__(self.__str__())

    def __str__(self) -> str:
        parts = []
        if self.file:
            parts.append(f"{self.file}:")
        if self.field:
            parts.append(f"[{self.field}]")
        parts.append(self.message)
        text = " ".join(parts)
        if self.fix:
            text += f" Fix: {self.fix}"
        return text


class OutputError(DampmError):
    """An output could not be written (disk full, no permission, an I/O error).

    The message names the file, the system's reason and the free space left on its file system; the
    file of that name from before (a previous checkpoint, an earlier output) is left as it was.

    Parameters
    ----------
    message : str
    file : str or os.PathLike, optional
    fix : str, optional
    """

    def __init__(self, message: str, *, file=None, fix: str | None = None):
        self.message = message
        self.file = None if file is None else str(file)
        self.fix = fix
        super().__init__(self.__str__())

    def __str__(self) -> str:
        text = f"{self.file}: {self.message}" if self.file else self.message
        if self.fix:
            text += f" Fix: {self.fix}"
        return text

    @classmethod
    def from_os(cls, exc: BaseException, path) -> "OutputError":
        """The error for an ``OSError`` (or an h5py error wrapping one) met while writing ``path``."""
        import os
        import shutil
        from pathlib import Path
        path = Path(path)
        code = getattr(exc, "errno", None)
        text = str(exc)
        if code is None:
            for c in (_errno.ENOSPC, _errno.EDQUOT, _errno.EFBIG, _errno.EIO, _errno.EACCES, _errno.EROFS):
                if f"errno = {c}," in text or os.strerror(c) in text:
                    code = c
                    break
        reason = os.strerror(code) if code else text
        folder = path.parent
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
        try:
            free = shutil.disk_usage(folder).free
            space = f"{_bytes(free)} free on its file system"
        except OSError:
            space = "free space unknown"
        fix = {_errno.EACCES: "check the permissions of the output folder, or choose another one",
               _errno.EROFS: "the file system is read-only: choose another output folder"}.get(
            code, "free space on that file system (or choose an output folder on another one); a run goes on "
                  "from its last checkpoint with --restart latest")
        return cls(f"cannot be written: {reason} ({space}); the previous file of that name, if any, is "
                   f"untouched", file=path, fix=fix)


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


class ConservationError(DampmError):
    """Totals of a particle set differ from the input beyond the configured tolerance."""


class MemoryLimitError(InputError):
    """A request would need more memory than the machine has."""


#: errno values of a failed write (disk full, quota, file too large, I/O error, permissions, read-only)
WRITE_ERRNOS = (_errno.ENOSPC, _errno.EDQUOT, _errno.EFBIG, _errno.EIO, _errno.EACCES, _errno.EPERM, _errno.EROFS)

#: exit codes of the ``dampm`` command (``dampm run --help``, docs/run-folders.md)
EXIT_CODES = {0: "finished", 1: "internal error (a bug: please report it)",
              2: "bad input, or a run that cannot go on (the message names the file, key and fix)",
              3: "a conservation check failed", 4: "an output could not be written (disk full, permissions, I/O error)",
              75: "stopped by SIGTERM / SIGINT with a checkpoint: restart with --restart latest",
              130: "interrupted at once (a second Ctrl-C): outputs since the last checkpoint are not written"}


def exit_code_of(exc: BaseException) -> int:
    """The exit code of the ``dampm`` command for an error (:data:`EXIT_CODES`)."""
    if isinstance(exc, ConservationError):
        return 3
    if isinstance(exc, OutputError):
        return 4
    if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:      # a failed write outside the atomic writers
        return 4
    if isinstance(exc, DampmError):
        return 2
    if isinstance(exc, KeyboardInterrupt):
        return 130
    return 1
