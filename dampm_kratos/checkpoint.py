"""Solver checkpoints: everything an exact restart needs, in one HDF5 file that is complete or absent.

Layout (also in ``docs/hdf5-layout.md``)::

    /                      attrs: format='dampm-kratos', kind='checkpoint', schema_version,
                                  package_version, crs, crs_epsg, config (JSON), config_hash,
                                  physics_hash, overrides, time [s], step, dt [s], steps_total,
                                  outflow_mass [kg], peak_kinetic_energy [J], ranks (that wrote it),
                                  complete=1 (written last)
    /particles/<field>     the particle schema (columns), all ranks gathered, sorted by id;
                           chunked with Fletcher-32 checksums
    /peaks/<name>          thickness, speed, pressure, arrival on the DTM grid (ny, nx), y-ascending
    /timeseries/<column>   the time-series rows so far

The file is gathered on rank 0 and written under a temporary name, then renamed: a crash during a write
leaves the previous checkpoint untouched. Restart reads it on rank 0 and lets the first step's
rebalancing distribute the particles, so a checkpoint written by any number of ranks restarts on any
other number.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .errors import InputError
from .io.atomic import atomic_path
from .io.particle_files import FORMAT, _root_attrs, open_h5, read_h5_group, root_attrs
from .particles.particleset import ParticleSet

PEAK_NAMES = ("thickness", "speed", "pressure", "arrival")
NAME = re.compile(r"^ckpt_(\d{8})\.h5$")


def checkpoint_name(step: int) -> str:
    return f"ckpt_{step:08d}.h5"


def write_checkpoint(path, parts: ParticleSet, *, state: dict, peaks: dict, timeseries: list, attrs: dict):
    """Write a checkpoint atomically (call on rank 0 with the gathered, id-sorted particles)."""
    import h5py
    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as h5:
            _root_attrs(h5, parts, attrs)
            h5.attrs["kind"] = "checkpoint"
            for k, v in state.items():
                h5.attrs[k] = v
            g = h5.create_group("particles")
            n = len(parts)
            for f in parts.schema:
                a = parts[f.name]
                chunks = (min(max(n, 1), 1 << 16),) + a.shape[1:]
                d = g.create_dataset(f.name, data=a, chunks=chunks if n else None, fletcher32=bool(n))
                d.attrs["unit"] = f.unit
                d.attrs["components"] = ",".join(f.components)
            pg = h5.create_group("peaks")
            for name in PEAK_NAMES:
                pg.create_dataset(name, data=peaks[name], compression="gzip", compression_opts=1, fletcher32=True)
            tg = h5.create_group("timeseries")
            cols = list(timeseries[0]) if timeseries else []
            for c in cols:
                tg.create_dataset(c, data=np.array([r[c] for r in timeseries], dtype=np.float64))
            h5.attrs["complete"] = 1
    return path


def read_checkpoint(path):
    """Read and verify a checkpoint.

    Returns
    -------
    parts : ParticleSet (columns)
    info : dict of root attributes (time, step, dt, config, physics_hash, ranks, ...)
    peaks : dict of ndarray
    timeseries : list of dict
    """
    path = Path(path)
    try:
        h5 = open_h5(path)
    except InputError as exc:
        raise InputError(f"cannot read the checkpoint: {exc.message}", file=path, field="checkpoint",
                         fix="restart from an older checkpoint (--restart PATH) or rerun from the start") from None
    try:
        with h5:
            info = root_attrs(h5)
            if info.get("kind") != "checkpoint":
                raise InputError(f"not a checkpoint (kind {info.get('kind')!r})", file=path, field="kind",
                                 fix="give a file from DIR/checkpoints/ or a run folder")
            if not info.get("complete"):
                raise InputError("the checkpoint is incomplete (its write was interrupted)", file=path,
                                 field="complete", fix="restart from an older checkpoint")
            for grp in ("particles", "peaks", "timeseries"):
                if grp not in h5:
                    raise InputError(f"the checkpoint has no /{grp} group", file=path, field=grp,
                                     fix="restart from an older checkpoint")
            parts = read_h5_group(h5["particles"], "columns", path=path)
            peaks = {n: h5["peaks"][n][()] for n in PEAK_NAMES}
            tg = h5["timeseries"]
            cols = list(tg)
            data = {c: tg[c][()] for c in cols}
            rows = [{c: float(data[c][i]) for c in cols} for i in range(len(data[cols[0]]))] if cols else []
    except OSError as exc:
        # h5py raises OSError on Fletcher-32 mismatch or a truncated file
        raise InputError(f"the checkpoint is corrupted ({exc})", file=path, field="checkpoint",
                         fix="restart from an older checkpoint (--restart PATH)") from None
    except KeyError as exc:
        raise InputError(f"the checkpoint is damaged: {exc}", file=path, field="checkpoint",
                         fix="restart from an older checkpoint") from None
    parts.attrs.update(info)
    return parts, info, peaks, rows


def list_checkpoints(folder) -> list[Path]:
    """Checkpoints in a folder (``DIR`` or ``DIR/checkpoints``), oldest first."""
    folder = Path(folder)
    if (folder / "checkpoints").is_dir():
        folder = folder / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted((p for p in folder.iterdir() if NAME.match(p.name)), key=lambda p: int(NAME.match(p.name).group(1)))


def latest_checkpoint(folder) -> Path:
    """The newest complete checkpoint of a run folder; raises if there is none."""
    cps = list_checkpoints(folder)
    for p in reversed(cps):
        try:
            import h5py
            with h5py.File(p, "r") as h5:
                if h5.attrs.get("complete") and h5.attrs.get("format") == FORMAT:
                    return p
        except OSError:
            continue
    raise InputError("no complete checkpoint to restart from", file=Path(folder) / "checkpoints",
                     field="--restart", fix="run without --restart to start from t = 0, or give --restart PATH")
