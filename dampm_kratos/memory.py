"""Memory the machine has (``/proc/meminfo``), and the refusal of a request that needs more than it (a
:class:`~dampm_kratos.errors.MemoryLimitError` naming the key and the largest count that fits). A foundation
module like ``errors`` and ``units``: every room may use it, it imports nothing of the package but errors."""
from __future__ import annotations

import gc
import os

from .errors import MemoryLimitError

#: peak memory of generating or converting particles relative to the output arrays: the benchmark measures
#: 1.07 for Algorithm 1; the margin covers the sampler's temporaries (lattice masks, cut cells) and the writers
PEAK_FACTOR = 2.0


def available_memory() -> int:
    """Bytes of memory available to a new allocation (``MemAvailable`` on Linux)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


def check_memory(n: int, fraction: float, *, bytes_per_particle: int, field="particles.n", what="particles") -> int:
    """Refuse ``n`` particles of ``bytes_per_particle`` (the schema's) whose estimated peak memory exceeds
    ``fraction`` of the available memory; returns the estimate [bytes]."""
    need = int(PEAK_FACTOR * bytes_per_particle * n)
    have = available_memory()
    if need > fraction * have:
        nmax = int(fraction * have / (PEAK_FACTOR * bytes_per_particle))
        raise MemoryLimitError(f"{n:.3g} {what} need about {need / 2**30:.1f} GiB ({bytes_per_particle} B each, "
                               f"x{PEAK_FACTOR:g} at peak), but only {have / 2**30:.1f} GiB are available "
                               f"(limit {fraction:g} of it)", field=field,
                               fix=f"ask for at most {nmax:.3g} {what}, or run on a machine with more memory")
    return need


# --- the cyclic garbage collector over a process's start-up -----------------------------------------------------
_START_UP = False


def start_up() -> None:
    """The ``dampm`` process begins (:func:`dampm_kratos.cli.main` called without arguments, as the command
    runs it): the cyclic garbage collector is off until :func:`started`.

    A short run's start-up — the imports, numba's first dispatch with its typing and lowering registries —
    creates ~10⁵ objects that live as long as the process and no cyclic garbage worth collecting; the
    collector's passes over them (two full ones and ~20 of the middle generation) cost 0.15-0.2 s of a
    1.8 s avaAlr run (benchmarks/RESULTS.md, "Whole processes"). Commands without a long phase (``particles``,
    ``convert``, ``deck``, ``info``: bounded jobs on numpy arrays) finish with it off. Library use
    (``main([...])`` in tests, scripts importing the package) keeps the collector as it is."""
    global _START_UP
    if gc.isenabled():
        gc.disable()
        _START_UP = True


def started() -> None:
    """The long phase begins (a run's time loop, a coupled event's intervals): what start-up made is frozen
    (``gc.freeze``: kept for the process's life, never scanned again) and the collector is on again, so that
    the steps' garbage is collected as usual and cheaply. Does nothing unless :func:`start_up` turned it off."""
    global _START_UP
    if _START_UP:
        _START_UP = False
        gc.freeze()
        gc.enable()
