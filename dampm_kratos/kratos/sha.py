"""sha256 of files, particle sets and Shapefiles (the deck's provenance)."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def sha256_arrays(parts) -> str:
    """sha256 over the fields of a particle set; an optional field that holds only its neutral zeros is
    left out, so that a set's hash does not change when the schema gains such a field."""
    h = hashlib.sha256()
    for f in parts.schema:
        a = np.ascontiguousarray(parts[f.name])
        if f.optional and not a.any():
            continue
        h.update(f.name.encode())
        h.update(a.tobytes())
    return h.hexdigest()


def shp_hash(path: Path) -> str:
    """sha256 over a Shapefile's .shp, .shx, .dbf, .prj (those present)."""
    h = hashlib.sha256()
    for suf in (".shp", ".shx", ".dbf", ".prj"):
        p = path.with_suffix(suf)
        if p.exists():
            h.update(suf.encode())
            h.update(sha256_file(p).encode())
    return h.hexdigest()

