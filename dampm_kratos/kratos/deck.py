"""Write a complete KRATOS MPMApplication deck from 3D material points, a DTM and a barrier.

:func:`write_deck` is the library entry point (``dampm kratos-deck`` calls it). The deck folder holds::

    ProjectParameters.json     explicit 3D MPM analysis, our processes, fixities, gravity
    materials.json             one entry per body sub-model-part (material id and density)
    body.mdpa                  one hexahedron per material point (a cube of its volume, centred on it)
    grid.mdpa                  terrain-following Element3D8N grid with node sub-model-parts
                               ground, barrier, walls_x, walls_y
    state/points.npy           per-point state in body-element order (id, position, velocity, mass,
                               volume, material, part), read by the set_material_point_state process
    state/grid.json, grid_ground.npy, *_nodes.npy, barrier_solid_elements.npy
    barrier.vtu                the barrier's surface (ParaView); barrier_solid.vtu its solid grid cells;
                               barrier.geojson its plan-view footprint
    manifest.json              inputs and their sha256, versions, options, totals, estimates, warnings,
                               and the sha256 of every deck file

Everything is deterministic: points sorted by (part, id), fixed-point numbers with a fixed number of
decimals in the .mdpa files, no dates. Coordinates in the .mdpa files are local (map x, y minus
``origin``, z unchanged); the state and every output the processes write are in map coordinates.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
from pathlib import Path

import numpy as np

from ..errors import InputError
from .grid import TerrainGrid

DECK_VERSION = 1
#: per-point state the processes read (80 bytes a point); local position = position - (origin_x, origin_y, 0)
STATE_DTYPE = np.dtype([("id", "i8"), ("position", "f8", 3), ("velocity", "f8", 3), ("mass", "f8"), ("volume", "f8"),
                        ("material", "i4"), ("part", "i4")])
DECK_FILES = ("ProjectParameters.json", "materials.json", "body.mdpa", "grid.mdpa", "state/points.npy",
              "state/grid.json", "state/grid_ground.npy", "state/ground_nodes.npy", "state/barrier_nodes.npy",
              "state/walls_x_nodes.npy", "state/walls_y_nodes.npy", "state/barrier_solid_elements.npy",
              "barrier.vtu", "barrier_solid.vtu", "barrier.geojson")


@dataclasses.dataclass
class DeckOptions:
    """Options of a deck (every one has a documented default; see docs/kratos.md).

    Attributes
    ----------
    cell : float, m
        Plan size of the grid cells (default: twice the median point size V^(1/3), 2 significant digits).
    cell_z : float, m
        Layer height (default: ``cell``).
    margin : float, m
        Added around the points and the barrier (default: 3 cells).
    region : (xmin, ymin, xmax, ymax), map m
        The 3D region (the grid's plan extent) instead of the points + barrier + margin.
    grid_height : float, m
        Height of the grid above the ground (default: the run-up estimate).
    runup_factor : float
        Safety factor of the run-up estimate ``(h + v²/2g)``.
    sides : 'open' | 'walls'
        Grid sides: open (material leaving is deleted and booked) or free-slip walls.
    ground : 'noslip' | 'slip'
        Bottom node layer: all components fixed, or only the vertical one (exact free slip on flat
        ground only).
    end_time, time_step, cfl, output_interval : s, s, -, s
    gravity : m/s2
    wave_speed : m/s
        Wave speed of the weakly compressible material (default ``max(10 v_ref, 10)``).
    rheology : dict
        ``{"model": ..., "mu":..., "tau_y":..., "viscosity":...}`` (default: the run's, recorded in the
        points' source file; water if none is recorded).
    law, parameters : str, dict
        A constitutive law and parameters for every material (overrides the mapping).
    materials : dict
        Per material id (or 'default'): ``{"law", "parameters"}`` or ``{"rheology", "mu", ...}``.
    remove_inside : bool
        Drop material points inside the barrier at the start (reported) instead of refusing.
    barrier_height, barrier_thickness, barrier_slope : float, m, m, degrees
        Override the attributes of a barrier file (or complete an L-shape spec).
    max_cells : int
        Refuse a grid of more cells (a run-up estimate from wrong speeds would otherwise fill the disk).
    check_kratos : bool
        Check the laws and parameters with the installed KRATOS (needs KRATOS).
    decimals : int
        Decimals of coordinates in the .mdpa files.
    """

    cell: float | None = None
    cell_z: float | None = None
    margin: float | None = None
    region: tuple | None = None
    grid_height: float | None = None
    runup_factor: float = 1.5
    sides: str = "open"
    ground: str = "noslip"
    end_time: float = 5.0
    time_step: float | None = None
    cfl: float = 0.3
    output_interval: float | None = None
    gravity: float = 9.81
    wave_speed: float | None = None
    rheology: dict | None = None
    law: str | None = None
    parameters: dict = dataclasses.field(default_factory=dict)
    materials: dict | None = None
    remove_inside: bool = False
    check_kratos: bool = True
    decimals: int = 6
    barrier_height: float | None = None
    barrier_thickness: float | None = None
    barrier_slope: float | None = None
    max_cells: int = 20_000_000

    def check(self):
        def pos(name, v, allow_none=True):
            if v is None and allow_none:
                return
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise InputError(f"{name} must be a positive number, got {v!r}", field=f"--{name.replace('_', '-')}")
        for name in ("cell", "cell_z", "grid_height", "time_step", "output_interval", "wave_speed",
                     "barrier_height", "barrier_thickness"):
            pos(name, getattr(self, name))
        pos("end_time", self.end_time, False)
        pos("cfl", self.cfl, False)
        pos("runup_factor", self.runup_factor, False)
        pos("gravity", self.gravity, False)
        if self.margin is not None and not (self.margin >= 0):
            raise InputError(f"margin must be >= 0, got {self.margin}", field="--margin")
        if self.sides not in ("open", "walls"):
            raise InputError(f"sides must be 'open' or 'walls', got {self.sides!r}", field="--sides")
        if self.ground not in ("noslip", "slip"):
            raise InputError(f"ground must be 'noslip' or 'slip', got {self.ground!r}", field="--ground")
        if self.cfl > 1:
            raise InputError(f"cfl must be <= 1, got {self.cfl}", field="--cfl")
        if self.region is not None and (len(self.region) != 4 or self.region[0] >= self.region[2]
                                        or self.region[1] >= self.region[3]):
            raise InputError(f"region must be xmin,ymin,xmax,ymax with min < max, got {self.region}", field="--region")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if d["region"] is not None:
            d["region"] = list(d["region"])
        return d


# --- inputs -------------------------------------------------------------------------------------

def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _sha256_arrays(parts) -> str:
    h = hashlib.sha256()
    for f in parts.schema:
        a = np.ascontiguousarray(parts[f.name])
        h.update(f.name.encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _shp_hash(path: Path) -> str:
    """sha256 over a Shapefile's .shp, .shx, .dbf, .prj (those present)."""
    h = hashlib.sha256()
    for suf in (".shp", ".shx", ".dbf", ".prj"):
        p = path.with_suffix(suf)
        if p.exists():
            h.update(suf.encode())
            h.update(sha256_file(p).encode())
    return h.hexdigest()


def rheology_of_points(parts) -> dict | None:
    """The rheology of the run the points came from: its config, or that of the recorded source file."""
    cfg = parts.attrs.get("config")
    if isinstance(cfg, dict) and isinstance(cfg.get("rheology"), dict):
        return dict(cfg["rheology"])
    src = parts.attrs.get("source")
    if src and not Path(src).exists() and parts.attrs.get("_file"):
        src = str(Path(parts.attrs["_file"]).parent / src)  # a path relative to the points file
    if src and Path(src).exists():
        try:
            from ..io.particle_files import open_h5, root_attrs
            with open_h5(src) as h5:
                a = root_attrs(h5)
            cfg = a.get("config")
            if isinstance(cfg, dict) and isinstance(cfg.get("rheology"), dict):
                return dict(cfg["rheology"])
        except (InputError, OSError):
            return None
    return None


def _check_points(parts, file=None):
    n = len(parts)
    if n == 0:
        raise InputError("the 3D particle set is empty", file=file, field="particles")
    for name in ("position", "velocity", "mass", "volume"):
        a = parts[name]
        bad = ~np.isfinite(a).reshape(n, -1).all(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(f"{int(bad.sum())} points have NaN or Inf {name} (first: id {int(parts['id'][k])})",
                             file=file, field=name, fix="convert again, or drop them (dampm convert --drop-nonfinite)")
    for name in ("mass", "volume"):
        bad = parts[name] <= 0
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(f"{int(bad.sum())} points have {name} <= 0 (first: id {int(parts['id'][k])})",
                             file=file, field=name, fix="every material point needs a positive mass and volume")
    ids = parts["id"]
    s = ids if bool(np.all(ids[1:] > ids[:-1])) else np.sort(ids)
    if n > 1 and not bool(np.all(s[1:] != s[:-1])):
        raise InputError("particle ids are not unique", file=file, field="id",
                         fix="regenerate the 3D points (dampm convert gives unique ids)")


def _round_sig(a, digits: int):
    """Round to ``digits`` significant digits (the density key of a body part)."""
    a = np.asarray(a, float)
    e = np.floor(np.log10(np.abs(a)))
    f = 10.0 ** (digits - 1 - e)
    return np.round(a * f) / f


def _nice(v: float) -> float:
    """Round to 2 significant digits."""
    if v <= 0:
        return v
    e = math.floor(math.log10(v))
    return round(v / 10 ** e, 1) * 10 ** e


# --- the deck ------------------------------------------------------------------------------------

def write_deck(points, terrain, barrier, out_dir, options: DeckOptions | None = None, *, crs=None,
               progress=None, timings: dict | None = None) -> dict:
    """Write a KRATOS deck (see the module docstring for its files).

    Parameters
    ----------
    points : ParticleSet of kind 'points3d', or path of its HDF5 file
    terrain : Terrain, or path of the DTM (GeoTIFF / ESRI ASCII grid)
    barrier : Barrier, a ``--barrier`` spec (vector file path or ``L:...``), or None (no barrier)
    out_dir : path
        The deck folder (created; a previous deck there is replaced, with its run/ results).
    options : DeckOptions
    crs : str or CRS, optional
        CRS of a DTM that declares none (default: the points' CRS).
    progress : callable(str), optional
    timings : dict, optional
        Filled with the wall time of each stage [s] (not written: the deck stays deterministic).

    Returns
    -------
    dict
        The manifest (also written to ``manifest.json``).
    """
    from .. import __version__
    from ..io.particle_files import read_h5
    from ..io.terrain import Terrain, parse_crs, read_terrain
    from .barrier import Barrier, parse_barrier_spec

    import time as _time
    say = progress or (lambda m: None)
    clock = {"t": _time.perf_counter()}
    tim = timings if timings is not None else {}

    def lap(name):
        now = _time.perf_counter()
        tim[name] = tim.get(name, 0.0) + now - clock["t"]
        clock["t"] = now

    opts = options or DeckOptions()
    opts.check()
    warnings_: list[str] = []
    inputs = {}

    # --- inputs
    if isinstance(points, (str, Path)):
        ppath = Path(points)
        parts = read_h5(ppath, kind="points3d")
        parts.attrs["_file"] = str(ppath)
        inputs["points"] = {"path": str(points), "sha256": sha256_file(ppath)}
    else:
        parts, ppath = points, None
        if parts.kind != "points3d":
            raise InputError(f"the particle set holds {parts.kind}, but 3D points are needed", field="points",
                             fix="convert the columns first: dampm convert IN --spacing-z R -o OUT.h5")
        inputs["points"] = {"path": None, "sha256": _sha256_arrays(parts)}
    _check_points(parts, ppath)
    if crs is None and parts.attrs.get("crs"):
        crs = parse_crs(parts.attrs["crs"], field="crs", file=ppath)
    if isinstance(terrain, (str, Path)):
        tpath = Path(terrain)
        terrain = read_terrain(tpath, crs=crs, nodata="outside")
        inputs["terrain"] = {"path": str(tpath), "sha256": sha256_file(tpath)}
    elif isinstance(terrain, Terrain):
        h = hashlib.sha256(np.ascontiguousarray(terrain.z).tobytes())
        h.update(repr((terrain.x0, terrain.y0, terrain.dx, terrain.dy)).encode())
        inputs["terrain"] = {"path": str(terrain.path) if terrain.path else None, "sha256": h.hexdigest()}
    else:
        raise InputError("terrain must be a Terrain or a DTM path", field="--dtm")
    pcrs_epsg = parts.attrs.get("crs_epsg")
    tcrs_epsg = terrain.crs.to_epsg() if terrain.crs is not None else None
    if pcrs_epsg and tcrs_epsg and int(pcrs_epsg) != int(tcrs_epsg):
        raise InputError(f"the points are in EPSG:{pcrs_epsg} but the DTM is in EPSG:{tcrs_epsg}", file=ppath,
                         field="crs", fix="give the DTM the points were made on (same CRS)")
    if barrier is not None and not isinstance(barrier, Barrier):
        bspec = str(barrier)
        barrier = parse_barrier_spec(bspec, crs=terrain.crs, height=opts.barrier_height,
                                     thickness=opts.barrier_thickness, slope=opts.barrier_slope)
        bp = Path(bspec)
        if bp.exists():
            inputs["barrier"] = {"path": bspec, "sha256": _shp_hash(bp) if bp.suffix.lower() == ".shp" else sha256_file(bp)}
        else:
            inputs["barrier"] = {"spec": bspec}
    elif barrier is not None:
        inputs["barrier"] = {"spec": barrier.source, "params": barrier.params}

    lap("read")

    def ground(x, y):
        x = np.asarray(x, float)
        y = np.broadcast_to(np.asarray(y, float), x.shape)
        flat = terrain.interpolate(terrain.z, np.ascontiguousarray(x.ravel()), np.ascontiguousarray(y.ravel()))
        return flat.reshape(x.shape)

    # --- sort points; sizes, speeds, thickness
    n0 = len(parts)
    order = slice(None) if bool(np.all(parts["id"][1:] > parts["id"][:-1])) else np.argsort(parts["id"], kind="stable")
    pos = parts["position"][order]
    vel = parts["velocity"][order]
    mass = parts["mass"][order]
    vol = parts["volume"][order]
    ids = parts["id"][order]
    mat = parts["material"][order]
    size = np.cbrt(vol)
    speed = np.linalg.norm(vel, axis=1)
    vmax = float(speed.max())
    zg_p = ground(pos[:, 0], pos[:, 1])
    fp_t = terrain.footprint
    outside_dtm = (pos[:, 0] < fp_t[0]) | (pos[:, 0] > fp_t[2]) | (pos[:, 1] < fp_t[1]) | (pos[:, 1] > fp_t[3])
    if outside_dtm.any():
        raise InputError(f"{int(outside_dtm.sum())} points lie outside the DTM {[round(v, 2) for v in fp_t]}",
                         field="--dtm", fix="give the DTM the points were made on")
    h_flow = float(np.max(pos[:, 2] - zg_p + 0.5 * size))
    if vmax > 100.0:
        warnings_.append(f"the points move at up to {vmax:.4g} m/s; speeds above 100 m/s are not physical for "
                         "mass flows (check the run the points came from)")
    g = opts.gravity
    runup_base = h_flow + vmax ** 2 / (2 * g)
    runup = opts.runup_factor * runup_base
    h = opts.cell or _nice(2.0 * float(np.median(size)))
    dz = opts.cell_z or h
    margin = opts.margin if opts.margin is not None else 3 * h

    # --- region
    xmin, ymin = pos[:, 0].min(), pos[:, 1].min()
    xmax, ymax = pos[:, 0].max(), pos[:, 1].max()
    bfp = barrier.footprint(ground) if barrier is not None else None
    if opts.region is not None:
        rx0, ry0, rx1, ry1 = (float(v) for v in opts.region)
        out = (pos[:, 0] < rx0) | (pos[:, 0] > rx1) | (pos[:, 1] < ry0) | (pos[:, 1] > ry1)
        if out.any():
            raise InputError(f"{int(out.sum())} of {n0} points lie outside the 3D region {list(opts.region)} "
                             f"(points span [{xmin:.2f}, {ymin:.2f}, {xmax:.2f}, {ymax:.2f}])", field="--region",
                             fix="enlarge the region, or leave it out (points + barrier + margin)")
        if bfp is not None:
            import shapely
            reg = shapely.box(rx0, ry0, rx1, ry1)
            if not reg.intersects(bfp):
                b = bfp.bounds
                raise InputError(f"the barrier lies outside the 3D region {list(opts.region)} (barrier bounds "
                                 f"[{b[0]:.2f}, {b[1]:.2f}, {b[2]:.2f}, {b[3]:.2f}])", field="--barrier",
                                 fix="place the barrier inside the region (same CRS as the DTM), or enlarge --region")
            if not reg.contains(bfp):
                warnings_.append("the barrier reaches beyond the 3D region; only its part inside the grid is modelled")
    else:
        rx0, ry0, rx1, ry1 = xmin - margin, ymin - margin, xmax + margin, ymax + margin
        if bfp is not None:
            b = bfp.bounds
            rx0, ry0 = min(rx0, b[0] - 2 * h), min(ry0, b[1] - 2 * h)
            rx1, ry1 = max(rx1, b[2] + 2 * h), max(ry1, b[3] + 2 * h)
    if bfp is not None:
        b = bfp.bounds
        if b[2] < fp_t[0] or b[0] > fp_t[2] or b[3] < fp_t[1] or b[1] > fp_t[3]:
            raise InputError(f"the barrier lies outside the DTM (barrier bounds [{b[0]:.2f}, {b[1]:.2f}, {b[2]:.2f}, "
                             f"{b[3]:.2f}], DTM {[round(v, 2) for v in fp_t]})", field="--barrier",
                             fix="check the barrier's CRS and coordinates (a .prj beside a Shapefile, a crs member in GeoJSON)")
    # clip to the DTM's node hull (where it is interpolated)
    hx0, hy0 = terrain.x0, terrain.y0
    hx1, hy1 = terrain.x0 + (terrain.nx - 1) * terrain.dx, terrain.y0 + (terrain.ny - 1) * terrain.dy
    clipped = rx0 < hx0 or ry0 < hy0 or rx1 > hx1 or ry1 > hy1
    rx0, ry0, rx1, ry1 = max(rx0, hx0), max(ry0, hy0), min(rx1, hx1), min(ry1, hy1)
    if clipped:
        warnings_.append("the grid was clipped to the DTM's extent")
    # shift the grid so that no point lies on a plane of grid nodes (KRATOS loses momentum of points
    # sitting exactly on element faces; lattices of points often line up with a round grid)
    sx = _plane_shift(pos[:, 0], rx0, h)
    sy = _plane_shift(pos[:, 1], ry0, h)
    rx0, ry0 = rx0 - sx * h, ry0 - sy * h
    if rx0 < hx0:
        rx0 += h
    if ry0 < hy0:
        ry0 += h
    origin = (float(math.floor(rx0)), float(math.floor(ry0)))
    nx = max(1, int(math.ceil((rx1 - rx0) / h - 1e-9)))
    ny = max(1, int(math.ceil((ry1 - ry0) / h - 1e-9)))
    if rx0 + nx * h > hx1 + 1e-9:
        nx -= 1
    if ry0 + ny * h > hy1 + 1e-9:
        ny -= 1
    x0l, y0l = rx0 - origin[0], ry0 - origin[1]

    # --- barrier nodes in plan, grid height
    px = origin[0] + x0l + h * np.arange(nx + 1)
    py = origin[1] + y0l + h * np.arange(ny + 1)
    PX, PY = np.meshgrid(px, py)
    zb = ground(PX, PY)
    if terrain.valid is not None and not terrain.valid.all():
        fx = np.clip(np.rint((PX - terrain.x0) / terrain.dx).astype(int), 0, terrain.nx - 1)
        fy = np.clip(np.rint((PY - terrain.y0) / terrain.dy).astype(int), 0, terrain.ny - 1)
        if not terrain.valid[fy, fx].all():
            raise InputError("the grid reaches nodata cells of the DTM", field="--dtm",
                             fix="give a smaller --region, or a DTM with data under the whole 3D region")
    # lower the ground locally where a point would sit below the grid's bilinear bottom face
    tmp = TerrainGrid(x0l, y0l, h, dz, nx, ny, 1, zb, origin)
    lx, ly = pos[:, 0] - origin[0], pos[:, 1] - origin[1]
    deficit = tmp.ground_at(lx, ly) - pos[:, 2] + 1e-3 * dz
    lowered = 0.0
    if (deficit > 0).any():
        ci = np.clip(np.floor((lx - x0l) / h).astype(int), 0, nx - 1)
        cj = np.clip(np.floor((ly - y0l) / h).astype(int), 0, ny - 1)
        cell_def = np.zeros((ny, nx))
        np.maximum.at(cell_def, (cj, ci), np.maximum(deficit, 0.0))
        node_def = np.zeros((ny + 1, nx + 1))
        for dj in (0, 1):
            for di in (0, 1):
                node_def[dj:dj + ny, di:di + nx] = np.maximum(node_def[dj:dj + ny, di:di + nx], cell_def)
        zb = zb - node_def
        lowered = float(node_def.max())
    if opts.grid_height is not None:
        height = float(opts.grid_height)
        if height < runup:
            warnings_.append(f"the grid is {height:.3g} m high but the estimated run-up is {runup:.3g} m "
                             f"(= {opts.runup_factor:g} x (h {h_flow:.3g} m + v^2/2g with v {vmax:.3g} m/s)); "
                             f"material may leave through the top")
        if height < h_flow:
            raise InputError(f"the grid height {height:.3g} m is below the material ({h_flow:.3g} m thick)",
                             field="--grid-height", fix=f"give at least {runup:.3g} m (the run-up estimate)")
    else:
        height = max(runup, h_flow + 2 * dz)
    nz = max(2, int(math.ceil(height / dz - 1e-9)))
    if nx * ny * nz > opts.max_cells:
        raise InputError(f"the grid would have {nx} x {ny} x {nz} = {nx * ny * nz:,} cells (plan cell {h:g} m, "
                         f"{height:.4g} m high: run-up estimate {runup:.4g} m from h {h_flow:.3g} m and v {vmax:.4g} m/s), "
                         f"more than max_cells {opts.max_cells:,}", field="--grid-height",
                         fix="give a coarser --cell, a smaller --region or a lower --grid-height "
                             "(and check the points' speeds)")
    grid = TerrainGrid(x0l, y0l, h, dz, nx, ny, nz, zb, origin)

    # --- fixed node sets
    k_ids = np.arange(nz + 1)
    I, J = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1))
    ground_nodes = np.sort(grid.node_id(I, J, 0).ravel())
    barrier_nodes = np.zeros(0, np.int64)
    solid_elements = np.zeros(0, np.int64)
    bar_info = None
    if barrier is not None:
        top = barrier.top(PX, PY, ground)  # (ny+1, nx+1)
        zk = zb[:, :, None] + dz * k_ids[None, None, :]
        fixed = zk <= top[:, :, None] + 1e-9
        jj, ii, kk = np.nonzero(fixed)
        barrier_nodes = np.sort(grid.node_id(ii, jj, kk))
        if not (kk >= 1).any():
            raise InputError("the barrier covers no grid node above the ground (it is lower than one layer "
                             f"{dz:g} m or thinner than the cell {h:g} m)", field="--barrier",
                             fix="use a finer grid (--cell) or a higher / thicker barrier")
        fixed_flat = np.zeros(grid.n_nodes + 1, bool)
        fixed_flat[barrier_nodes] = True
        conn = grid.connectivity()
        solid = fixed_flat[conn].all(axis=1)
        solid_elements = np.flatnonzero(solid).astype(np.int64) + 1
        col_h = np.where(fixed.any(axis=2), (fixed.sum(axis=2) - 1) * dz, 0.0)
        bar_info = barrier.describe(ground)
        tmin = barrier.min_thickness(ground)
        bar_info.update({"nodes_fixed": int(len(barrier_nodes)), "solid_elements": int(len(solid_elements)),
                         "effective_max_height": float(col_h.max()), "min_thickness": tmin})
        if tmin < 2 * h:
            warnings_.append(f"the barrier is {tmin:.3g} m thick, less than two grid cells ({2 * h:.3g} m): "
                             "material can leak between its nodes and crossings are not detected; use --cell "
                             f"{_nice(tmin / 2)} or less")
        if col_h.max() < barrier_max_height(barrier, ground) - dz - 1e-9 and col_h.max() < grid.height - dz:
            warnings_.append("the barrier is lower in the grid than its given height")
    walls_x = walls_y = np.zeros(0, np.int64)
    if opts.sides == "walls":
        Jw, Kw = np.meshgrid(np.arange(ny + 1), k_ids)
        walls_x = np.sort(np.concatenate([grid.node_id(0, Jw, Kw).ravel(), grid.node_id(nx, Jw, Kw).ravel()]))
        Iw, Kw = np.meshgrid(np.arange(nx + 1), k_ids)
        walls_y = np.sort(np.concatenate([grid.node_id(Iw, 0, Kw).ravel(), grid.node_id(Iw, ny, Kw).ravel()]))

    # --- points inside the barrier at the start
    removed = {"count": 0, "mass": 0.0, "ids": []}
    if barrier is not None:
        inside = np.zeros(n0, bool)
        bx0, by0, bx1, by1 = bfp.bounds
        cand = np.flatnonzero((pos[:, 0] >= bx0) & (pos[:, 0] <= bx1) & (pos[:, 1] >= by0) & (pos[:, 1] <= by1))
        if len(cand):
            ttop = barrier.top(pos[cand, 0], pos[cand, 1], ground)
            inside[cand] = pos[cand, 2] <= ttop
        ok_loc, el = grid.cell_index(np.column_stack([lx, ly, pos[:, 2]]))
        if len(solid_elements):
            is_solid = np.zeros(grid.n_elements, bool)
            is_solid[solid_elements - 1] = True
            inside |= ok_loc & is_solid[np.maximum(el, 0)]
        if inside.any():
            m_in = float(mass[inside].sum())
            if not opts.remove_inside:
                raise InputError(f"{int(inside.sum())} material points ({m_in:.6g} kg, {100 * m_in / mass.sum():.3g} % "
                                 f"of the mass) lie inside the barrier at the start (first ids "
                                 f"{ids[inside][:5].tolist()})", field="--barrier",
                                 fix="move the barrier, or pass --remove-inside to drop them (their mass is reported)")
            removed = {"count": int(inside.sum()), "mass": m_in, "ids": ids[inside][:1000].tolist()}
            keep = ~inside
            pos, vel, mass, vol, ids, mat = pos[keep], vel[keep], mass[keep], vol[keep], ids[keep], mat[keep]
            size, lx, ly = size[keep], lx[keep], ly[keep]
            warnings_.append(f"removed {removed['count']} points ({m_in:.6g} kg) inside the barrier")
    n = len(ids)
    if n == 0:
        raise InputError("no material point is left outside the barrier", field="--barrier")
    ok_loc, _ = grid.cell_index(np.column_stack([lx, ly, pos[:, 2]]))
    if not ok_loc.all():
        bad = ~ok_loc
        raise InputError(f"{int(bad.sum())} points lie outside the grid (first id {int(ids[bad][0])} at "
                         f"{pos[bad][0].round(3).tolist()})", field="--grid-height",
                         fix="give a higher --grid-height, or a larger --region")

    lap("grid_and_barrier")
    # --- materials and body parts (material id, density)
    dens = mass / vol
    dkey = _round_sig(dens, 10)
    if bool(np.all(mat == mat[0])) and bool(np.all(dkey == dkey[0])):
        ukeys = np.rec.fromarrays([mat[:1], dkey[:1]], names="m,d")
        part = np.zeros(n, np.int64)
    else:
        keys = np.rec.fromarrays([mat, dkey], names="m,d")
        ukeys, part = np.unique(keys, return_inverse=True)
        part = part.reshape(-1)
    if len(ukeys) > 256:
        raise InputError(f"the points have {len(ukeys)} distinct (material, density) pairs; at most 256 body "
                         "parts are written", field="mass", fix="give points of a few densities")
    given = {k: v for k, v in (opts.rheology or {}).items() if v is not None}
    if "model" in given:
        rheo, rheo_src = given, "options"
    else:
        rec = rheology_of_points(parts)
        if rec is not None:
            rheo, rheo_src = {**rec, **given}, "points' source run" + (" with options" if given else "")
        else:
            rheo, rheo_src = {"model": "water", **given}, "default (no rheology recorded with the points)"
            if not (opts.law or opts.materials):
                warnings_.append("no rheology recorded with the points: water (DispNewtonianFluid3DLaw) is used; "
                                 "pass --rheology to choose")
    v_ref = max(vmax, math.sqrt(2 * g * h_flow))
    c_default = opts.wave_speed or max(10.0 * v_ref, 10.0)
    from .materials import apply_override, check_material, default_material
    part_info = []
    c_max = 0.0
    for k, key in enumerate(ukeys):
        sel = part == k
        mid = int(key["m"])
        rho = float(mass[sel].sum() / vol[sel].sum())
        user = (opts.materials or {}).get(str(mid)) or (opts.materials or {}).get("default")
        r = dict(rheo)
        if user and ("rheology" in user or any(q in user for q in ("mu", "tau_y", "viscosity"))):
            r = {"model": user.get("rheology", r.get("model"))}
            r.update({q: user[q] for q in ("mu", "tau_y", "viscosity") if q in user})
        spec = default_material(r, rho, c_default)
        override = None
        if user and ("law" in user or "parameters" in user):
            override = {"law": user.get("law"), "parameters": user.get("parameters") or {}}
        elif opts.law or opts.parameters:
            override = {"law": opts.law, "parameters": opts.parameters}
        spec = apply_override(spec, override)
        if opts.check_kratos:
            check_material(spec, rho, field="--law" if override else "--rheology")
        from .materials import wave_speed
        c = wave_speed(spec, rho) or c_default
        c_max = max(c_max, c)
        same_mat = sum(1 for kk in ukeys if int(kk["m"]) == mid)
        name = f"material_{mid}" if same_mat == 1 else f"material_{mid}_{sum(1 for kk in ukeys[:k] if int(kk['m']) == mid)}"
        part_info.append({"name": name, "properties_id": k + 1, "material": mid, "density": rho,
                          "count": int(sel.sum()), "mass": float(mass[sel].sum()), "volume": float(vol[sel].sum()),
                          "wave_speed": c, **spec.to_dict()})
    if len(ukeys) > 1:  # ids are sorted: a stable sort by part gives (part, id) order
        order = np.argsort(part, kind="stable")
        pos, vel, mass, vol, ids, mat = pos[order], vel[order], mass[order], vol[order], ids[order], mat[order]
        size, part = size[order], part[order]

    lap("materials")
    # --- time
    hmin = min(h, dz)
    dt_stable = opts.cfl * hmin / (c_max + v_ref)
    dt = opts.time_step or float(f"{dt_stable:.3g}")
    if opts.time_step and opts.time_step > dt_stable / opts.cfl:
        warnings_.append(f"time step {opts.time_step:g} s exceeds the explicit stability limit "
                         f"{dt_stable / opts.cfl:.3g} s (h {hmin:g} m / (c {c_max:.3g} + v {v_ref:.3g} m/s))")
    out_int = opts.output_interval or opts.end_time / 20
    v_check = max(2 * v_ref, 1.0)
    check_every = max(1, int(0.5 * h / (v_check * dt)))
    steps = int(math.ceil(opts.end_time / dt - 1e-9))

    # --- write
    out_dir = Path(out_dir)
    _prepare_folder(out_dir)
    (out_dir / "state").mkdir(parents=True, exist_ok=True)
    src_names = {k: (Path(v["path"]).name if v.get("path") else k) for k, v in inputs.items()}
    header = (f"// generated by dampm-kratos {__version__} from "
              + ", ".join(f"{src_names[k]} (sha256 {v.get('sha256', 'n/a')[:16]})" for k, v in inputs.items() if v.get("sha256"))
              + " \u2014 do not edit\n"
              + f"// coordinates: x, y local (map minus origin {origin[0]:.1f}, {origin[1]:.1f}), z elevation [m]\n")
    say(f"writing the body: {n} points in {len(part_info)} part(s)")
    hashes = {"body.mdpa": _write_body(out_dir / "body.mdpa", header, pos, origin, size, part, part_info, opts.decimals)}
    say(f"writing the grid: {nx} x {ny} x {nz} cells of {h:g} x {h:g} x {dz:g} m")
    node_sets = {"ground": ground_nodes, "barrier": barrier_nodes, "walls_x": walls_x, "walls_y": walls_y}
    lap("body_mdpa")
    hashes["grid.mdpa"] = _write_grid(out_dir / "grid.mdpa", header, grid, node_sets, opts.decimals)
    mats = {"properties": [{"model_part_name": f"Initial_MPM_Material.{p['name']}", "properties_id": p["properties_id"],
                            "Material": {"constitutive_law": {"name": p["law"]},
                                         "Variables": {"DENSITY": p["density"], "MATERIAL_POINTS_PER_ELEMENT": 1,
                                                       **p["parameters"]},
                                         "Tables": {}}} for p in part_info]}
    lap("grid_mdpa")
    _write_json(out_dir / "materials.json", mats)
    state = np.zeros(n, STATE_DTYPE)
    state["id"], state["position"], state["velocity"] = ids, pos, vel
    state["mass"], state["volume"] = mass, vol
    state["material"], state["part"] = mat, part
    hashes["state/points.npy"] = _save_npy(out_dir / "state" / "points.npy", state)
    del state
    hashes["state/grid_ground.npy"] = _save_npy(out_dir / "state" / "grid_ground.npy", grid.zb)
    _write_json(out_dir / "state" / "grid.json", grid.to_dict())
    for name, arr in node_sets.items():
        hashes[f"state/{name}_nodes.npy"] = _save_npy(out_dir / "state" / f"{name}_nodes.npy", arr.astype(np.int64))
    hashes["state/barrier_solid_elements.npy"] = _save_npy(out_dir / "state" / "barrier_solid_elements.npy",
                                                           solid_elements)
    constrained = {"ground": [opts.ground == "noslip", opts.ground == "noslip", True], "barrier": [True, True, True],
                   "walls_x": [True, False, False], "walls_y": [False, True, False]}
    active_sets = [s for s in ("barrier", "walls_x", "walls_y", "ground") if len(node_sets[s])]
    params = _project_parameters(opts, dt, out_int, check_every, active_sets, constrained, g)
    _write_json(out_dir / "ProjectParameters.json", params)
    lap("state")
    _write_barrier_files(out_dir, barrier, ground, grid, solid_elements, terrain.crs, h)
    lap("barrier_files")

    from .compat import versions
    tot_mom = (mass @ vel).tolist()
    manifest = {
        "format": "dampm-kratos", "kind": "kratos-deck", "deck_version": DECK_VERSION,
        "generated_by": {"package": "dampm-kratos", "version": __version__, "kratos": versions()},
        "inputs": inputs,
        "options": opts.to_dict(),
        "crs": f"EPSG:{tcrs_epsg}" if tcrs_epsg else (terrain.crs.to_wkt() if terrain.crs else None),
        "origin": list(origin),
        "totals": {"count": n, "total_mass": float(mass.sum()), "total_volume": float(vol.sum()),
                   "momentum": tot_mom, "centroid": ((mass @ pos) / mass.sum()).tolist()},
        "input_totals": {"count": n0, "total_mass": float(parts["mass"].sum())},
        "removed_inside_barrier": removed,
        "rheology": {"value": rheo, "source": rheo_src},
        "parts": part_info,
        "grid": {"cell": h, "cell_z": dz, "nx": nx, "ny": ny, "nz": nz, "height": grid.height,
                 "bounds": list(grid.bounds_map), "nodes": grid.n_nodes, "elements": grid.n_elements,
                 "sides": opts.sides, "ground": opts.ground, "ground_lowered_max": lowered,
                 "fixed_nodes": {k: int(len(v)) for k, v in node_sets.items()},
                 "runup": {"estimate": runup, "thickness": h_flow, "speed": vmax, "gravity": g,
                           "factor": opts.runup_factor, "formula": "factor * (h + v^2 / (2 g))",
                           "grid_height_given": opts.grid_height}},
        "barrier": bar_info,
        "time": {"end_time": opts.end_time, "time_step": dt, "stable_time_step": dt_stable, "cfl": opts.cfl,
                 "wave_speed": c_max, "reference_speed": v_ref, "output_interval": out_int,
                 "check_every": check_every, "steps": steps},
        "estimates": {"seconds_per_step_1_thread": 10e-6 * n + 5e-6 * grid.n_elements,
                      "seconds_total_1_thread": steps * (10e-6 * n + 5e-6 * grid.n_elements),
                      "basis": "about 10 us per material point and 5 us per grid cell per explicit step (one thread)"},
        "warnings": warnings_,
    }
    manifest["files"] = {f: hashes[f] if f in hashes else sha256_file(out_dir / f) for f in DECK_FILES
                         if (out_dir / f).exists()}
    _write_json(out_dir / "manifest.json", manifest)
    lap("manifest")
    tim["total"] = sum(v for k, v in tim.items() if k != "total")
    for w in warnings_:
        say(f"warning: {w}")
    return manifest


def _plane_shift(x, x0, h, tries: int = 16) -> float:
    """Fraction of a cell to shift the grid planes by so that the points stay farthest from them
    (deterministic: the first best of a golden-ratio sequence of shifts)."""
    best, best_d = 0.0, -1.0
    sample = x[:: max(1, len(x) // 200_000)]
    for k in range(tries):
        s = (k * 0.6180339887498949) % 1.0
        f = ((sample - (x0 - s * h)) / h) % 1.0
        d = float(np.minimum(f, 1.0 - f).min()) if len(f) else 1.0
        if d > best_d + 1e-12:
            best, best_d = s, d
        if d > 0.05:
            break
    return best


def barrier_max_height(barrier, ground) -> float:
    return max(p.max_height(ground) for p in barrier.parts)


def _prepare_folder(out_dir: Path):
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError("the deck path exists and is not a folder", file=out_dir, field="-o")
        entries = [p for p in out_dir.iterdir()]
        if entries and not (out_dir / "manifest.json").exists():
            raise InputError("the folder exists, is not empty and holds no deck", file=out_dir, field="-o",
                             fix="give a new or empty folder (a previous deck there is replaced)")
        for name in ("run", "state"):
            if (out_dir / name).exists():
                shutil.rmtree(out_dir / name)
    out_dir.mkdir(parents=True, exist_ok=True)


def _write_json(path: Path, obj):
    from ..io.atomic import write_text
    write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"cannot write {type(o).__name__} to JSON")


class _HashedFile:
    """A binary file that feeds every write to sha256 (so the manifest needs no second read)."""

    def __init__(self, fh):
        self.fh = fh
        self.h = hashlib.sha256()

    def write(self, b):
        self.h.update(b)
        return self.fh.write(b)

    def hexdigest(self) -> str:
        return self.h.hexdigest()


def _write_hashed(path, writer) -> str:
    """Write a file atomically through ``writer(hashed_file)``; returns its sha256."""
    from ..io.atomic import atomic_path
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        hf = _HashedFile(fh)
        writer(hf)
    return hf.hexdigest()


def _save_npy(path, arr) -> str:
    return _write_hashed(path, lambda f: np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False))


def _write_body(path, header, pos, origin, size, part, part_info, decimals) -> str:
    from .textfmt import write_cube_elements, write_cube_nodes, write_int_rows
    n = len(pos)
    loc = np.empty((n, 3))
    loc[:, 0] = pos[:, 0] - origin[0]
    loc[:, 1] = pos[:, 1] - origin[1]
    loc[:, 2] = pos[:, 2]

    def write(fh):
        fh.write(header.encode())
        fh.write(f"// body: {n} material points, one hexahedron each (a cube of the point's volume centred on it)\n".encode())
        fh.write(b"\nBegin ModelPartData\nEnd ModelPartData\n\n")
        for p in part_info:
            fh.write(f"Begin Properties {p['properties_id']}\nEnd Properties\n".encode())
        fh.write(b"\nBegin Nodes\n")
        write_cube_nodes(fh, loc, 0.5 * size, decimals, first_id=1)
        fh.write(b"End Nodes\n\nBegin Elements MPMUpdatedLagrangian3D8N\n")
        write_cube_elements(fh, part + 1, first_id=1, first_node=1)
        fh.write(b"End Elements\n")
        for k, p in enumerate(part_info):
            fh.write(f"\nBegin SubModelPart {p['name']}\n  Begin SubModelPartNodes\n  End SubModelPartNodes\n"
                     f"  Begin SubModelPartElements\n".encode())
            sel = np.arange(1, n + 1) if len(part_info) == 1 else np.flatnonzero(part == k) + 1
            write_int_rows(fh, sel.reshape(-1, 1))
            fh.write(b"  End SubModelPartElements\nEnd SubModelPart\n")
    return _write_hashed(path, write)


def _write_grid(path, header, grid: TerrainGrid, node_sets: dict, decimals) -> str:
    from .textfmt import write_float_rows, write_int_rows
    coords = grid.node_coordinates()
    conn = grid.connectivity()
    elem = np.empty((grid.n_elements, 10), np.int64)
    elem[:, 0] = np.arange(1, grid.n_elements + 1)
    elem[:, 1] = 0
    elem[:, 2:] = conn

    def write(fh):
        fh.write(header.encode())
        fh.write(f"// background grid: {grid.nx} x {grid.ny} x {grid.nz} terrain-following hexahedra, plan cell "
                 f"{grid.h:g} m, layer {grid.dz:g} m; node sub-model-parts: {', '.join(node_sets)}\n".encode())
        fh.write(b"\nBegin ModelPartData\nEnd ModelPartData\n\nBegin Properties 0\nEnd Properties\n\nBegin Nodes\n")
        write_float_rows(fh, np.arange(1, grid.n_nodes + 1), coords, decimals)
        fh.write(b"End Nodes\n\nBegin Elements Element3D8N\n")
        write_int_rows(fh, elem)
        fh.write(b"End Elements\n")
        for name, ids in node_sets.items():
            fh.write(f"\nBegin SubModelPart {name}\n  Begin SubModelPartNodes\n".encode())
            if len(ids):
                write_int_rows(fh, np.asarray(ids, np.int64).reshape(-1, 1))
            fh.write(b"  End SubModelPartNodes\nEnd SubModelPart\n")
    return _write_hashed(path, write)


def _project_parameters(opts, dt, out_int, check_every, active_sets, constrained, g) -> dict:
    P = "dampm_kratos.kratos.processes."
    fix = []
    for s in active_sets:
        c = constrained[s]
        fix.append({"python_module": "assign_vector_variable_process", "kratos_module": "KratosMultiphysics",
                    "Parameters": {"model_part_name": f"Background_Grid.{s}", "variable_name": "DISPLACEMENT",
                                   "constrained": c, "value": [0.0 if x else None for x in c],
                                   "interval": [0.0, "End"]}})
    node_sets = [{"name": s, "nodes_file": f"state/{s}_nodes.npy", "constrained": constrained[s]} for s in active_sets]
    return {
        "problem_data": {"problem_name": "dampm_impact", "parallel_type": "OpenMP", "echo_level": 0,
                         "start_time": 0.0, "end_time": opts.end_time},
        "solver_settings": {
            "solver_type": "Dynamic", "time_integration_method": "explicit", "analysis_type": "linear",
            "scheme_type": "central_difference", "compressible": True, "model_part_name": "MPM_Material",
            "domain_size": 3, "echo_level": 0,
            "model_import_settings": {"input_type": "mdpa", "input_filename": "body"},
            "grid_model_import_settings": {"input_type": "mdpa", "input_filename": "grid"},
            "material_import_settings": {"materials_filename": "materials.json"},
            "time_stepping": {"time_step": dt}},
        "processes": {
            "constraints_process_list": fix,
            "gravity": [{"python_module": "assign_gravity_to_material_point_process",
                         "kratos_module": "KratosMultiphysics.MPMApplication",
                         "Parameters": {"model_part_name": "MPM_Material", "modulus": g, "direction": [0.0, 0.0, -1.0]}}],
            "list_other_processes": [
                {"python_module": P + "set_material_point_state",
                 "Parameters": {"model_part_name": "MPM_Material", "state_file": "state/points.npy"}},
                {"python_module": P + "impact_force",
                 "Parameters": {"model_part_name": "MPM_Material", "node_sets": node_sets,
                                "gravity": [0.0, 0.0, -g], "output_file": "run/force.csv",
                                "summary_file": "run/force_summary.json"}},
                {"python_module": P + "point_output",
                 "Parameters": {"model_part_name": "MPM_Material", "output_folder": "run/points",
                                "output_interval": out_int, "check_every": check_every,
                                "summary_file": "run/points_summary.json"}}]},
        "output_processes": {},
    }


def _write_barrier_files(out_dir: Path, barrier, ground, grid: TerrainGrid, solid_elements, crs, h):
    import meshio
    from ..io.atomic import atomic_path
    origin = np.array([grid.origin[0], grid.origin[1], 0.0])
    if barrier is not None:
        from .barrier import surface_mesh
        pts, tris = surface_mesh(barrier, ground, max(h / 2, barrier.footprint(ground).length / 500))
    else:
        pts, tris = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    with atomic_path(out_dir / "barrier.vtu", suffix=".vtu") as tmp:
        meshio.write(tmp, meshio.Mesh(np.round(pts, 6), [("triangle", tris)]), file_format="vtu", binary=True)
    coords = grid.node_coordinates()
    conn = grid.connectivity()[solid_elements - 1] if len(solid_elements) else np.zeros((0, 8), np.int64)
    used, inv = np.unique(conn, return_inverse=True)
    cpts = coords[used - 1] + origin if len(used) else np.zeros((0, 3))
    with atomic_path(out_dir / "barrier_solid.vtu", suffix=".vtu") as tmp:
        meshio.write(tmp, meshio.Mesh(np.round(cpts, 6), [("hexahedron", inv.reshape(-1, 8))]), file_format="vtu",
                     binary=True)
    from ..io.vector import write_geojson
    geoms = [barrier.footprint(ground)] if barrier is not None else []
    write_geojson(out_dir / "barrier.geojson", geoms, crs=crs,
                  properties=[{"source": barrier.source}] if barrier is not None else None)
