"""The ``dampm particles`` job: case → terrain → release → Algorithm 1 → files, with progress and timings."""
from __future__ import annotations

import time
from pathlib import Path

from .errors import InputError
from .io.particle_files import write_csv, write_h5, write_json, write_vtu
from .io.release import build_release
from .io.terrain import load_terrain
from .particles.generate import generate_columns


def default_output(case) -> Path:
    if case.outputs.path is not None:
        return Path(case.outputs.path)
    if case.source is not None:
        return case.source.parent / "out" / "particles.h5"
    return Path("particles.h5").resolve()


def run_particles(case, *, output=None, progress=print, formats=None):
    """Generate and write the particles of a :class:`~dampm_kratos.config.cases.ParticlesCase`.

    Returns
    -------
    parts : ParticleSet
    report : dict (conservation, timings, written files)
    """
    out = Path(output) if output is not None else default_output(case)
    if out.suffix.lower() not in (".h5", ".hdf5"):
        raise InputError(f"the output must be an HDF5 file (.h5), got '{out.name}'", field="outputs.path",
                         fix="give -o particles.h5; CSV, JSON, VTU and PNG are written beside it (outputs.formats)")
    formats = list(formats or case.outputs.formats)
    t0 = time.perf_counter()
    terrain = load_terrain(case.terrain, case.release)
    progress(f"terrain: {terrain.nx} x {terrain.ny} nodes of {terrain.dx:g} x {terrain.dy:g} m, "
             f"CRS {terrain.crs.to_string()} ({time.perf_counter() - t0:.2f} s)")
    t0 = time.perf_counter()
    zone = build_release(terrain, case.release)
    progress(f"release: {zone.source}, area {zone.polygon.area:.6g} m² ({time.perf_counter() - t0:.2f} s)")
    parts, report = generate_columns(terrain, zone, case.particles, case.check, progress=progress)
    attrs = {"crs": terrain.crs, "config": case.resolved(), "config_hash": case.hash(),
             "overrides": case.overrides, "report": report,
             "density": case.particles.density, "terrain_path": str(terrain.path) if terrain.path else "generated"}
    written = []
    preview = pool = None
    if "png" in formats:
        # the preview is drawn and encoded while HDF5 writes (h5py leaves the GIL in its writes, the preview's
        # numpy and zlib calls do too), and written once the HDF5 file is: the same PNG, pixel for pixel, at
        # next to no cost on two cores
        from concurrent.futures import ThreadPoolExecutor
        from .plots import particles_figure_bytes
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dampm-preview")
        preview = pool.submit(particles_figure_bytes, terrain, parts, zone.polygon, title=f"{zone.source}")
    t0 = time.perf_counter()
    try:
        written.append(write_h5(out, parts, attrs, release=zone))  # HDF5 is the primary output, always written
    except BaseException:
        if pool is not None:
            pool.shutdown(wait=True)        # the HDF5 file's error is the one reported; no PNG is written
        raise
    report["timings"]["write"] = time.perf_counter() - t0
    if pool is not None:
        t0 = time.perf_counter()
        pool.shutdown(wait=True)            # the preview's error, if any, is raised when its PNG is written
        report["timings"]["preview_wait"] = time.perf_counter() - t0
    if "csv" in formats:
        written.append(write_csv(out.with_suffix(".csv"), parts, case.outputs.float_format))
    if "json" in formats:
        written.append(write_json(out.with_suffix(".json"), parts, {"crs": terrain.crs, "config_hash": case.hash()}))
    if "vtu" in formats:
        z = terrain.interpolate(terrain.z, parts["position"][:, 0], parts["position"][:, 1])
        written.append(write_vtu(out.with_suffix(".vtu"), parts, z))
    if preview is not None:
        from .io.png import write_png_bytes
        written.append(write_png_bytes(out.with_suffix(".png"), preview.result()))
    e = report["errors"]
    if "volume_vs_exact" in e:
        line = (f"checks: volume {report['total_volume']:.6g} m³ vs exact {report['exact_volume']:.6g} m³ "
                f"({report.get('reference_method', 'exact')}; rel. error {e['volume_vs_exact']:.2e}, checked); "
                f"pixel sum of the input data {report['input_volume']:.6g} m³ (rel. {e['volume_vs_input']:.2e}, "
                "not checked: the exact integral is known)")
    else:
        line = (f"checks: volume {report['total_volume']:.6g} m³ vs input data {report['input_volume']:.6g} m³ "
                f"({report.get('reference_method', 'pixel sum')}; rel. error {e['volume_vs_input']:.2e}, checked)")
    progress(line)
    progress("timings [s]: " + ", ".join(f"{k} {v:.3f}" for k, v in report["timings"].items()))
    report["written"] = [str(p) for p in written]
    for p in written:
        progress(f"wrote {p}")
    return parts, report
