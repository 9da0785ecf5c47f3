"""Helpers shared by the benchmark scripts (imported as ``_common``: the scripts run from this folder)."""
from __future__ import annotations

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
