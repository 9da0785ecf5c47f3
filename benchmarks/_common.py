"""Helpers shared by the benchmark scripts (imported as ``_common``: the scripts run from this folder)."""
from __future__ import annotations

import datetime
import os
import platform
from pathlib import Path

HEADER = "# Benchmark results\n\nMeasured figures of the benchmarks in this folder (see README.md).\n\n"


def update_results_md(path: Path, section: str, head: str):
    """Replace the section that starts with ``head`` in RESULTS.md (or append it), keeping the others."""
    path = Path(path)
    if path.exists():
        text = path.read_text()
        if head in text:
            start = text.index(head)
            nxt = text.find("\n## ", start + len(head))
            text = text[:start] + section.rstrip() + "\n" + (text[nxt:] if nxt >= 0 else "")
        else:
            text = text.rstrip() + "\n\n" + section
    else:
        text = HEADER + section
    path.write_text(text.rstrip() + "\n")


def machine_info(**extra) -> dict:
    """The machine and software a benchmark ran on (CPU, memory, hypervisor, huge pages, versions, date),
    plus ``extra`` (a script's own entries)."""
    import h5py
    import numba
    import numpy
    model, virt, mem, thp = "unknown", None, None, None
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
        found = [ln.split(":", 1)[1].strip() for ln in cpuinfo.splitlines() if ln.startswith("model name")]
        model = found[0] if found else model
        virt = "hypervisor" in cpuinfo.split("flags", 2)[1].split("\n", 1)[0]
    except (OSError, IndexError):
        pass
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem = int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        thp = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text().strip()
    except OSError:
        pass
    return {"cpu_model": model, "logical_cpus": os.cpu_count(), "mem_total_bytes": mem, "hypervisor": virt,
            "kernel": platform.release(), "python": platform.python_version(), "numpy": numpy.__version__,
            "numba": numba.__version__, "h5py": h5py.__version__, "hdf5": h5py.version.hdf5_version,
            "transparent_hugepage": thp, "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            **extra}
