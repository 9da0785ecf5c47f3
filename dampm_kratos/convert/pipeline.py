"""``dampm convert``: a checkpoint, run folder or column file → 3D points, on any number of ranks."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputError, MemoryLimitError
from ..io.atomic import atomic_path
from ..io.particle_files import FORMAT, SCHEMA_VERSION, open_h5, read_h5_group, root_attrs
from ..particles.particleset import ParticleSet
from ..particles.schema import COLUMNS, POINTS3D
from .columns_to_points import ConvertOptions, check_columns, convert_columns, nonfinite_columns, points_per_column
from .distributed import chunk_bounds, create_points_file, write_rows

BYTES_PER_POINT = POINTS3D.bytes_per_particle


def resolve_input(path) -> Path:
    """A column particle file or checkpoint; a run folder gives its newest checkpoint."""
    from ..checkpoint import latest_checkpoint
    path = Path(path)
    if path.is_dir():
        return latest_checkpoint(path)
    if not path.exists():
        raise InputError("file not found", file=path, fix="give a checkpoint, a run folder or a particle file of columns")
    return path


def read_columns(path):
    """Columns and root attributes of a particle file or checkpoint (refuses 3D point files)."""
    with open_h5(path) as h5:
        attrs = root_attrs(h5)
        kind = attrs.get("kind")
        if kind == "points3d":
            raise InputError("the file holds 3D particles, but depth-averaged columns are needed", file=path,
                             field="kind", fix="give the column file or checkpoint they came from "
                                               "(dampm convert makes 3D points from columns)")
        if kind not in ("columns", "checkpoint") or "particles" not in h5:
            raise InputError(f"no columns in this file (kind {kind!r})", file=path, field="kind",
                             fix="give a file of dampm particles, a checkpoint or a run folder")
        cols = read_h5_group(h5["particles"], "columns", path=path)
    return cols, attrs


def terrain_of(attrs, dtm=None):
    """The terrain the columns live on: --dtm, or the terrain section recorded in the input file."""
    from ..config.cases import TerrainSection
    from ..particles.generate import load_terrain
    cfg = (attrs.get("config") or {}).get("terrain")
    if dtm is not None:
        sec = TerrainSection.from_dict({"path": str(dtm), **({"crs": cfg["crs"]} if cfg and cfg.get("crs") else {}),
                                        **({"nodata": cfg["nodata"]} if cfg and cfg.get("nodata") else {})},
                                       name="terrain")
    elif cfg:
        sec = TerrainSection.from_dict(cfg, name="terrain")
    else:
        raise InputError("the input records no terrain", field="--dtm", fix="give the DTM with --dtm DTM.tif")
    return load_terrain(sec)


def region_mask(pos, region, crs=None):
    """Columns inside Ω3D: ``region`` is [xmin, ymin, xmax, ymax] or a polygon file (GeoJSON/Shapefile)."""
    if region is None:
        return np.ones(len(pos), bool)
    import shapely
    if isinstance(region, (list, tuple)):
        xmin, ymin, xmax, ymax = region
        return (pos[:, 0] >= xmin) & (pos[:, 0] <= xmax) & (pos[:, 1] >= ymin) & (pos[:, 1] <= ymax)
    from ..io.vector import read_features
    feats, _ = read_features(region, crs=crs, field="--region")
    polys = [f.geometry for f in feats if f.geometry.geom_type in ("Polygon", "MultiPolygon")]
    if not polys:
        raise InputError("no polygon in the region file", file=region, field="--region")
    poly = shapely.union_all(polys)
    shapely.prepare(poly)
    return shapely.contains_xy(poly, pos[:, 0], pos[:, 1])


def eq4_errors(points_mass, points_volume, points_mvx, exact_mass, exact_mvx, dec):
    """The reference paper's equation (4): RMS deviation of point mass and x-momentum from the exact
    equidistributed values ``M_e / N`` and ``(mv)_e / N``, weighted by volume, over the total volume."""
    n = dec.allreduce(float(len(points_mass)), "sum")
    vt = dec.allreduce(float(points_volume.sum()), "sum")
    s = np.array([float(points_volume @ (points_mass - exact_mass / n) ** 2),
                  float(points_volume @ (points_mvx - exact_mvx / n) ** 2)])
    s = dec.allreduce(s, "sum")
    return {"e_m": float(np.sqrt(s[0]) / vt), "e_mv": float(np.sqrt(s[1]) / vt)}


def run_convert(inp, output, opts: ConvertOptions, *, region=None, drop_nonfinite=False, dtm=None,
                formats=("h5",), max_memory_fraction=0.8, dec=None, progress=None):
    """Convert columns to 3D points (see the module docstrings); returns the report on every rank."""
    from ..parallel.decomposition import make_decomposition
    from ..particles.generate import check_memory
    dec = dec or make_decomposition()
    say = progress or (lambda m: None)
    t0 = time.perf_counter()
    opts.check()
    output = Path(output)
    if output.suffix.lower() not in (".h5", ".hdf5"):
        raise InputError(f"the output must be an HDF5 file (.h5), got '{output.name}'", field="-o",
                         fix="give -o points.h5; CSV and JSON go beside it (--format)")
    path = resolve_input(inp) if dec.rank == 0 else None
    path = dec.bcast(path)
    cols, attrs = read_columns(path)        # every rank reads the columns (small next to the 3D output)
    check_columns(cols, file=path)
    terrain = terrain_of(attrs, dtm)
    sel = region_mask(cols["position"], region, terrain.crs)
    if region is not None and not sel.any():
        raise InputError(f"the 3D region contains no column ({len(cols)} columns, bounds "
                         f"{[round(v, 2) for v in cols.bbox()]})", field="--region",
                         fix="give a region (box or polygon) over the material, in the DTM's CRS")
    bad = nonfinite_columns(cols) & sel
    dropped = {"count": 0, "mass": 0.0}
    if bad.any():
        k = np.flatnonzero(bad)
        where = ", ".join(f"id {int(cols['id'][i])} at ({cols['position'][i, 0]:.2f}, {cols['position'][i, 1]:.2f})"
                          for i in k[:3])
        if not drop_nonfinite:
            raise InputError(f"{len(k)} columns hold NaN or Inf ({where}{', ...' if len(k) > 3 else ''})", file=path,
                             field="particles", fix="pass --drop-nonfinite to leave them out (their mass is reported)")
        m = cols["mass"][k]
        dropped = {"count": int(len(k)), "mass": float(np.nansum(np.where(np.isfinite(m), m, 0.0))),
                   "ids": cols["id"][k][:100].tolist()}
        sel &= ~bad
    outside = {"count": int((~sel).sum() - dropped["count"]), "mass": float(cols["mass"][~sel & ~bad].sum())}
    sub = cols.subset(sel)
    # the memory check on a float count first: a tiny spacing gives per-column counts or a total beyond
    # int64 (h/r = 1e16 per column overflows the sum), which must be refused, not wrapped around
    estimate = float(np.maximum(1.0, np.floor(sub["height"] / opts.spacing_z)).sum())
    try:
        check_memory(estimate, max_memory_fraction, schema=POINTS3D, field="--spacing-z", what="3D points")
    except MemoryLimitError as exc:
        from ..particles.generate import PEAK_FACTOR, available_memory
        nmax = max_memory_fraction * available_memory() / (PEAK_FACTOR * POINTS3D.bytes_per_particle)
        r_min = float(sub["height"].sum()) / max(nmax - len(sub), 1.0)
        raise MemoryLimitError(exc.message, field="--spacing-z",
                               fix=f"give --spacing-z {r_min:.3g} or more (at most {nmax:.3g} 3D points fit), convert "
                                   f"a part with --region, or run on a machine with more memory") from None
    counts = points_per_column(sub["height"], opts.spacing_z)
    total = int(counts.sum())
    b = chunk_bounds(counts, dec.size)
    a0, a1 = int(b[dec.rank]), int(b[dec.rank + 1])
    id0 = int(counts[:a0].sum())
    chunk = sub.subset(slice(a0, a1))
    t_read = time.perf_counter() - t0
    t1 = time.perf_counter()
    pts = convert_columns(chunk, terrain, opts, id0=id0)
    t_conv = time.perf_counter() - t1
    t1 = time.perf_counter()
    # conservation: points against the selected columns, by global reductions
    zc = terrain.interpolate(terrain.dzdx, chunk["position"][:, 0], chunk["position"][:, 1]) if opts.vertical_velocity == "terrain" else None
    wz = ((chunk["velocity"][:, 0] * zc + chunk["velocity"][:, 1] *
           terrain.interpolate(terrain.dzdy, chunk["position"][:, 0], chunk["position"][:, 1]))
          if zc is not None else np.zeros(len(chunk)))
    mcol = chunk["mass"]
    loc = np.array([pts["mass"].sum(), pts["volume"].sum(), *(pts["mass"] @ pts["velocity"]),
                    mcol.sum(), chunk["volume"].sum(), *(mcol @ chunk["velocity"]), float(mcol @ wz)])
    tot = dec.allreduce(loc, "sum")
    rel = lambda a, b: abs(a - b) / abs(b) if b else abs(a - b)  # noqa: E731
    mom_scale = max(abs(tot[7]), abs(tot[8]), abs(tot[9]), 1e-300)
    report = {
        "input": str(path), "columns_total": len(cols), "columns_converted": len(sub), "outside_region": outside,
        "dropped_nonfinite": dropped, "points": total, "ranks": dec.size,
        "points_per_column": {"min": int(counts.min()) if len(counts) else 0, "max": int(counts.max()) if len(counts) else 0,
                              "mean": float(counts.mean()) if len(counts) else 0.0},
        "totals_points": {"mass": tot[0], "volume": tot[1], "momentum": tot[2:5].tolist()},
        "totals_columns": {"mass": tot[5], "volume": tot[6], "momentum": [tot[7], tot[8], tot[9]]},
        "errors": {"mass": rel(tot[0], tot[5]), "volume": rel(tot[1], tot[6]),
                   "momentum_x": abs(tot[2] - tot[7]) / mom_scale, "momentum_y": abs(tot[3] - tot[8]) / mom_scale,
                   "momentum_z": abs(tot[4] - tot[9]) / mom_scale},
        "options": {"spacing_z": opts.spacing_z, "placement": opts.placement,
                    "vertical_velocity": opts.vertical_velocity, "profile": opts.profile, "k0": opts.k0},
    }
    rep_in = attrs.get("report") or {}
    vel = cols["velocity"]
    if rep_in.get("exact_mass") is not None and region is None and len(vel) and np.all(vel == vel[0]):
        report["eq4"] = eq4_errors(pts["mass"], pts["volume"], pts["mass"] * pts["velocity"][:, 0],
                                   rep_in["exact_mass"], rep_in["exact_mass"] * vel[0, 0], dec)
    t_checks = time.perf_counter() - t1
    # write: rank 0 creates the file, every rank writes its rows, rank 0 renames it into place
    t2 = time.perf_counter()
    out_attrs = {"format": FORMAT, "kind": "points3d", "schema_version": SCHEMA_VERSION,
                 "package_version": __version__, "source": str(path),
                 "report": json.dumps(report, default=float), "crs": terrain.crs.to_wkt()}
    if terrain.crs.to_epsg():
        out_attrs["crs_epsg"] = terrain.crs.to_epsg()
    if attrs.get("config_hash"):
        out_attrs["source_config_hash"] = attrs["config_hash"]
    mats = np.unique(sub["material"]) if len(sub) else np.zeros(1, np.int32)
    uniform = {"acceleration": 0.0}
    if len(mats) == 1:
        uniform["material"] = int(mats[0])
    tmp = output.with_name(f".{output.name}.convert.tmp")
    if dec.rank == 0:
        output.parent.mkdir(parents=True, exist_ok=True)
        layout = create_points_file(tmp, total, out_attrs, uniform)
    else:
        layout = None
    layout = dec.bcast(layout)
    try:
        write_rows(tmp, layout, id0, {k: v for k, v in pts.items()})
        ok = 1.0
    except OSError as exc:
        ok = 0.0
        err = exc
    ok = dec.allreduce(ok, "min")
    if ok < 1:
        if dec.rank == 0:
            tmp.unlink(missing_ok=True)
        raise InputError(f"writing the 3D points failed on a rank", file=output, field="-o")
    dec.barrier()
    if dec.rank == 0:
        import os
        os.replace(tmp, output)
    t_write = time.perf_counter() - t2
    if "csv" in formats or "json" in formats:
        from ..io.particle_files import write_csv, write_json
        allp = dec.gather({k: v for k, v in pts.items()})
        if dec.rank == 0:
            full = ParticleSet(POINTS3D, {k: np.concatenate([d[k] for d in allp]) for k in allp[0]})
            if "csv" in formats:
                write_csv(output.with_suffix(".csv"), full)
            if "json" in formats:
                write_json(output.with_suffix(".json"), full, {"crs": terrain.crs})
    report["timings"] = {"read": t_read, "convert": t_conv, "checks": t_checks, "write": t_write}
    e = report["errors"]
    say(f"{total} 3D points from {len(sub)} columns on {dec.size} rank(s) "
        f"({outside['count']} columns outside the region, {dropped['count']} dropped); "
        f"errors vs columns: mass {e['mass']:.1e}, volume {e['volume']:.1e}, momentum x {e['momentum_x']:.1e}")
    return report
