"""Errors the toolkit raises for bad input, each naming the file, the field and the fix.

Every check on user input raises :class:`InputError` (or a subclass). The command line turns it into
one message and exit code 2; library users catch it like any exception.
"""
from __future__ import annotations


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


class ConservationError(DampmError):
    """Totals of a particle set differ from the input beyond the configured tolerance."""


class MemoryLimitError(InputError):
    """A request would need more memory than the machine has."""
