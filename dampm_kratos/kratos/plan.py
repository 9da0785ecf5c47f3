"""The pure plan of a KRATOS deck: grid, barrier, boundary conditions, materials and time step.

:func:`plan_deck` turns the 3D points, the terrain, the barrier and the options into a :class:`DeckPlan`
without touching the disk (so every decision can be tested in memory); :mod:`.writers` writes a plan as
the deck's files. :func:`~dampm_kratos.kratos.deck.write_deck` does both.

The decisions, in order (docs/kratos.md states them for users):

1. **Frame**: the grid is rotated in plan so that the barrier's longest segment (leg 1 of an L) runs
   along a grid axis, local +x downstream; an L's legs are perpendicular, so both align. Segments that
   no rotation aligns are warned about: their faces are staircases of nodes with contact along the true
   normal.
2. **Node lines**: piecewise uniform, close to the plan cell, with node planes exactly on the 3D
   region's edges, on the barrier's impacted and back faces and on the free ends of its walls.
3. **Layers**: graded from ``depth / layers_in_flow`` at the ground (the incoming flow resolved) to
   ``cell_z``, with a node layer exactly at the barrier's crest height.
4. **Boundaries**: the ground and the barrier's faces as contact along their true normals (friction of
   the runout's rheology on the ground), or fixed (no slip); the grid's lateral faces open or walls,
   never a wall on a face the flow enters through.
5. **Materials** (the deck's own material models, or KRATOS laws), **time step**, **filter window**.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from .grid import TerrainGrid
from .options import DeckOptions, parse_sides

#: a segment is aligned with the grid when its direction is within this angle of a grid axis [rad]
ALIGN_TOL = 1e-3
#: steepest ground slope on which frictionless contact is not worth a warning [deg]
SLIP_WARN_SLOPE = 5.0
#: per-step cost of a deck's explicit step on one thread, KRATOS's own work plus this deck's material
#: model, contact and accounting: t = a N + b C + c N C (N points, C grid cells; KRATOS's per-point work
#: grows with the grid), fitted over benchmarks/bench_kratos.py's runs (benchmarks/RESULTS.md, "KRATOS
#: explicit steps", residuals within 7 %)
COST_PER_POINT = 6.4e-6
COST_PER_CELL = 0.35e-6
COST_PER_POINT_CELL = 5.4e-10


@dataclasses.dataclass
class DeckPlan:
    """Everything a deck holds, decided; the writers only format it.

    Attributes
    ----------
    options : DeckOptions
    inputs : dict
        Inputs with their sha256 (or spec) for the manifest and the file headers.
    terrain : Terrain
    barrier : Barrier or None
    grid : TerrainGrid
    origin : (float, float), map m
    fixed_sets : list of dict
        KRATOS fixities: ``name`` (grid sub-model-part), ``kind`` (barrier | ground | walls), ``nodes``
        (ids), ``constrained`` ([bool]*3, local frame), ``segment`` (barrier segment per node or None).
    contact : dict of name -> dict
        Contact sets (processes/contact.py): ``kind``, ``nodes``, ``normal`` (local), ``mu``, ``xi``,
        ``tau``, ``area``, ``segment``, ``level``.
    segments : list of dict
        Barrier segments: name, length, normal (local frame, toward the impacted side), map geometry.
    columns : ndarray of int8, shape (ny, nx), or None
        Plan cells: 1 the band upstream of the barrier's impacted faces, 2 behind it, 3 around its ends.
    solid_elements : ndarray of int64
        Ids of the grid elements inside the barrier.
    points : dict of name -> ndarray
        The material points in body-element order: id, position (map, m), velocity (map, m/s), mass,
        volume, material, size, part, stress (map, Pa).
    parts : list of dict
        One body sub-model-part per (material, density): name, properties_id, law, parameters, model.
    materials3d : dict or None
        The deck material model per body part (None: KRATOS laws).
    time : dict
    force : dict
        Filter window, wave speed, reference height of the force summary.
    manifest_parts : dict
    warnings : list of str
    """

    options: DeckOptions
    inputs: dict
    terrain: object
    barrier: object
    grid: TerrainGrid
    origin: tuple
    fixed_sets: list
    contact: dict
    segments: list
    columns: object
    solid_elements: np.ndarray
    points: dict
    parts: list
    materials3d: object
    time: dict
    force: dict
    manifest_parts: dict
    warnings: list
    scheme: str = "central_difference"

    def ground(self, x, y):
        """DTM elevation at map points (bilinear), same shape as ``x``."""
        return terrain_ground(self.terrain, x, y)

    @property
    def n_points(self) -> int:
        return len(self.points["id"])

    @property
    def node_sets(self) -> dict:
        """Node sub-model-parts of the grid: the fixed sets, by name."""
        return {s["name"]: s["nodes"] for s in self.fixed_sets}


def terrain_ground(terrain, x, y):
    """DTM elevation at map points ``x, y`` (bilinear), same shape as ``x``."""
    x = np.asarray(x, float)
    y = np.broadcast_to(np.asarray(y, float), x.shape)
    flat = terrain.interpolate(terrain.z, np.ascontiguousarray(x.ravel()), np.ascontiguousarray(y.ravel()))
    return flat.reshape(x.shape)


def _rot(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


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


def check_points(parts, file=None):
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

def plan_deck(parts, terrain, barrier, opts: DeckOptions, *, inputs: dict, ppath=None) -> DeckPlan:
    """Decide the deck: frame, grid, barrier, boundaries, materials, time step (see the module docstring).

    Parameters
    ----------
    parts : ParticleSet of kind 'points3d' (checked by :func:`check_points`)
    terrain : Terrain
    barrier : Barrier or None
    opts : DeckOptions (checked)
    inputs : dict
        The inputs' provenance (for the manifest).
    ppath : path, optional
        The points file (for error messages).

    Returns
    -------
    DeckPlan
    """
    if not hasattr(opts, "sides_spec"):
        opts.check()
    W: list[str] = []
    g = opts.gravity
    tcrs_epsg = terrain.crs.to_epsg() if terrain.crs is not None else None

    def ground(x, y):
        return terrain_ground(terrain, x, y)

    P = _sorted_points(parts)
    n0 = len(P["id"])
    _check_inside_dtm(P, terrain)
    raw_terrain, smooth_window = terrain, None
    if opts.ground_smoothing:
        # the grid's ground from the smoothed DTM, the points moved with it (kratos/ground_smoothing.py);
        # from here on `terrain` (and `ground`) is the deck's ground. Smoothed only where the grid can
        # reach (the inputs' box grown by the margin and two cells, both at most ~1.5 x as wide once the
        # grid is turned); the grid's nodes are checked against it below
        from . import ground_smoothing
        smooth_window = _smoothing_window(P, barrier, opts, terrain)
        terrain = ground_smoothing.smoothed_terrain(raw_terrain, opts.ground_smoothing, smooth_window)
        P["position"], P["velocity"] = ground_smoothing.to_smoothed_frame(P["position"], P["velocity"],
                                                                            raw_terrain, terrain)
    flow = _flow_stats(P, ground, g, W)
    h = opts.cell or _nice(2.0 * float(np.median(P["size"])))
    dz_max = opts.cell_z or h
    margin = opts.margin if opts.margin is not None else 3 * h

    # --- frame: the grid aligned with the barrier
    from .barrier import barrier_segments
    segs = barrier_segments(barrier) if barrier is not None else []
    bfp = barrier.footprint(ground) if barrier is not None else None
    if bfp is not None:
        b = bfp.bounds
        fp_t = terrain.footprint
        if b[2] < fp_t[0] or b[0] > fp_t[2] or b[3] < fp_t[1] or b[1] > fp_t[3]:
            raise InputError(f"the barrier lies outside the DTM (barrier bounds [{b[0]:.2f}, {b[1]:.2f}, {b[2]:.2f}, "
                             f"{b[3]:.2f}], DTM {[round(v, 2) for v in fp_t]})", field="--barrier",
                             fix="check the barrier's CRS and coordinates (a .prj beside a Shapefile, a crs member in GeoJSON)")
    theta = _frame_angle(segs, opts, flow)
    xy_all = P["position"][:, :2]
    if bfp is not None:
        xy_all = np.vstack([xy_all, _footprint_xy(bfp)])
    if opts.region is not None:
        r = opts.region
        xy_all = np.vstack([xy_all, [[r[0], r[1]], [r[2], r[3]]]])
    origin = (float(math.floor(xy_all[:, 0].min())), float(math.floor(xy_all[:, 1].min())))
    R = _rot(theta)

    def to_local(xy):
        return (np.asarray(xy, float) - origin) @ R

    def to_map(xy):
        return np.asarray(xy, float) @ R.T + origin

    lp = to_local(P["position"][:, :2])
    _segments_in_frame(segs, to_local, theta, flow, h, W)

    # --- region (local rectangle) and node lines
    lo, hi, region_exact = _region(lp, segs, bfp, to_local, opts, margin, h, barrier, W)
    lo, hi = _clip_to_dtm(lo, hi, terrain, to_map, h, region_exact, W)
    xs, ys = _node_lines(lo, hi, segs, h, region_exact)
    nx, ny = len(xs) - 1, len(ys) - 1
    lp, nudged = _nudge_off_planes(lp, xs, ys, h)

    # --- layers
    heights = sorted({round(float(p.height), 9) for p in (barrier.parts if barrier is not None else [])
                      if p.height is not None})
    runup = opts.runup_factor * (flow["h_flow"] + flow["vmax"] ** 2 / (2 * g))
    if opts.grid_height is not None:
        height = float(opts.grid_height)
        if height < runup:
            W.append(f"the grid is {height:.3g} m high but the estimated run-up is {runup:.3g} m "
                     f"(= {opts.runup_factor:g} x (h {flow['h_flow']:.3g} m + v^2/2g with v {flow['vmax']:.3g} m/s)); "
                     f"material may leave through the top")
        if height < flow["h_flow"]:
            raise InputError(f"the grid height {height:.3g} m is below the material ({flow['h_flow']:.3g} m thick)",
                             field="--grid-height", fix=f"give at least {runup:.3g} m (the run-up estimate)")
    else:
        crest = max(p.max_height(ground) for p in barrier.parts) if barrier is not None else 0.0
        height = max(runup, flow["h_flow"] + 2 * dz_max, crest + dz_max)
    levels, dz_min = _levels(flow["h_in"], heights, height, dz_max, opts)
    nz = len(levels) - 1
    in_flow = int(np.sum(levels[1:] <= flow["h_in"] + 1e-9))
    if in_flow < max(2, opts.layers_in_flow if opts.layers_in_flow else 2):
        W.append(f"the incoming flow ({flow['h_in']:.3g} m deep) spans only {in_flow} node layer(s) of the grid "
                 f"(bottom layer {dz_min:.3g} m); its depth is not resolved near the barrier: use "
                 f"--layers-in-flow 4 or a finer --cell-z")
    if nx * ny * nz > opts.max_cells:
        raise InputError(f"the grid would have {nx} x {ny} x {nz} = {nx * ny * nz:,} cells (plan cell {h:g} m, "
                         f"{height:.4g} m high: run-up estimate {runup:.4g} m from h {flow['h_flow']:.3g} m and v "
                         f"{flow['vmax']:.4g} m/s), more than max_cells {opts.max_cells:,}", field="--grid-height",
                         fix="give a coarser --cell, a smaller --region or a lower --grid-height "
                             "(and check the points' speeds)")

    # --- ground under the node columns
    LX, LY = np.meshgrid(xs, ys)
    MXY = to_map(np.stack([LX, LY], axis=-1))
    PX, PY = MXY[..., 0], MXY[..., 1]
    if smooth_window is not None:
        from . import ground_smoothing
        if not ground_smoothing.window_holds(terrain, smooth_window, PX, PY):
            # the grid reaches beyond the smoothed window: the whole raster (the same values inside it)
            smooth_window = None
            terrain = ground_smoothing.smoothed_terrain(raw_terrain, opts.ground_smoothing)
    zb = ground(PX, PY)
    if terrain.valid is not None and not terrain.valid.all():
        fx = np.clip(np.rint((PX - terrain.x0) / terrain.dx).astype(int), 0, terrain.nx - 1)
        fy = np.clip(np.rint((PY - terrain.y0) / terrain.dy).astype(int), 0, terrain.ny - 1)
        if not terrain.valid[fy, fx].all():
            raise InputError("the grid reaches nodata cells of the DTM", field="--dtm",
                             fix="give a smaller --region, or a DTM with data under the whole 3D region")
    tmp = TerrainGrid(xs[0], ys[0], h, levels[1], nx, ny, 1, zb, origin, None, theta, xs, ys)
    pz = P["position"][:, 2]
    deficit = tmp.ground_at(lp[:, 0], lp[:, 1]) - pz + 1e-3 * dz_min
    lowered = 0.0
    if (deficit > 0).any():
        ci, cj = tmp.column_of(lp[:, 0], lp[:, 1])
        cell_def = np.zeros((ny, nx))
        np.maximum.at(cell_def, (cj, ci), np.maximum(deficit, 0.0))
        node_def = np.zeros((ny + 1, nx + 1))
        for dj in (0, 1):
            for di in (0, 1):
                node_def[dj:dj + ny, di:di + nx] = np.maximum(node_def[dj:dj + ny, di:di + nx], cell_def)
        zb = zb - node_def
        lowered = float(node_def.max())
    grid = TerrainGrid(float(xs[0]), float(ys[0]), h, float(levels[1]), nx, ny, nz, zb, origin, levels, theta, xs, ys)
    plocal = np.column_stack([lp, pz])

    # --- barrier: solid nodes, faces, contact normals, segments
    bar = _barrier_nodes(barrier, segs, grid, PX, PY, ground, opts, W)
    solid_elements = bar["solid_elements"]
    bar_info = bar["info"]

    # --- points inside the barrier at the start
    removed = {"count": 0, "mass": 0.0, "ids": []}
    keep = np.ones(n0, bool)
    ok_loc, el = grid.cell_index(plocal)              # each point's grid element (once: 0.17 s per 10^6)
    if barrier is not None:
        inside = np.zeros(n0, bool)
        pos = P["position"]
        bx0, by0, bx1, by1 = bfp.bounds
        cand = np.flatnonzero((pos[:, 0] >= bx0) & (pos[:, 0] <= bx1) & (pos[:, 1] >= by0) & (pos[:, 1] <= by1))
        if len(cand):
            ttop = barrier.top(pos[cand, 0], pos[cand, 1], ground)
            inside[cand] = pos[cand, 2] <= ttop
        if len(solid_elements):
            is_solid = np.zeros(grid.n_elements, bool)
            is_solid[solid_elements - 1] = True
            inside |= ok_loc & is_solid[np.maximum(el, 0)]
        if inside.any():
            m_in = float(P["mass"][inside].sum())
            if not opts.remove_inside:
                raise InputError(f"{int(inside.sum())} material points ({m_in:.6g} kg, {100 * m_in / P['mass'].sum():.3g} % "
                                 f"of the mass) lie inside the barrier at the start (first ids "
                                 f"{P['id'][inside][:5].tolist()})", field="--barrier",
                                 fix="move the barrier, or pass --remove-inside to drop them (their mass is reported)")
            removed = {"count": int(inside.sum()), "mass": m_in, "ids": P["id"][inside][:1000].tolist()}
            keep = ~inside
            W.append(f"removed {removed['count']} points ({m_in:.6g} kg) inside the barrier")
    if not keep.all():
        P = {k: v[keep] for k, v in P.items()}
        plocal = plocal[keep]
        ok_loc = ok_loc[keep]
    n = len(P["id"])
    if n == 0:
        raise InputError("no material point is left outside the barrier", field="--barrier")
    if not ok_loc.all():
        bad = ~ok_loc
        raise InputError(f"{int(bad.sum())} points lie outside the grid (first id {int(P['id'][bad][0])} at "
                         f"{P['position'][bad][0].round(3).tolist()})", field="--grid-height",
                         fix="give a higher --grid-height, or a larger --region")

    # --- lateral faces
    walls = _walls(grid, plocal, P, flow, opts, R)

    # --- materials and body parts (material id, density)
    mat = P["material"]
    dens = P["mass"] / P["volume"]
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
    rheo, rheo_src = _rheology(parts, opts, W)
    v_ref = flow["v_ref"]
    c_default = opts.wave_speed or max(10.0 * v_ref, 10.0)
    part_info, models, c_max = _materials(ukeys, part, P, rheo, opts, c_default, W)
    if len(ukeys) > 1:  # ids are sorted: a stable sort by part gives (part, id) order
        order = np.argsort(part, kind="stable")
        P = {k: v[order] for k, v in P.items()}
        part = part[order]
        plocal = plocal[order]
    P["part"] = part

    # --- time
    hmin = min(grid.h_min, dz_min)
    dt_stable = opts.cfl * hmin / (c_max + v_ref)
    dt = opts.time_step or float(f"{dt_stable:.3g}")
    if opts.time_step and opts.time_step > dt_stable / opts.cfl:
        W.append(f"time step {opts.time_step:g} s exceeds the explicit stability limit "
                 f"{dt_stable / opts.cfl:.3g} s (h {hmin:g} m / (c {c_max:.3g} + v {v_ref:.3g} m/s))")
    if models is not None:
        from .processes.materials3d import viscous_eta_max
        for k, cfg in models.items():
            if cfg["model"] == "viscoplastic":
                cfg["eta_max"] = viscous_eta_max(part_info[k]["density"], hmin, dt)
                part_info[k]["notes"] = part_info[k].get("notes", []) + [
                    f"largest effective viscosity {cfg['eta_max']:.4g} Pa s (explicit viscous limit): below the yield "
                    f"stress the material creeps at about tau / {cfg['eta_max']:.3g} Pa s"]
            if cfg["model"] == "fluid" and cfg["viscosity"] > 0.5 * viscous_eta_max(part_info[k]["density"], hmin, dt):
                W.append(f"the viscosity {cfg['viscosity']:g} Pa s of part {k} is above the explicit viscous limit")
    out_int = opts.output_interval or opts.end_time / 20
    v_check = max(2 * v_ref, 1.0)
    check_every = max(1, int(0.5 * hmin / (v_check * dt)))
    steps = int(math.ceil(opts.end_time / dt - 1e-9))

    # --- ground
    fixed, contact = [], {}
    if models is None:
        # KRATOS's own laws update the stress inside Predict, from the grid velocity before the contact can
        # constrain it: their ground and barrier are KRATOS fixities (every component), as KRATOS offers
        if opts.ground != "noslip" or (barrier is not None and opts.barrier_contact != "noslip"):
            W.append("with KRATOS's constitutive laws the ground and the barrier are fixed in every component (no "
                     "slip, no contact): KRATOS updates their stress before the deck's contact can act; the "
                     "deck's own material models (the default) have contact along the true normals")
        opts = dataclasses.replace(opts, ground="noslip", barrier_contact="noslip")
        opts.sides_spec = parse_sides(opts.sides)
        bar = _barrier_nodes(barrier, segs, grid, PX, PY, ground, opts, [])
        solid_elements, bar_info = bar["solid_elements"], bar["info"]
    if len(bar["fixed_nodes"]):
        fixed.append({"name": "barrier", "kind": "barrier", "nodes": bar["fixed_nodes"], "constrained": [True] * 3,
                      "segment": bar["fixed_segment"]})
    if bar["contact"] is not None:
        contact["barrier"] = bar["contact"]
    for w in walls["sets"]:
        fixed.append(w)
    ground_info = _ground(grid, opts, rheo, bar["fixed_nodes"], contact, fixed, W, depth=flow["h_in"])
    ground_info["smoothing"] = None
    if opts.ground_smoothing:
        from . import ground_smoothing
        foot = tuple(_footprint_xy(bfp).T) if bfp is not None else None
        ground_info["smoothing"] = ground_smoothing.summary(raw_terrain, terrain, opts.ground_smoothing, PX, PY,
                                                             P["position"][:, :2], foot)

    # --- the barrier's flow classes
    columns = _column_classes(grid, segs, barrier, to_map, h, ground) if segs else None

    # --- the force filter: three quarter-wave periods of the column the impact piles up against the face
    h_stag = flow["h_in"] + flow["v_mean"] ** 2 / (2 * g)
    h_ref = min(bar_info["modelled_height_max"], h_stag) if bar_info else h_stag
    from .processes.force_summary import acoustic_period
    T_ac = acoustic_period(h_ref, c_max)
    window = max(3.0 * T_ac, opts.filter_window or 0.0)
    if opts.filter_window is not None and opts.filter_window < 3.0 * T_ac:
        W.append(f"the filter window {opts.filter_window:g} s is shorter than three acoustic periods "
                 f"(3 x 4 h / c = {3 * T_ac:.3g} s with h {h_ref:.3g} m, c {c_max:.4g} m/s); {window:.3g} s is used")
    force = {"window": window, "wave_speed": c_max, "reference_height": h_ref, "acoustic_period": T_ac}

    points = {"id": P["id"], "position": P["position"], "velocity": P["velocity"], "mass": P["mass"],
              "volume": P["volume"], "material": P["material"], "size": P["size"], "part": part,
              "stress": P["stress"], "compaction": P["compaction"]}
    time_ = {"end_time": opts.end_time, "time_step": dt, "stable_time_step": dt_stable, "cfl": opts.cfl,
             "wave_speed": c_max, "reference_speed": v_ref, "output_interval": out_int,
             "check_every": check_every, "steps": steps}
    mass, vel, pos, vol = P["mass"], P["velocity"], P["position"], P["volume"]
    cost_step = COST_PER_POINT * n + COST_PER_CELL * grid.n_elements + COST_PER_POINT_CELL * n * grid.n_elements
    manifest_parts = {
        "crs": f"EPSG:{tcrs_epsg}" if tcrs_epsg else (terrain.crs.to_wkt() if terrain.crs else None),
        "totals": {"count": n, "total_mass": float(mass.sum()), "total_volume": float(vol.sum()),
                   "momentum": (mass @ vel).tolist(), "centroid": ((mass @ pos) / mass.sum()).tolist()},
        "input_totals": {"count": n0, "total_mass": float(parts["mass"].sum())},
        "removed_inside_barrier": removed,
        "rheology": {"value": rheo, "source": rheo_src},
        "grid": {"cell": h, "cell_z": dz_max, "nx": nx, "ny": ny, "nz": nz, "height": grid.height,
                 "angle_deg": math.degrees(theta), "origin": list(origin),
                 "plan_cells": {"min": float(min(grid.hx.min(), grid.hy.min())),
                                "max": float(max(grid.hx.max(), grid.hy.max()))},
                 "layers": {"bottom": float(grid.layer[0]), "top": float(grid.layer[-1]),
                            "in_incoming_flow": in_flow, "incoming_depth": flow["h_in"],
                            "graded": not grid.uniform, "levels": [float(v) for v in levels]},
                 "bounds": list(grid.bounds_map), "corners": grid.corners_map.tolist(),
                 "nodes": grid.n_nodes, "elements": grid.n_elements,
                 "region_exact": region_exact, "points_nudged_off_node_planes": nudged,
                 "sides": walls["info"], "ground": ground_info, "ground_lowered_max": lowered,
                 "fixed_nodes": {s["name"]: int(len(s["nodes"])) for s in fixed},
                 "contact_nodes": {k: int(len(v["nodes"])) for k, v in contact.items()},
                 "runup": {"estimate": runup, "thickness": flow["h_flow"], "speed": flow["vmax"], "gravity": g,
                           "factor": opts.runup_factor, "formula": "factor * (h + v^2 / (2 g))",
                           "grid_height_given": opts.grid_height}},
        "barrier": bar_info,
        "force": force,
        "material_model": "dampm" if models is not None else "kratos",
        "estimates": {"seconds_per_step_1_thread": cost_step, "seconds_total_1_thread": steps * cost_step,
                      "basis": f"{COST_PER_POINT * 1e6:g} us per material point, {COST_PER_CELL * 1e6:g} us per "
                               f"grid cell and {COST_PER_POINT_CELL * 1e9:g} ns per point and cell per explicit step on "
                               "one thread, KRATOS and the deck's processes together (measured, benchmarks/RESULTS.md)"},
    }
    return DeckPlan(options=opts, inputs=inputs, terrain=terrain, barrier=barrier, grid=grid, origin=origin,
                    fixed_sets=fixed, contact=contact, segments=[_segment_out(s) for s in segs], columns=columns,
                    solid_elements=solid_elements, points=points, parts=part_info, materials3d=models,
                    time=time_, force=force, manifest_parts=manifest_parts, warnings=W)


# --- stages -------------------------------------------------------------------------------------------

def _footprint_xy(fp) -> np.ndarray:
    """The outer rings' vertices (n, 2) of a footprint polygon or multipolygon (map m)."""
    return np.vstack([np.asarray(g.exterior.coords)[:, :2] for g in getattr(fp, "geoms", [fp])])


def _smoothing_window(P, barrier, opts, terrain):
    """Map rectangle that holds every node the grid can have: the points, the barrier's footprint and
    the region, grown by the margin (default 3 cells) and two cells, each times 1.5 (a turned grid's box
    is at most sqrt(2) wider), and four DTM nodes."""
    xy = [P["position"][:, :2]]
    if barrier is not None:
        fp = barrier.footprint(lambda x, y: terrain_ground(terrain, x, y))
        xy.append(np.asarray(fp.bounds, float).reshape(2, 2))
    if opts.region is not None:
        xy.append(np.asarray(opts.region, float).reshape(2, 2))
    xy = np.vstack(xy)
    h = opts.cell or 2.0 * float(np.median(P["size"])) * 2.0
    margin = opts.margin if opts.margin is not None else 3 * h
    grow = 1.5 * (margin + 2 * h) + 4 * max(terrain.dx, terrain.dy)
    lo, hi = xy.min(axis=0) - grow, xy.max(axis=0) + grow
    if opts.region is not None:
        ext = 1.5 * float(np.max(np.ptp(np.asarray(opts.region, float).reshape(2, 2), axis=0)))
        lo, hi = np.minimum(lo, xy.min(axis=0) - ext), np.maximum(hi, xy.max(axis=0) + ext)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def _sorted_points(parts) -> dict:
    ids = parts["id"]
    order = slice(None) if bool(np.all(ids[1:] > ids[:-1])) else np.argsort(ids, kind="stable")
    P = {k: np.array(parts[k][order]) for k in ("id", "position", "velocity", "mass", "volume", "material")}
    names = [f.name for f in parts.schema]
    P["stress"] = np.array(parts["stress"][order]) if "stress" in names else np.zeros((len(P["id"]), 6))
    P["column"] = np.array(parts["column"][order]) if "column" in names else np.full(len(P["id"]), -1, np.int64)
    P["compaction"] = np.array(parts["compaction"][order]) if "compaction" in names else np.zeros(len(P["id"]))
    P["size"] = np.cbrt(P["volume"])
    return P


def _check_inside_dtm(P, terrain):
    pos = P["position"]
    fp = terrain.footprint
    out = (pos[:, 0] < fp[0]) | (pos[:, 0] > fp[2]) | (pos[:, 1] < fp[1]) | (pos[:, 1] > fp[3])
    if out.any():
        raise InputError(f"{int(out.sum())} points lie outside the DTM {[round(v, 2) for v in fp]}",
                         field="--dtm", fix="give the DTM the points were made on")


def _flow_stats(P, ground, g, W) -> dict:
    """Thickness, speeds and direction of the material handed over."""
    pos, vel, mass = P["position"], P["velocity"], P["mass"]
    zg = ground(pos[:, 0], pos[:, 1])
    top = pos[:, 2] - zg + 0.5 * P["size"]
    h_flow = float(top.max())
    col = P["column"]
    if (col >= 0).all():
        uc, inv = np.unique(col, return_inverse=True)
        th = np.zeros(len(uc))
        np.maximum.at(th, inv, top)
        cm = np.bincount(inv, weights=mass)
    else:
        th, cm = top, mass
    o = np.argsort(th)
    cum = np.cumsum(cm[o]) / cm.sum()
    h_in = float(th[o][min(len(o) - 1, int(np.searchsorted(cum, 0.9)))])
    speed = np.linalg.norm(vel, axis=1)
    vmax = float(speed.max())
    if vmax > 100.0:
        W.append(f"the points move at up to {vmax:.4g} m/s; speeds above 100 m/s are not physical for "
                 "mass flows (check the run the points came from)")
    v_mean = float((mass @ speed) / mass.sum())
    mean = (mass @ vel[:, :2]) / mass.sum()
    mn = float(np.hypot(*mean))
    direction = (mean / mn) if mn > 0.05 * max(vmax, 1e-9) and mn > 0.01 else None   # at rest: no flow direction
    return {"h_flow": h_flow, "h_in": h_in, "vmax": vmax, "v_mean": v_mean, "v_ref": max(vmax, math.sqrt(2 * g * h_flow)),
            "direction": direction, "centroid": (mass @ pos[:, :2]) / mass.sum()}


def _frame_angle(segs, opts, flow) -> float:
    """Rotation of the grid [rad]: the longest segment (leg 1 of an L) along local y, local +x downstream."""
    if opts.grid_angle is not None:
        return math.radians(opts.grid_angle)
    if not segs:
        return 0.0
    s = segs[0] if segs[0]["name"].endswith("leg 1") else max(segs, key=lambda q: q["length"])
    p0, p1 = np.asarray(s["p0"]), np.asarray(s["p1"])
    phi = math.atan2(*(p1 - p0)[::-1])
    theta = phi - 0.5 * math.pi
    d = flow["direction"]
    if d is None:
        mid = 0.5 * (p0 + p1)
        d = mid - flow["centroid"]
    if math.cos(theta) * d[0] + math.sin(theta) * d[1] < 0:
        theta += math.pi
    theta = math.atan2(math.sin(theta), math.cos(theta))
    if abs(theta) < 1e-12:
        theta = 0.0
    return theta


def _segments_in_frame(segs, to_local, theta, flow, h, W):
    """Local geometry of each segment: alignment, impacted-side normal, face planes."""
    not_aligned = []
    for s in segs:
        p0, p1 = np.asarray(s["p0"]), np.asarray(s["p1"])
        d = (p1 - p0) / s["length"]
        perp = np.array([-d[1], d[0]])
        if s["kind"] == "edge":
            n = np.array([d[1], -d[0]])  # outward of a counter-clockwise ring
        else:
            fd = flow["direction"]
            if fd is not None and abs(perp @ fd) > 1e-6:
                n = -np.sign(perp @ fd) * perp
            else:
                side = perp @ (flow["centroid"] - 0.5 * (p0 + p1))
                n = perp if side >= 0 else -perp
        s["normal_map"] = n
        c, si = math.cos(theta), math.sin(theta)
        nl = np.array([c * n[0] + si * n[1], -si * n[0] + c * n[1]])
        s["normal_local"] = nl
        q0, q1 = to_local(p0), to_local(p1)
        s["p0l"], s["p1l"] = q0, q1
        ang = math.atan2(q1[1] - q0[1], q1[0] - q0[0]) % (0.5 * math.pi)
        s["aligned"] = bool(min(ang, 0.5 * math.pi - ang) < ALIGN_TOL)
        s["vertical"] = s["slope"] >= 90.0 - 1e-9
        if s["aligned"]:
            axis = 0 if abs(nl[0]) > abs(nl[1]) else 1          # the normal's axis
            s["axis"] = axis
            sgn = 1.0 if nl[axis] > 0 else -1.0
            cpos = float(q0[axis])
            t = s["thickness"]
            if s["kind"] == "edge":
                s["face"], s["back"] = cpos, None
            elif s["vertical"]:
                s["face"] = cpos + sgn * 0.5 * t
                s["back"] = cpos - sgn * 0.5 * t if t >= 0.5 * h else s["face"] - sgn * h
            else:
                s["face"] = s["back"] = None
            s["along"] = (float(min(q0[1 - axis], q1[1 - axis])), float(max(q0[1 - axis], q1[1 - axis])))
        else:
            not_aligned.append(s)
    if not_aligned:
        W.append(f"{len(not_aligned)} of {len(segs)} barrier segments are not aligned with the grid (rotated "
                 f"{math.degrees(theta):.4g} deg): " + ", ".join(f"{s['name']} at "
                 f"{math.degrees(math.atan2(s['p1'][1] - s['p0'][1], s['p1'][0] - s['p0'][0])):.1f} deg"
                 for s in not_aligned[:6]) + "; their faces are staircases of grid nodes with contact along the true "
                 "normal (the modelled face lies up to one cell from the requested one). KRATOS's implicit "
                 "apply_mpm_slip_boundary_process would follow them exactly at about 0.3 s per step")


def _region(lp, segs, bfp, to_local, opts, margin, h, barrier, W):
    """Local rectangle of the grid: the 3D region, or the points and the barrier plus the margin."""
    if opts.region is not None:
        rx0, ry0, rx1, ry1 = (float(v) for v in opts.region)
        corners = to_local(np.array([[rx0, ry0], [rx1, ry0], [rx1, ry1], [rx0, ry1]]))
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        # aligned when every rotated corner lies on the bounding rectangle's edges in both axes (a grid
        # turned by a multiple of 90 degrees covers the region exactly, whichever corner comes first)
        on_edge = (np.abs(corners - lo) < 1e-6) | (np.abs(corners - hi) < 1e-6)
        exact = bool(on_edge.all())
        if not exact:
            W.append("the 3D region is not aligned with the grid (rotated to the barrier): the grid covers the "
                     "region's rotated bounding rectangle")
        out = (lp[:, 0] < lo[0] - 1e-9) | (lp[:, 0] > hi[0] + 1e-9) | (lp[:, 1] < lo[1] - 1e-9) | (lp[:, 1] > hi[1] + 1e-9)
        if out.any():
            raise InputError(f"{int(out.sum())} of {len(lp)} points lie outside the 3D region {list(opts.region)}",
                             field="--region", fix="enlarge the region, or leave it out (points + barrier + margin)")
        if bfp is not None:
            import shapely
            reg = shapely.box(*opts.region)
            if not reg.intersects(bfp):
                b = bfp.bounds
                raise InputError(f"the barrier lies outside the 3D region {list(opts.region)} (barrier bounds "
                                 f"[{b[0]:.2f}, {b[1]:.2f}, {b[2]:.2f}, {b[3]:.2f}])", field="--barrier",
                                 fix="place the barrier inside the region (same CRS as the DTM), or enlarge --region")
            if not reg.contains(bfp):
                W.append("the barrier reaches beyond the 3D region; only its part inside the grid is modelled")
        return lo, hi, exact
    lo, hi = lp.min(axis=0) - margin, lp.max(axis=0) + margin
    if bfp is not None:
        bl = to_local(_footprint_xy(bfp))
        lo = np.minimum(lo, bl.min(axis=0) - 2 * h)
        hi = np.maximum(hi, bl.max(axis=0) + 2 * h)
    return lo, hi, False


def _clip_to_dtm(lo, hi, terrain, to_map, h, exact, W):
    """Shrink the rectangle, edge by edge, until its corners lie on the DTM's node hull."""
    hx0, hy0 = terrain.x0, terrain.y0
    hx1, hy1 = terrain.x0 + (terrain.nx - 1) * terrain.dx, terrain.y0 + (terrain.ny - 1) * terrain.dy
    lo, hi = np.array(lo, float), np.array(hi, float)

    def bad_edges():
        c = to_map(np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]))
        o = (c[:, 0] < hx0 - 1e-6) | (c[:, 0] > hx1 + 1e-6) | (c[:, 1] < hy0 - 1e-6) | (c[:, 1] > hy1 + 1e-6)
        return o

    clipped = False
    for _ in range(100000):
        o = bad_edges()
        if not o.any():
            break
        clipped = True
        step = 0.25 * h
        # corners 0..3: (lo,lo) (hi,lo) (hi,hi) (lo,hi): move the edges touching outside corners
        if o[0] or o[3]:
            lo[0] += step
        if o[1] or o[2]:
            hi[0] -= step
        if o[0] or o[1]:
            lo[1] += step
        if o[2] or o[3]:
            hi[1] -= step
        if hi[0] - lo[0] < h or hi[1] - lo[1] < h:
            raise InputError("the 3D region lies outside the DTM", field="--region",
                             fix="give a region over the DTM (same CRS)")
    if clipped:
        W.append("the grid was clipped to the DTM's extent" + (" (the 3D region's edges moved)" if exact else ""))
    return lo, hi


def _node_lines(lo, hi, segs, h, exact):
    """Piecewise-uniform node lines with planes on the region's edges and the barrier's faces."""
    planes = ([], [])
    for a in (0, 1):
        planes[a].append((float(lo[a]), 4 if exact else 0))
        planes[a].append((float(hi[a]), 4 if exact else 0))
    for s in segs:
        if not s.get("aligned"):
            continue
        a = s["axis"]
        if s.get("face") is not None:
            planes[a].append((s["face"], 3))
        if s.get("back") is not None:
            planes[a].append((s["back"], 2))
        b = 1 - a
        if s.get("free0") or s.get("free1"):
            q0, q1 = s["p0l"][b], s["p1l"][b]
            if s.get("free0"):
                planes[b].append((float(q0), 1))
            if s.get("free1"):
                planes[b].append((float(q1), 1))
    out = []
    for a in (0, 1):
        pl = sorted((c, p) for c, p in planes[a] if lo[a] - 1e-9 <= c <= hi[a] + 1e-9)
        kept = []
        for c, p in pl:
            if kept and c - kept[-1][0] < 0.45 * h:
                if p > kept[-1][1]:
                    kept[-1] = (c, p)
                continue
            kept.append((c, p))
        if kept[0][0] > lo[a] + 1e-9:
            kept.insert(0, (float(lo[a]), 0))
        if kept[-1][0] < hi[a] - 1e-9:
            kept.append((float(hi[a]), 0))
        lines = [kept[0][0]]
        for (c0, _), (c1, _) in zip(kept[:-1], kept[1:]):
            m = max(1, int(round((c1 - c0) / h)))
            lines.extend(list(c0 + (c1 - c0) * np.arange(1, m + 1) / m))
        out.append(np.asarray(lines, float))
    return out[0], out[1]


def _nudge_off_planes(lp, xs, ys, h):
    """Move points that sit exactly on a vertical node plane by a millionth of a cell (KRATOS loses
    momentum of points on element faces); returns the points and how many moved."""
    lp = lp.copy()
    moved = 0
    for a, lines in ((0, xs), (1, ys)):
        k = np.clip(np.searchsorted(lines, lp[:, a]), 1, len(lines) - 1)
        d0, d1 = lp[:, a] - lines[k - 1], lines[k] - lp[:, a]
        tol = 1e-7 * h
        on = (np.abs(d0) < tol) | (np.abs(d1) < tol)
        if on.any():
            inward = np.where(lp[on, a] >= lines[-1] - tol, -1.0, 1.0)
            lp[on, a] += inward * 2e-6 * h
            moved += int(on.sum())
    return lp, moved


def _levels(h_in, heights, height, dz_max, opts):
    """Heights of the node layers above the ground: ``layers_in_flow`` layers of ``h_in / layers_in_flow``
    over the incoming depth, then growing by ``layer_growth`` to ``dz_max``, with a layer exactly at every
    barrier height (the layers below it scaled to meet it); returns (levels, bottom layer)."""
    L = opts.layers_in_flow
    dz_min = min(dz_max, h_in / L) if L else dz_max
    r = opts.layer_growth if L else 1.0
    sp = []
    z, dz = 0.0, dz_min
    while z < height - 1e-9:
        sp.append(dz)
        z += dz
        if z >= h_in - 1e-9 or not L:     # uniform over the incoming depth, then growing
            dz = min(dz_max, dz * r)
    lv = np.concatenate([[0.0], np.cumsum(sp)])
    # index of the last level that is fixed: the top of the incoming flow's layers, then snapped crests
    last = min(L, len(lv) - 1) if L and h_in < height else 0
    for H in sorted(heights):
        if not (lv[last] + 1e-9 < H < lv[-1] - 1e-9):
            continue
        k = max(int(np.argmin(np.abs(lv - H))), last + 1)
        seg = np.diff(lv[last:k + 1]) * (H - lv[last]) / (lv[k] - lv[last])
        lv = np.concatenate([lv[:last + 1], lv[last] + np.cumsum(seg), lv[k + 1:] - lv[k] + H])
        lv[k] = H
        last = k
    return lv, float(lv[1])


def _barrier_nodes(barrier, segs, grid, PX, PY, ground, opts, W) -> dict:
    """Solid nodes of the barrier, its faces with contact normals and segments, and the manifest info."""
    empty = np.zeros(0, np.int64)
    res = {"solid_nodes": empty, "fixed_nodes": empty, "fixed_segment": None, "contact": None,
           "solid_elements": empty, "info": None}
    if barrier is None:
        return res
    import shapely
    nx, ny, nz = grid.nx, grid.ny, grid.nz
    hab = np.full(PX.shape, -np.inf)
    for p in barrier.parts:
        hab = np.maximum(hab, p.solid_height(PX, PY, ground))
    lv = grid.levels
    solid = lv[None, None, :] <= hab[:, :, None] + 1e-7 * np.maximum(1.0, np.abs(np.where(np.isfinite(hab), hab, 0.0)))[:, :, None]
    solid &= np.isfinite(hab)[:, :, None]
    jj, ii, kk = np.nonzero(solid)
    if not (kk >= 1).any():
        raise InputError("the barrier covers no grid node above the ground (it is lower than one layer "
                         f"{grid.dz:g} m or thinner than the cell {grid.h_min:g} m)", field="--barrier",
                         fix="use a finer grid (--cell) or a higher / thicker barrier")
    node_ids = grid.node_id(ii, jj, kk)
    order = np.argsort(node_ids)
    ii, jj, kk, node_ids = ii[order], jj[order], kk[order], node_ids[order]
    # faces: a solid node with a non-solid neighbour beside (side) or above (top)
    pad = np.zeros((ny + 3, nx + 3, nz + 2), bool)
    pad[1:-1, 1:-1, :-1] = solid
    side = (~pad[jj + 1, ii, kk]) | (~pad[jj + 1, ii + 2, kk]) | (~pad[jj, ii + 1, kk]) | (~pad[jj + 2, ii + 1, kk])
    top = ~pad[jj + 1, ii + 1, kk + 1]
    face = side | top
    # plan position of every solid node (map), its nearest segment and the side normal
    mx, my = PX[jj, ii], PY[jj, ii]
    pts = shapely.points(mx, my)
    seg_lines = [shapely.LineString([s_["p0"], s_["p1"]]) for s_ in segs]
    dist = np.stack([shapely.distance(L, pts) for L in seg_lines], axis=1) if seg_lines else np.zeros((len(mx), 0))
    nearest = np.argmin(dist, axis=1)
    n_side = np.zeros((len(mx), 3))
    for k, s_ in enumerate(segs):
        sel = nearest == k
        if not sel.any():
            continue
        part = barrier.parts[s_["part"]]
        if s_["kind"] == "edge":
            e = np.broadcast_to(s_["normal_map"], (int(sel.sum()), 2)).copy()
        else:
            L = seg_lines[k]
            q = shapely.line_interpolate_point(L, shapely.line_locate_point(L, pts[sel]))
            e = np.column_stack([mx[sel] - shapely.get_x(q), my[sel] - shapely.get_y(q)])
            en = np.linalg.norm(e, axis=1)
            tiny = en < 1e-6
            e[tiny] = s_["normal_map"]
            e /= np.linalg.norm(e, axis=1)[:, None]
        if part.vertical:
            n3 = np.column_stack([e, np.zeros(len(e))])
        else:
            a = math.radians(part.slope)
            n3 = np.column_stack([e * math.sin(a), np.full(len(e), math.cos(a))])
        n_side[sel] = n3
    # the crest follows the ground (a height above it): its normal is the ground's at the node (map frame)
    gn = grid.vector_to_map(grid.ground_normals().reshape(ny + 1, nx + 1, 3)[jj, ii])
    nrm = np.where(side[:, None], n_side, 0.0) + np.where(top[:, None], gn, 0.0)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1), 1e-300)[:, None]
    nrm_local = grid.vector_to_local(nrm)
    fixed_flat = np.zeros(grid.n_nodes + 1, bool)
    fixed_flat[node_ids] = True
    conn = grid.connectivity()
    solid_el = np.flatnonzero(fixed_flat[conn].all(axis=1)).astype(np.int64) + 1
    res["solid_nodes"] = node_ids
    res["solid_elements"] = solid_el
    if opts.barrier_contact == "noslip":
        res["fixed_nodes"] = node_ids
        res["fixed_segment"] = nearest.astype(np.int64)
    else:
        res["fixed_nodes"] = node_ids[~face]
        res["fixed_segment"] = nearest[~face].astype(np.int64)
        fi = np.flatnonzero(face)
        area = _face_areas(grid, ii[fi], jj[fi], kk[fi], nrm_local[fi])
        res["contact"] = {"kind": "barrier", "nodes": node_ids[fi], "normal": nrm_local[fi],
                          "mu": np.full(len(fi), float(opts.barrier_friction)), "xi": np.full(len(fi), np.inf),
                          "tau": np.zeros(len(fi)), "area": area, "segment": nearest[fi].astype(np.int64),
                          "level": kk[fi].astype(np.int64)}
    # requested vs modelled, per segment
    info = barrier.describe(ground)
    seg_info = []
    for k, s_ in enumerate(segs):
        sel = (nearest == k) & face & side
        rec = {"name": s_["name"], "length": s_["length"], "aligned": s_["aligned"], "thickness": s_["thickness"]}
        part = barrier.parts[s_["part"]]
        rec["requested_height"] = part.height if part.height is not None else part.max_height(ground)
        cols_k = (nearest == k)
        rec["modelled_height"] = float(lv[kk[cols_k]].max()) if cols_k.any() else 0.0
        if sel.any() and s_["kind"] == "line" and part.vertical:
            L = seg_lines[k]
            d = shapely.distance(L, pts[sel])
            up = (np.column_stack([mx[sel], my[sel]]) - np.asarray(s_["p0"])) @ s_["normal_map"] > 0
            if up.any():
                rec["requested_face_offset"] = 0.5 * s_["thickness"]
                rec["modelled_face_offset_min"] = float(d[up].min())
                rec["modelled_face_offset_max"] = float(d[up].max())
            rec["modelled_thickness"] = float(abs(s_["face"] - s_["back"])) if s_.get("face") is not None and s_.get("back") is not None else None
        seg_info.append(rec)
    tmin = barrier.min_thickness(ground)
    info.update({"segments": seg_info, "contact": opts.barrier_contact, "friction": opts.barrier_friction,
                 "solid_nodes": int(len(node_ids)), "face_nodes": int(face.sum()), "solid_elements": int(len(solid_el)),
                 "modelled_height_max": float(lv[kk].max()), "min_thickness": tmin,
                 "effective_max_height": float(lv[kk].max())})
    h_nom = grid.h
    if tmin < 0.45 * h_nom:
        W.append(f"the barrier is {tmin:.3g} m thick, less than half a grid cell ({h_nom:.3g} m): it is modelled one "
                 f"cell thick (its impacted face stays where it is); use --cell {_nice(2 * tmin)} for its own thickness")
    for rec in seg_info:
        if rec["modelled_height"] < rec["requested_height"] - 0.5 * grid.dz - 1e-9:
            W.append(f"the barrier's {rec['name']} is {rec['modelled_height']:.3g} m high in the grid, "
                     f"{rec['requested_height']:.3g} m requested")
    res["info"] = info
    return res


def _face_areas(grid, i, j, k, nrm):
    """Tributary area of barrier face nodes [m2] (half the adjacent cells in the face's two directions)."""
    def half(lines, idx):
        d = np.diff(lines)
        a = np.where(idx > 0, d[np.maximum(idx - 1, 0)], 0.0)
        b = np.where(idx < len(d), d[np.minimum(idx, len(d) - 1)], 0.0)
        return 0.5 * (a + b)
    wx, wy = half(grid.xs, i), half(grid.ys, j)
    wz = half(grid.levels, k)
    ax = np.abs(nrm)
    return ax[:, 0] * wy * wz + ax[:, 1] * wx * wz + ax[:, 2] * wx * wy


def _walls(grid, plocal, P, flow, opts, R) -> dict:
    """Lateral faces: open or free-slip walls (the normal component fixed), never a wall where the flow enters."""
    spec = opts.sides_spec
    d = flow["direction"]
    dl = (np.asarray(d) @ R) if d is not None else np.array([1.0, 0.0])
    out_n = {"xmin": np.array([-1.0, 0.0]), "xmax": np.array([1.0, 0.0]), "ymin": np.array([0.0, -1.0]),
             "ymax": np.array([0.0, 1.0])}
    proj = {f: float(n @ dl) for f, n in out_n.items()}
    upstream = min(proj, key=proj.get)
    downstream = max(proj, key=proj.get)
    lateral = [f for f in out_n if f not in (upstream, downstream)]
    left_dir = np.array([-dl[1], dl[0]])
    left = max(lateral, key=lambda f: float(out_n[f] @ left_dir))
    right = [f for f in lateral if f != left][0]
    role = {upstream: "upstream", downstream: "downstream", left: "left", right: "right"}
    kinds = {f: "open" for f in out_n}
    for f in out_n:
        r = role[f]
        if r in spec:
            kinds[f] = spec[r]
        elif r in ("left", "right") and "lateral" in spec:
            kinds[f] = spec["lateral"]
    for f in out_n:
        if f in spec:
            kinds[f] = spec[f]
    # the flow must not enter through a wall
    lo = np.array([grid.xs[0], grid.ys[0]])
    hi = np.array([grid.xs[-1], grid.ys[-1]])
    vel_l = P["velocity"][:, :2] @ R
    sets, info = [], {}
    for f, nrm in out_n.items():
        a = 0 if f.startswith("x") else 1
        edge = lo[a] if f.endswith("min") else hi[a]
        near = np.abs(plocal[:, a] - edge) <= 1.5 * (grid.hx if a == 0 else grid.hy).max()
        vn = vel_l @ nrm
        inward = near & (vn < -np.maximum(0.5 * np.linalg.norm(vel_l, axis=1), 0.01))   # moving in, mainly through this face
        m_in = float(P["mass"][inward].sum())
        info[f] = {"role": role[f], "kind": kinds[f], "inflow_mass_near": m_in}
        if kinds[f] == "wall":
            if (role[f] == "upstream" and d is not None) or m_in > 0.01 * float(P["mass"].sum()):
                why = ("it is the face the flow comes from" if role[f] == "upstream" else
                       f"{m_in:.4g} kg of points within one cell of it move into the grid mainly through it")
                raise InputError(f"a wall is requested on the grid's {f} face ({role[f]} for the flow), but {why}; "
                                 "a wall there would stop the flow before the barrier", field="--sides",
                                 fix=f"keep {f} open (--sides walls walls only the lateral faces)")
            I, J, K = np.meshgrid(np.arange(grid.nx + 1), np.arange(grid.ny + 1), np.arange(grid.nz + 1), indexing="ij")
            sel = (I == 0) if f == "xmin" else (I == grid.nx) if f == "xmax" else (J == 0) if f == "ymin" else (J == grid.ny)
            ids = np.sort(grid.node_id(I[sel], J[sel], K[sel]).ravel())
            sets.append({"name": f"walls_{f}", "kind": "walls", "nodes": ids,
                         "constrained": [a == 0, a == 1, False], "segment": None})
    return {"sets": sets, "info": info}


def _ground(grid, opts, rheo, fixed_nodes, contact, fixed, W, depth=None) -> dict:
    """The bottom: fixed (no slip), or contact along the terrain normal with the rheology's friction
    (a yield-stress fluid's viscous wall shear taken at the incoming flow ``depth`` [m])."""
    from .materials import basal_resistance
    I, J = np.meshgrid(np.arange(grid.nx + 1), np.arange(grid.ny + 1))
    ids = grid.node_id(I, J, 0).ravel()
    normals = grid.ground_normals()
    faces = grid.ground_face_normals()
    # the faces around a node constrain it where the ground is concave there (a valley's bottom, a bank's
    # toe: the velocity may enter none of them); over a ridge the material may leave either face, the
    # node's mean normal alone holds it
    zb = grid.zb
    zp = np.pad(zb, 1, mode="edge")
    nbr = 0.25 * (zp[1:-1, :-2] + zp[1:-1, 2:] + zp[:-2, 1:-1] + zp[2:, 1:-1])
    convex = (zb > nbr + 1e-9 * (1.0 + np.abs(zb))).ravel()
    faces[convex] = 0.0
    keep = ~np.isin(ids, fixed_nodes)      # the barrier's foot nodes are ground and barrier contact both
    ids, normals, faces = ids[keep], normals[keep], faces[keep]
    order = np.argsort(ids)
    ids, normals, faces = ids[order], normals[order], faces[order]
    slope = np.degrees(np.arccos(np.clip(normals[:, 2], -1, 1)))
    info = {"kind": opts.ground, "nodes": int(len(ids)), "slope_max_deg": float(slope.max()) if len(slope) else 0.0,
            "slope_median_deg": float(np.median(slope)) if len(slope) else 0.0}
    if opts.ground == "noslip":
        fixed.append({"name": "ground", "kind": "ground", "nodes": ids, "constrained": [True] * 3, "segment": None})
        return info
    b = (basal_resistance(rheo, depth) if opts.ground == "friction" else
         {"mu": 0.0, "xi": math.inf, "tau_y": 0.0, "k_visc": 0.0, "n_visc": 1.0})
    if opts.ground == "slip":
        fr = basal_resistance(rheo)
        steep = int((slope > SLIP_WARN_SLOPE).sum())
        if steep and (fr["mu"] > 0 or fr["tau_y"] > 0 or math.isfinite(fr["xi"])):
            W.append(f"frictionless ground on {steep} of {len(ids)} bottom nodes steeper than {SLIP_WARN_SLOPE:g} deg "
                     f"(up to {slope.max():.3g} deg), while the runout had {rheo.get('model')} friction: the 3D phase "
                     "gets no basal resistance there; use --ground friction")
    i, j, _ = grid.node_ijk(ids)
    area = grid.node_plan_areas()[j, i] / np.maximum(normals[:, 2], 1e-3)
    m = len(ids)
    # the wall shear's depth: over each node every step (the contact scales k_visc from this reference
    # depth, processes/contact.py) or the incoming flow's for the whole ground
    local = bool(b["k_visc"]) and opts.ground_depth == "local"
    contact["ground"] = {"kind": "ground", "nodes": ids, "normal": normals, "faces": faces, "mu": np.full(m, b["mu"]),
                         "xi": np.full(m, b["xi"]), "tau": np.full(m, b["tau_y"]),
                         "k_visc": np.full(m, b["k_visc"]), "n_visc": np.full(m, b["n_visc"]),
                         "depth": np.full(m, float(depth) if local else 0.0),
                         "wet": np.full(m, 1 if opts.ground_shear == "wet" else 0, np.int8), "area": area,
                         "segment": np.full(m, -1, np.int64), "level": np.zeros(m, np.int64)}
    info.update({"friction": {"mu": b["mu"], "xi": b["xi"] if math.isfinite(b["xi"]) else None, "tau_y": b["tau_y"],
                              "k_visc": b["k_visc"], "n_visc": b["n_visc"],
                              "depth": float(depth) if b["k_visc"] else None,
                              "depth_rule": (opts.ground_depth if b["k_visc"] else None),
                              "shear_rule": opts.ground_shear}})
    return info


def _column_classes(grid, segs, barrier, to_map, h, ground):
    """Plan cells: 1 within two cells upstream of an impacted face (over the impacted side of a sloped
    dam's footprint too: the material running up its face), 2 behind the barrier (beyond the back edge
    of the crest of a sloped dam), 3 around its ends. ``ground(x, y)``: the DTM at map points (the
    footprint of a dam given by crest elevations depends on it)."""
    import shapely
    cx = 0.5 * (grid.xs[1:] + grid.xs[:-1])
    cy = 0.5 * (grid.ys[1:] + grid.ys[:-1])
    CX, CY = np.meshgrid(cx, cy)
    M = to_map(np.stack([CX, CY], axis=-1)).reshape(-1, 2)
    pts = shapely.points(M[:, 0], M[:, 1])
    lines = [shapely.LineString([s["p0"], s["p1"]]) for s in segs]
    dist = np.stack([shapely.distance(L, pts) for L in lines], axis=1)
    k = np.argmin(dist, axis=1)
    out = np.zeros(len(M), np.int8)
    fp = barrier.footprint(ground)
    inside = shapely.contains_xy(fp, M[:, 0], M[:, 1])
    for q, s in enumerate(segs):
        part = barrier.parts[s["part"]]
        half = 0.5 * s["thickness"]
        # a sloped part's solid reaches beyond the crest by its height / tan(slope)
        reach = half if part.vertical else half + part.max_height(ground) / math.tan(math.radians(part.slope))
        sloped = not part.vertical and s["kind"] == "line"
        sel = (k == q) & (~inside | sloped)
        if not sel.any():
            continue
        p0 = np.asarray(s["p0"])
        d = (np.asarray(s["p1"]) - p0) / s["length"]
        rel = M[sel] - p0
        along = rel @ d
        across = rel @ s["normal_map"]
        interior = (along >= 0) & (along <= s["length"])
        cls = np.zeros(int(sel.sum()), np.int8)
        cls[interior & (across > (half if sloped else 0.0)) & (across <= reach + 2.0 * h)] = 1
        if s["kind"] == "line":
            cls[interior & (across < (-half if sloped else 0.0))] = 2
            cls[~interior & (across < 0) & ~inside[sel]] = 3
        out[np.flatnonzero(sel)] = cls
    return out.reshape(grid.ny, grid.nx)


def _segment_out(s) -> dict:
    return {"name": s["name"], "length": s["length"], "normal": [float(s["normal_local"][0]), float(s["normal_local"][1]), 0.0],
            "normal_map": [float(s["normal_map"][0]), float(s["normal_map"][1]), 0.0],
            "p0": list(map(float, s["p0"])), "p1": list(map(float, s["p1"])), "aligned": s["aligned"]}


def _rheology(parts, opts, W):
    given = {k: v for k, v in (opts.rheology or {}).items() if v is not None}
    if "model" in given:
        return given, "options"
    rec = rheology_of_points(parts)
    if rec is not None:
        return {**rec, **given}, "points' source run" + (" with options" if given else "")
    if not (opts.law or opts.materials):
        W.append("no rheology recorded with the points: water is used; pass --rheology to choose")
    return {"model": "water", **given}, "default (no rheology recorded with the points)"


def compaction_cap(cfg: dict, rho: float, opts, stress, compaction, name: str) -> dict:
    """The compaction cap of a granular part (``--compaction-pressure``, ``--compacted-density``), checked.

    Refused: a part whose material model is not granular (the cap is a Drucker-Prager option), a compacted
    density not above the part's density, and a point that starts above its cap (an uncompacted point's
    cap is the compaction pressure: a pressure at or below the overburden would compact the flow under its
    own weight at the first step; a point of a rebuilt deck, already compacted, has the cap of its density).
    """
    from .processes.materials3d import compaction_pressure
    if cfg["model"] != "drucker_prager":
        raise InputError(f"the compaction cap is a granular material's (coulomb, voellmy rheology); {name} is "
                         f"{cfg['model']}", field="--compacted-density",
                         fix="drop --compaction-pressure and --compacted-density, or give the part a granular rheology")
    if not opts.compacted_density > rho:
        raise InputError(f"compacted density {opts.compacted_density:g} kg/m3 is not above the density of {name} "
                         f"({rho:.6g} kg/m3)", field="--compacted-density",
                         fix=f"give the density the material compacts to, above {rho:.6g} kg/m3")
    if len(stress):
        p0 = -(stress[:, 0] + stress[:, 1] + stress[:, 2]) / 3.0
        cap = compaction_pressure(rho * np.exp(compaction), pressure=opts.compaction_pressure, density_ref=rho,
                                  density_max=opts.compacted_density)
        over = p0 >= cap * (1.0 + 1e-9)
        fresh = compaction == 0
        if (over & fresh).any():
            top = float(p0[fresh].max())
            raise InputError(f"compaction pressure {opts.compaction_pressure:g} Pa is not above the largest mean "
                             f"pressure of {name}'s points at the start ({top:.4g} Pa, their overburden): the flow "
                             "would compact under its own weight at the first step", field="--compaction-pressure",
                             fix=f"set it above {top:.4g} Pa (the pressure at which the flowing material starts to "
                                 "compact in an impact)")
        if over.any():
            k = int(np.flatnonzero(over)[0])
            raise InputError(f"{int(over.sum())} compacted points of {name} start above the cap of their density "
                             f"(first: {p0[k]:.4g} Pa against {cap[k]:.4g} Pa)", field="--compacted-density",
                             fix="the points were compacted under another cap: give the deck the same "
                                 "compaction_pressure and compacted_density")
    cfg["notes"].append(f"compaction cap: starts at {opts.compaction_pressure:.4g} Pa, towards "
                        f"{opts.compacted_density:.4g} kg/m3 (p_c = p_c0 (rho_max - rho_0) / (rho_max - rho))")
    return {"pressure": float(opts.compaction_pressure), "density_ref": float(rho),
            "density_max": float(opts.compacted_density)}


def _materials(ukeys, part, P, rheo, opts, c_default, W):
    """Body parts with their law (and the deck material model unless KRATOS laws are asked for)."""
    from .generations import get as get_generation
    from .materials import (PLACEHOLDER_LAW, PLACEHOLDER_PARAMETERS, MaterialSpec, apply_override,
                            check_generation_law, check_material, dampm_material, default_material, wave_speed)
    gen = get_generation(opts.kratos)
    own = not opts.uses_kratos_laws
    if opts.compacted_density is not None and not own:
        raise InputError("the compaction cap is a deck material model's (drucker_prager); KRATOS's own laws are "
                         "chosen here (--law / --materials / --material-model kratos)", field="--compacted-density",
                         fix="drop --compaction-pressure and --compacted-density, or use --material-model dampm")
    part_info, models, c_max = [], ({} if own else None), 0.0
    for k, key in enumerate(ukeys):
        sel = part == k
        mid = int(key["m"])
        rho = float(f"{P['mass'][sel].sum() / P['volume'][sel].sum():.12g}")  # 1000.0, not 999.9999999999998
        user = (opts.materials or {}).get(str(mid)) or (opts.materials or {}).get("default")
        r = dict(rheo)
        if user and ("rheology" in user or any(q in user for q in ("mu", "tau_y", "viscosity"))):
            r = {"model": user.get("rheology", r.get("model"))}
            r.update({q: user[q] for q in ("mu", "tau_y", "viscosity") if q in user})
        same_mat = sum(1 for kk in ukeys if int(kk["m"]) == mid)
        name = f"material_{mid}" if same_mat == 1 else f"material_{mid}_{sum(1 for kk in ukeys[:k] if int(kk['m']) == mid)}"
        rec = {"name": name, "properties_id": k + 1, "material": mid, "density": rho, "count": int(sel.sum()),
               "mass": float(P["mass"][sel].sum()), "volume": float(P["volume"][sel].sum())}
        if own:
            cfg = dampm_material(r, rho, c_default, internal_friction=opts.internal_friction, cohesion=opts.cohesion)
            cfg["part"] = k
            cfg["density"] = rho
            cfg["bulk_viscosity"] = float(opts.bulk_viscosity)
            if opts.compacted_density is not None:
                cfg["compaction"] = compaction_cap(cfg, rho, opts, P["stress"][sel], P["compaction"][sel], name)
            if cfg["model"] == "fluid":
                cfg["smagorinsky"] = float(opts.smagorinsky)
            models[k] = cfg
            c = cfg["wave_speed"]
            rec.update({"law": PLACEHOLDER_LAW, "parameters": dict(PLACEHOLDER_PARAMETERS), "rheology": r,
                        "origin": "deck material model", "model": cfg["model"], "notes": list(cfg["notes"]),
                        "wave_speed": c})
            placeholder = MaterialSpec(PLACEHOLDER_LAW, dict(PLACEHOLDER_PARAMETERS), r, "deck")
            if opts.check_kratos:
                check_material(placeholder, rho, gen=gen)
            else:
                check_generation_law(placeholder, gen, field="--material-model")
        else:
            spec = default_material(r, rho, c_default)
            override = None
            if user and ("law" in user or "parameters" in user):
                override = {"law": user.get("law"), "parameters": user.get("parameters") or {}}
            elif opts.law or opts.parameters:
                override = {"law": opts.law, "parameters": opts.parameters}
            spec = apply_override(spec, override)
            if opts.check_kratos:
                check_material(spec, rho, field="--law" if override else "--rheology", gen=gen)
            else:
                check_generation_law(spec, gen, field="--law" if override else "--rheology")
            c = wave_speed(spec, rho) or c_default
            rec.update({"wave_speed": c, "model": "kratos", **spec.to_dict()})
        c_max = max(c_max, c)
        part_info.append(rec)
    if not own:
        W.append("KRATOS's constitutive laws are used (--law / --materials / --material-model kratos): in KRATOS's "
                 "explicit MPM their deformation gradient grows without bound in sustained shear, and runs of more "
                 "than a few seconds of flow can stop in the stress update (docs/kratos.md)")
    return part_info, models, c_max
