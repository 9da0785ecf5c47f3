"""``dampm convert``: a checkpoint, run folder or column file → 3D points, on any number of ranks."""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputError, MemoryLimitError
from ..io.particle_files import FORMAT, SCHEMA_VERSION, open_h5, read_h5_group, root_attrs
from ..particles.particleset import ParticleSet
from ..particles.schema import POINTS3D
from .columns_to_points import ConvertOptions, check_columns, convert_columns, nonfinite_columns, points_per_column
from .distributed import BLOCK_POINTS, block_bounds, chunk_bounds, rank_starts

BYTES_PER_POINT = POINTS3D.bytes_per_particle


def resolve_input(path, say=None) -> Path:
    """A column particle file or checkpoint; a run folder gives the newest checkpoint of its chain that
    reads back whole (a damaged newer one is passed over, and ``say`` told so)."""
    from ..checkpoint import load_latest
    path = Path(path)
    if path.is_dir():
        return load_latest(path, say=say)[0]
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


def eq4_sums(points_mass, points_volume, points_mvx, mass_per_point, mvx_per_point):
    """The two sums of eq. (4), ``Σ V_p (m_p − M_e/N)²`` and ``Σ V_p ((mv)_p − (mv)_e/N)²`` (partial sums
    of a block or rank add up)."""
    return (float(points_volume @ (points_mass - mass_per_point) ** 2),
            float(points_volume @ (points_mvx - mvx_per_point) ** 2))


def eq4_errors(points_mass, points_volume, points_mvx, exact_mass, exact_mvx, dec):
    """The reference paper's equation (4): RMS deviation of point mass and x-momentum from the exact
    equidistributed values ``M_e / N`` and ``(mv)_e / N``, weighted by volume, over the total volume."""
    n = dec.allreduce(float(len(points_mass)), "sum")
    vt = dec.allreduce(float(points_volume.sum()), "sum")
    s = np.array(eq4_sums(points_mass, points_volume, points_mvx, exact_mass / n, exact_mvx / n))
    s = dec.allreduce(s, "sum")
    return {"e_m": float(np.sqrt(s[0]) / vt), "e_mv": float(np.sqrt(s[1]) / vt)}


def run_convert(inp, output, opts: ConvertOptions, *, region=None, drop_nonfinite=False, dtm=None,
                formats=("h5",), max_memory_fraction=0.8, dec=None, progress=None):
    """Convert columns to 3D points (see the module docstrings); returns the report on every rank."""
    from ..parallel.decomposition import make_decomposition
    from ..memory import check_memory
    dec = dec or make_decomposition()
    say = progress or (lambda m: None)
    t0 = time.perf_counter()
    opts.check()
    output = Path(output)
    if output.suffix.lower() not in (".h5", ".hdf5"):
        raise InputError(f"the output must be an HDF5 file (.h5), got '{output.name}'", field="-o",
                         fix="give -o points.h5; CSV and JSON go beside it (--format)")
    if dec.rank == 0:
        from ..io.provenance import check_output
        check_output(output)            # never an input of this command, nor a file dampm did not write
    path = resolve_input(inp, say) if dec.rank == 0 else None
    path = dec.bcast(path)
    cols, attrs = read_columns(path)        # every rank reads the columns (small next to the 3D output)
    check_columns(cols, file=path)
    from ..io.terrain import recorded_terrain
    terrain = recorded_terrain(attrs.get("config"), dtm)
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
    estimate = float(np.maximum(1.0, np.floor(sub["thickness"] / opts.spacing_z)).sum())
    try:
        check_memory(estimate, max_memory_fraction, bytes_per_particle=POINTS3D.bytes_per_particle, field="--spacing-z",
                     what="3D points")
    except MemoryLimitError as exc:
        from ..memory import PEAK_FACTOR, available_memory
        nmax = max_memory_fraction * available_memory() / (PEAK_FACTOR * POINTS3D.bytes_per_particle)
        r_min = float(sub["thickness"].sum()) / max(nmax - len(sub), 1.0)
        raise MemoryLimitError(exc.message, field="--spacing-z",
                               fix=f"give --spacing-z {r_min:.3g} or more (at most {nmax:.3g} 3D points fit), convert "
                                   f"a part with --region, or run on a machine with more memory") from None
    counts = points_per_column(sub["thickness"], opts.spacing_z)
    total = int(counts.sum())
    b = chunk_bounds(counts, dec.size)
    a0, a1 = int(b[dec.rank]), int(b[dec.rank + 1])
    id0 = int(counts[:a0].sum())
    chunk = sub.subset(slice(a0, a1))
    t_read = time.perf_counter() - t0
    rep_in = attrs.get("report") or {}
    vel = cols["velocity"]
    eq4_exact = None
    if rep_in.get("exact_mass") is not None and region is None and len(vel) and np.all(vel == vel[0]):
        eq4_exact = (float(rep_in["exact_mass"]), float(rep_in["exact_mass"]) * float(vel[0, 0]))
    # rank 0 creates the file with every dataset allocated; the report attribute is added at the end
    t2 = time.perf_counter()
    out_attrs = {"format": FORMAT, "kind": "points3d", "schema_version": SCHEMA_VERSION,
                 "package_version": __version__, "source": str(path), "crs": terrain.crs.to_wkt()}
    if terrain.crs.to_epsg():
        out_attrs["crs_epsg"] = terrain.crs.to_epsg()
    if attrs.get("config_hash"):
        out_attrs["source_config_hash"] = attrs["config_hash"]
    mats = np.unique(sub["material"]) if len(sub) else np.zeros(1, np.int32)
    uniform = {"acceleration": 0.0, "compaction": 0.0}
    if len(mats) == 1:
        uniform["material"] = int(mats[0])
    from ..errors import OutputError
    from ..io.h5group import StagedFile
    staged = StagedFile(output)
    layout = None
    if dec.rank == 0:
        try:
            layout = staged.create(POINTS3D, total, out_attrs, uniform)
        except OutputError as exc:
            layout = exc
    layout = dec.bcast(layout)
    if isinstance(layout, OutputError):
        layout.collective = True
        raise layout
    t_write = time.perf_counter() - t2
    # convert and write block by block (the block buffers are reused: no page faults, cache-warm
    # writes); with CSV/JSON, which rank 0 gathers, the chunk is one block kept in memory
    keep = "csv" in formats or "json" in formats
    ccounts = counts[a0:a1]
    blocks = block_bounds(ccounts, len(ccounts) + int(ccounts.sum()) if keep else BLOCK_POINTS)
    bsizes = [int(ccounts[blocks[q]:blocks[q + 1]].sum()) for q in range(len(blocks) - 1)]
    cap = max(bsizes, default=0)
    buffers = {f.name: np.zeros((cap,) + f.shape, f.dtype) if f.name in uniform else
               np.empty((cap,) + f.shape, f.dtype) for f in POINTS3D}
    parts = {k: [] for k in ("m", "v", "px", "py", "pz", "e_m", "e_mv")}
    t_conv = t_checks = 0.0
    err = None
    from ..io.h5group import ChunkWriter, complete_pieces, route_pieces
    starts = rank_starts(counts, b)
    fd = None
    pieces = []
    try:
        fd = staged.open_rows() if total else None
        writer = ChunkWriter(fd, layout, id0, id0 + int(ccounts.sum())) if fd is not None else None
        start = id0
        for q in range(len(blocks) - 1):
            c0, c1 = int(blocks[q]), int(blocks[q + 1])
            k = bsizes[q]
            t1 = time.perf_counter()
            pts = convert_columns(chunk.subset(slice(c0, c1)), terrain, opts, id0=start,
                                  out={name: a[:k] for name, a in buffers.items()})
            t_conv += time.perf_counter() - t1
            t1 = time.perf_counter()
            m, v, u = pts["mass"], pts["volume"], pts["velocity"]
            parts["m"].append(float(m.sum()))
            parts["v"].append(float(v.sum()))
            mom = m @ u
            parts["px"].append(float(mom[0]))
            parts["py"].append(float(mom[1]))
            parts["pz"].append(float(mom[2]))
            if eq4_exact is not None:
                s4 = eq4_sums(m, v, m * u[:, 0], eq4_exact[0] / total, eq4_exact[1] / total)
                parts["e_m"].append(s4[0])
                parts["e_mv"].append(s4[1])
            t_checks += time.perf_counter() - t1
            t1 = time.perf_counter()
            if writer is not None:
                writer.write({name: pts[name] for name in layout["fields"]})
            t_write += time.perf_counter() - t1
            start += k
        if writer is not None:
            pieces = writer.pieces()
    except OSError as exc:
        err = exc
    except BaseException:
        if fd is not None:
            os.close(fd)
        staged.discard()                # no half-written file left behind (other ranks are aborted)
        raise
    # the chunks shared with the neighbours go to the rank holding their first row, which writes them
    t1 = time.perf_counter()
    got = dec.exchange(route_pieces(pieces, layout, starts, dec.size))
    try:
        if err is None and fd is not None:
            complete_pieces(fd, layout, [p for lst in got if lst for p in lst])
    except OSError as exc:
        err = exc
    finally:
        if fd is not None:
            os.close(fd)
    t_write += time.perf_counter() - t1
    t1 = time.perf_counter()
    # conservation: points against the selected columns, by global reductions
    zc = terrain.interpolate(terrain.dzdx, chunk["position"][:, 0], chunk["position"][:, 1]) if opts.vertical_velocity == "terrain" else None
    wz = ((chunk["velocity"][:, 0] * zc + chunk["velocity"][:, 1] *
           terrain.interpolate(terrain.dzdy, chunk["position"][:, 0], chunk["position"][:, 1]))
          if zc is not None else np.zeros(len(chunk)))
    mcol = chunk["mass"]
    fs = math.fsum
    tot = dec.allreduce_fields({
        "points_mass": fs(parts["m"]), "points_volume": fs(parts["v"]),
        "points_momentum": np.array([fs(parts["px"]), fs(parts["py"]), fs(parts["pz"])]),
        "columns_mass": mcol.sum(), "columns_volume": chunk["volume"].sum(),
        "columns_momentum": np.array([*(mcol @ chunk["velocity"]), float(mcol @ wz)]),
        "eq4_mass": fs(parts["e_m"]), "eq4_momentum": fs(parts["e_mv"]), "failed_ranks": 0.0 if err is None else 1.0})
    t_checks += time.perf_counter() - t1
    if tot["failed_ranks"] > 0:
        if dec.rank == 0:
            staged.discard()
        what = OutputError.from_os(err, output).message if err is not None else "cannot be written (see the other ranks)"
        raise OutputError(f"writing the 3D points failed on {int(tot['failed_ranks'])} rank(s): {what}", file=output,
                          fix="free space (or choose -o on another file system) and run the conversion again")
    rel = lambda a, b: abs(a - b) / abs(b) if b else abs(a - b)  # noqa: E731
    pm, cm = tot["points_momentum"], tot["columns_momentum"]
    mom_scale = max(abs(cm[0]), abs(cm[1]), abs(cm[2]), 1e-300)
    report = {
        "input": str(path), "columns_total": len(cols), "columns_converted": len(sub), "outside_region": outside,
        "dropped_nonfinite": dropped, "points": total, "ranks": dec.size,
        "points_per_column": {"min": int(counts.min()) if len(counts) else 0, "max": int(counts.max()) if len(counts) else 0,
                              "mean": float(counts.mean()) if len(counts) else 0.0},
        "totals_points": {"mass": tot["points_mass"], "volume": tot["points_volume"], "momentum": pm.tolist()},
        "totals_columns": {"mass": tot["columns_mass"], "volume": tot["columns_volume"], "momentum": cm.tolist()},
        "errors": {"mass": rel(tot["points_mass"], tot["columns_mass"]),
                   "volume": rel(tot["points_volume"], tot["columns_volume"]),
                   "momentum_x": abs(pm[0] - cm[0]) / mom_scale, "momentum_y": abs(pm[1] - cm[1]) / mom_scale,
                   "momentum_z": abs(pm[2] - cm[2]) / mom_scale},
        "options": {"spacing_z": opts.spacing_z, "placement": opts.placement,
                    "vertical_velocity": opts.vertical_velocity, "profile": opts.profile, "k0": opts.k0},
    }
    if eq4_exact is not None:
        report["eq4"] = {"e_m": float(np.sqrt(tot["eq4_mass"]) / tot["points_volume"]),
                         "e_mv": float(np.sqrt(tot["eq4_momentum"]) / tot["points_volume"])}
    # every rank has written its rows: rank 0 adds the report and renames the file into place
    t1 = time.perf_counter()
    dec.barrier()
    fail = None
    if dec.rank == 0:
        try:
            staged.finish({"report": json.dumps(report, default=float)})
        except OutputError as exc:
            fail = exc
    fail = dec.bcast(fail)
    if fail is not None:
        fail.collective = True
        raise fail
    t_write += time.perf_counter() - t1
    if keep:
        from ..io.particle_files import write_csv, write_json
        allp = dec.gather({f.name: buffers[f.name][:sum(bsizes)] for f in POINTS3D})   # one block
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
