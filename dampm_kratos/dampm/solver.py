"""One explicit DAMPM step and the solver state, over any decomposition.

A step (see docs/physics.md):

1. time step and active box from the CFL speed ``max(|v| + sqrt(K g h))`` and the particle extent,
   reduced over the ranks at the end of the previous step;
2. strip boundaries from the global particle histogram (rebalancing) and **migrate** the particles
   that G2P flagged as having left this rank's strip (:class:`~dampm_kratos.parallel.balance.StripBalancer`);
3. **P2G** of mass, momentum, internal force, volume and area into one node block; **halo sum**;
4. nodal update (gravity along the terrain, surface constraint, implicit basal resistance);
   **ghost fill**;
5. **G2P**: velocity (PIC/FLIP), position, area, thickness, stress; in the same pass each particle is
   flagged (kept, off the DTM or on nodata, non-finite, left the strip) and the kept ones reduced;
6. material that left the DTM is removed and booked as outflow; two reductions (sums, maxima);
7. peak fields and the time-series row.

The physics sees only the :class:`~dampm_kratos.parallel.Decomposition` interface (exchanges and named
reductions) and its :class:`~dampm_kratos.parallel.balance.StripBalancer` (the strips, the migration, the
rank's grid box); it never asks how many ranks there are. The particles live in a
:class:`~dampm_kratos.particles.store.ParticleStore` (removal and arrival cost what they move).
"""
from __future__ import annotations

import dataclasses
import math
import typing

import numpy as np

from ..kernels import mpm
from ..kernels.filters import gaussian_smooth
from ..kernels.mpm import ID_BITS, child_ids  # noqa: F401  (the id rule of splits, documented here)
from ..parallel.balance import StripBalancer, TooManyRanks
from ..parallel.decomposition import HALO, SerialDecomposition
from ..particles.particleset import ParticleSet
from ..particles.schema import COLUMNS
from ..particles.store import ParticleStore
from .faults import FaultKind, SolverFault

_ST = {name: k for k, name in enumerate(mpm.STATS)}

#: cells a particle may stray beyond its rank's strip before it must migrate, per shape-function order:
#: its stencil must stay inside the local box (the strip's cells [lo, hi) and HALO nodes either side, nodes
#: up to hi + HALO - 1). Linear: nodes c, c + 1, so HALO - 1 cells of slack; quadratic: nodes c - 1 … c + 2,
#: HALO - 2. A migration takes every particle outside the strip, and the next is due only when one has
#: moved past the slack (every few steps instead of every step)
SLACK = {1: HALO - 1, 2: HALO - 2}
#: nodes of the active box beyond the particles' cells on each side (the stencils' reach; independent of
#: the strips' HALO, so that a one-rank run does not depend on it)
MARGIN = 2
#: columns kept away from the DTM edge so that every stencil lies on the grid [cells]
EDGE = 1


@dataclasses.dataclass
class TerrainFields:
    """Terrain arrays the kernels read, on the whole DTM grid (nodes).

    ``slope`` (ny, nx, 2): ∂Z/∂x, ∂Z/∂y of the DTM; ``hessian`` (ny, nx, 3): Z_xx, Z_xy (symmetrised), Z_yy
    [1/m] of the DTM smoothed by a Gaussian of standard deviation ``curvature_scale`` (the curvature a flow
    feels is that of the bed at its own scale, not the cell-scale roughness of the DTM, whose central
    differences reach |H| ~ 0.1 1/m on a 5 m DTM: κ = uᵀHu ~ 160 m/s² at 40 m/s); ``valid_cell``
    (ny-1, nx-1): all four nodes of the cell hold data.
    """

    slope: np.ndarray
    hessian: np.ndarray
    valid_cell: np.ndarray

    @classmethod
    def from_terrain(cls, t, curvature_scale=0.0):
        v = t.valid
        vc = v[:-1, :-1] & v[1:, :-1] & v[:-1, 1:] & v[1:, 1:]
        hess = terrain_hessian(t, curvature_scale)
        return cls(np.ascontiguousarray(np.stack([t.dzdx, t.dzdy], -1), dtype=np.float64),
                   np.ascontiguousarray(hess, dtype=np.float64), np.ascontiguousarray(vc))


def smoothed_elevation(terrain, scale):
    """The DTM smoothed by a Gaussian of standard deviation ``scale`` [m] (per axis in cells), normalised
    over the valid nodes (nodata does not pull the surface down) and reflected at the edges."""
    if scale <= 0:
        return terrain.z
    sig = (scale / terrain.dy, scale / terrain.dx)
    w = terrain.valid.astype(np.float64)
    num = gaussian_smooth(np.where(terrain.valid, terrain.z, 0.0), sig, truncate=3.0)
    den = gaussian_smooth(w, sig, truncate=3.0)
    return np.where(den > 1e-12, num / np.maximum(den, 1e-12), terrain.z)


def terrain_hessian(terrain, scale=0.0):
    """``(Z_xx, Z_xy, Z_yy)`` [1/m] by central differences of the DTM smoothed over ``scale`` [m],
    shape (ny, nx, 3)."""
    z = smoothed_elevation(terrain, scale)
    gy, gx = np.gradient(z, terrain.dy, terrain.dx)
    hxy, hxx = np.gradient(gx, terrain.dy, terrain.dx)
    hyy, hyx = np.gradient(gy, terrain.dy, terrain.dx)
    return np.stack([hxx, 0.5 * (hxy + hyx), hyy], -1)


def init_footprints(parts):
    """Columns without a footprint (all zero: particle files of Algorithm 1, older files) get the square
    of their area, axis-aligned: r1 = (½ sqrt(A), 0), r2 = (0, ½ sqrt(A))."""
    fp = parts["footprint"]
    if not len(fp):
        return
    unset = ~np.any(fp != 0.0, axis=1)
    if unset.any():
        half = 0.5 * np.sqrt(np.maximum(parts["area"][unset], 0.0))
        fp[unset, 0] = half
        fp[unset, 1] = 0.0
        fp[unset, 2] = 0.0
        fp[unset, 3] = half


def _new_nodes(shape):
    """The step's node block, uninitialised: the grid update writes every node of the marked tiles, and G2P
    reads no other (tests replace this by a NaN fill to show it)."""
    return np.empty(shape)


class Extent(typing.NamedTuple):
    """The global CFL speed [m/s], particle extent [m] and particle count of a step's reductions."""

    speed: float
    xmin: float
    xmax: float
    ymin: float
    ymax: float
    count: float

    @classmethod
    def of(cls, maxima: dict, count: float) -> "Extent":
        m = maxima
        return cls(m["max_wave_speed"], -m["neg_xmin"], m["xmax"], -m["neg_ymin"], m["ymax"], count)


def _extent_maxima(st) -> dict:
    """The per-rank quantities of :class:`Extent` that reduce by a maximum (minima as negated maxima)."""
    return {"max_wave_speed": st[_ST["max_wave_speed"]], "neg_xmin": -st[_ST["xmin"]], "xmax": st[_ST["xmax"]],
            "neg_ymin": -st[_ST["ymin"]], "ymax": st[_ST["ymax"]]}


@dataclasses.dataclass
class Peaks:
    """Peak fields on the whole DTM grid (nodes), accumulated over the active boxes."""

    thickness: np.ndarray
    speed: np.ndarray
    pressure: np.ndarray
    arrival: np.ndarray

    @classmethod
    def zeros(cls, shape):
        return cls(np.zeros(shape), np.zeros(shape), np.zeros(shape), np.full(shape, np.inf))

    def as_dict(self):
        return dataclasses.asdict(self)


class Solver:
    """DAMPM state on one rank and the step that advances it.

    Parameters
    ----------
    terrain : Terrain
    particles : ParticleSet of kind 'columns'
        This rank's particles (all of them on one rank).
    physics : Physics
    decomposition : Decomposition, optional
    time, step : float, int
        Simulated time [s] and step count of the state.
    outflow_mass : float, kg
        Mass removed at the DTM boundary so far (global).
    peaks : Peaks, optional
    arrival_threshold : float, m
    initial_stress : bool
        Replace the particles' stress by the at-rest value ``σ = −P I`` of their thickness and slope (a
        fresh start); False keeps the stress they carry (a restart from a checkpoint).
    """

    def __init__(self, terrain, particles: ParticleSet, physics, decomposition=None, *, time=0.0, step=0,
                 outflow_mass=0.0, peaks=None, arrival_threshold=0.01, peak_ke=0.0, initial_stress=True):
        self.terrain = terrain
        self.tf = TerrainFields.from_terrain(terrain, physics.curvature_scale)
        self.phys = physics
        self.dec = decomposition or SerialDecomposition()
        self.balance = StripBalancer(self.dec, nx=terrain.nx, ny=terrain.ny, x0=terrain.x0, y0=terrain.y0,
                                     dx=terrain.dx, dy=terrain.dy)
        self.p = particles           # into a ParticleStore (see the property)
        self.time = float(time)
        self.step_count = int(step)
        self.outflow_mass = float(outflow_mass)
        self.peak_ke = float(peak_ke)
        self.peaks = peaks or Peaks.zeros(terrain.shape)
        self.arrival_threshold = arrival_threshold
        self.dt = 0.0
        self.splits = 0         # columns split on this rank during this solver's life
        self.box = None
        # gravity-wave speed sqrt(K g h): the CFL condition uses the largest earth-pressure coefficient
        self._g_wave = physics.g * max(1.0, physics.k_earth, physics.k_pass)
        if initial_stress:
            self._initial_stress()

    # --- particles --------------------------------------------------------------------------------
    @property
    def p(self) -> ParticleSet:
        """This rank's particles (views into the store; valid until the next step)."""
        return self._store.view()

    @p.setter
    def p(self, particles: ParticleSet):
        self._store = ParticleStore(particles, extra={"flags": np.uint8, "cell": np.int64, "split": np.int64})
        init_footprints(self._store.view())
        self._cells_axis = None  # strip axis of the cells G2P wrote (None: not valid for these particles)
        self._ext = None        # global CFL speed, extent and count, from the last step's reductions
        if hasattr(self, "balance"):
            self.balance.reset()

    def _initial_stress(self):
        """σ = −P I from the current thickness and slope (the generator's flat-ground value is replaced)."""
        self.at_rest_stress(self.p)

    def at_rest_stress(self, parts):
        """Set the stress of the columns ``parts`` (a ParticleSet or dict of arrays, in place) to the at-rest
        value σ = −P I of their thickness and the slope under them (columns that arrive during a run: the
        inverse conversion of a coupled run)."""
        t = self.terrain
        if not len(parts["id"]):
            return
        ph = self.phys
        mpm.stress_reference(parts["position"], parts["thickness"], parts["stress"], self.tf.slope, gx0=t.x0, gy0=t.y0,
                             dx=t.dx, dy=t.dy, j0=0, i0=0, rho=ph.rho, g=ph.g,
                             k_earth=ph.k_earth if ph.k_act < 0 else 1.0)

    def global_count(self) -> int:
        """Number of columns on all ranks (collective only for a new particle state: from the last step's
        reductions otherwise)."""
        return int(self._extent_and_speed().count)

    # --- reductions ------------------------------------------------------------------------------
    def _extent_and_speed(self) -> "Extent":
        """Global CFL speed, extent and count (:class:`Extent`).

        From the reductions at the end of the previous step; computed afresh (two reductions) only for a
        new particle state (the first step, a restart).
        """
        if self._ext is None:
            p = self.p
            st = mpm.column_stats(p["position"], p["velocity"], p["mass"], p["thickness"], self._g_wave)
            mx = self.dec.allreduce_fields(_extent_maxima(st), "max")
            count = self.dec.allreduce_fields({"count": float(len(p))}, "sum")["count"]
            self._ext = Extent.of(mx, count)
        return self._ext

    def active_box(self, ext):
        """Node box ``(j0, j1, i0, i1)`` (half-open) under the particles, with margin."""
        t = self.terrain
        i0 = int(math.floor((ext.xmin - t.x0) / t.dx)) - MARGIN
        i1 = int(math.floor((ext.xmax - t.x0) / t.dx)) + 2 + MARGIN
        j0 = int(math.floor((ext.ymin - t.y0) / t.dy)) - MARGIN
        j1 = int(math.floor((ext.ymax - t.y0) / t.dy)) + 2 + MARGIN
        return max(j0, 0), min(j1, t.ny), max(i0, 0), min(i1, t.nx)

    def _axis_cells(self, axis, index):
        """Global cell index along ``axis`` of the particles ``index`` (the kernels' rounding): from the
        last G2P when it wrote them for this axis, else computed."""
        if self._cells_axis == axis:
            return self._store.extra("cell")[index]
        return self.balance.axis_cells(self.p["position"][index], axis)

    # --- the step ----------------------------------------------------------------------------------
    def time_step(self, speed, limit=None):
        t = self.terrain
        ph = self.phys
        dt = ph.dt_max if speed <= 0 else min(ph.dt_max, ph.cfl * min(t.dx, t.dy) / speed)
        if limit is not None and limit > 0:
            dt = min(dt, limit)
        return dt

    def advance(self, limit=None):
        """Advance one step (at most ``limit`` seconds); returns the time-series row (global values)."""
        ph = self.phys
        t = self.terrain
        tf = self.tf
        ext = self._extent_and_speed()
        if ext.count == 0:
            raise SolverFault("no material left in the domain (all of it flowed out)", kind=FaultKind.NO_MATERIAL)
        dt = self.time_step(ext.speed, limit)
        if dt < ph.dt_min and (limit is None or dt < limit):
            where = self._fastest()     # collective: every rank takes this branch (ext and dt are global)
            at = (f" at x = {where['position'][0]:.2f} m, y = {where['position'][1]:.2f} m (particle "
                  f"{where['id']}, h = {where['thickness']:.3g} m)") if where else ""
            raise SolverFault(f"the time step collapsed to {dt:.3g} s (< time.dt_min = {ph.dt_min:g} s) at "
                              f"t = {self.time:.4g} s; the fastest material moves at {ext.speed:.4g} m/s{at}",
                              kind=FaultKind.TIME_STEP_COLLAPSE, details=where)
        act = self.active_box(ext)
        try:
            self.balance.rebalance(act, self.step_count, self._store, self._axis_cells)
        except TooManyRanks as exc:
            raise SolverFault(str(exc), kind=FaultKind.TOO_MANY_RANKS) from None
        self.box = box = self.balance.local_box(act)
        j0, i0, ny, nx = box
        gx0, gy0 = t.x0 + i0 * t.dx, t.y0 + j0 * t.dy
        grid = mpm.new_grid(ny, nx)     # interleaved, padded: one cache line per node
        p = self.p
        pos, vel = p["position"], p["velocity"]
        # the tiles of nodes the particles reach (and the exchanges use): only their nodes are updated and
        # read; the rest of a spread flow's box stays as np.empty left it (G2P reads no node outside them)
        tiles = mpm.new_tiles(ny, nx)
        mpm.p2g(pos, vel, p["mass"], p["volume"], p["area"], p["stress"], grid, gx0=gx0, gy0=gy0, dx=t.dx,
                dy=t.dy, order=ph.order, tiles=tiles)
        self.dec.halo_sum(grid, box)
        self.dec.mark_exchanged(tiles, box, mpm.TILE)
        nodes = _new_nodes((ny, nx, len(mpm.NODE_FIELDS)))
        mpm.grid_update(grid, tf.slope, tf.hessian, nodes, j0=j0, i0=i0, dt=dt, g=ph.g, dx=t.dx, dy=t.dy,
                        rho=ph.rho, model=ph.model, mu=ph.mu, xi=ph.xi, tau_y=ph.tau_y, eta=ph.eta, n_hb=ph.n_hb,
                        curvature=ph.curvature_friction, tiles=tiles)
        self.dec.ghost_fill(nodes, box)
        own_lo, own_hi = self.balance.own_limits()
        slack = SLACK[ph.order]          # G2P flags only the particles beyond the slack (see SLACK)
        own_lo, own_hi = own_lo - slack, own_hi + slack
        flags = self._store.extra("flags")
        hist = self.balance.new_histogram()
        split2, id_limit = self._split_rule()
        st = mpm.g2p_accounted(pos, vel, p["mass"], p["volume"], p["area"], p["thickness"], p["stress"], tf.slope,
                               nodes, tf.valid_cell, flags, self._store.extra("cell"), hist, gx0=gx0, gy0=gy0,
                               dx=t.dx, dy=t.dy, j0=j0, i0=i0, order=ph.order, dt=dt, flip=ph.flip, rho=ph.rho,
                               g=ph.g, k_earth=ph.k_earth, k_act=ph.k_act, k_pass=ph.k_pass,
                               reproject=ph.curvature_acceleration, thickness=ph.thickness,
                               footprint=p["footprint"], split2=split2, split_area=split2,
                               split_idx=self._store.extra("split"), ids=p["id"], split_id_limit=id_limit,
                               x0=t.x0, y0=t.y0, nx=t.nx, ny=t.ny, edge=EDGE, g_wave=self._g_wave,
                               axis=self.balance.axis, own_lo=own_lo, own_hi=own_hi)
        self.time += dt
        self.step_count += 1
        self.dt = dt
        self._cells_axis = self.balance.axis
        self._peaks(grid, nodes, box, tiles)
        if st[_ST["split"]] and not st[_ST["nonfinite"]]:
            self._split(self._store.extra("split")[:int(st[_ST["split"]])].copy(), st, hist, own_lo, own_hi)
        if st[_ST["gone"]] and not st[_ST["nonfinite"]]:
            self._store.remove(np.flatnonzero(flags == mpm.FLAG_GONE), distinct_sorted=True)
        return self._row(st, hist)

    def _split_rule(self):
        """``(split2, id_limit)`` of this run's split rule (in G2P's terms).

        A column is split when its longer footprint half-axis exceeds ``sqrt(split2)`` (half the split
        length) *and* its area exceeds ``split2`` m² (it is sparser than 2 x 2 columns per split length²:
        a column sheared long keeps neighbours all along it, one stretched leaves gaps), and its id is below
        ``id_limit`` (split fewer than ``split_levels`` times: :func:`child_ids`).
        """
        ph, t = self.phys, self.terrain
        if ph.split_length <= 0:
            return 0.0, 0
        split2 = (0.5 * ph.split_length * min(t.dx, t.dy)) ** 2
        return split2, ((1 << ph.split_levels) - 1) << ID_BITS

    def _split(self, idx, st, hist, own_lo, own_hi):
        """Split the columns ``idx`` (longer than the split length) in two along their longer footprint
        half-axis ``d``, first shortened to at most half the split length
        (:func:`~dampm_kratos.kernels.mpm.limit_split_reach`): halves at ``x ∓ d/2`` with half the mass,
        volume and area, ``d/2``, the same velocity,
        thickness and stress — mass, momentum, volume, centre of mass and kinetic energy are kept exactly.
        A split that would put a half off the usable DTM, or past ``split_levels``, is not made. The halves
        take the ids of the children in a binary tree per initial column (:func:`child_ids`), so the ids do
        not depend on the rank count. Updates this step's accounting (``st``: extent, strip leavers; ``hist``)
        so that the reductions, the next time step and the migration see the new columns
        (:func:`~dampm_kratos.kernels.mpm.split_plan`, :func:`~dampm_kratos.kernels.mpm.split_apply`)."""
        t, ph = self.terrain, self.phys
        p = self.p
        # halves at most half the split length's half from their parent, not from a footprint that grew
        # unsplit for many steps (reach: mpm.limit_split_reach)
        k = mpm.split_plan(idx, p["position"], p["footprint"], p["id"], self.tf.valid_cell, x0=t.x0, y0=t.y0,
                           dx=t.dx, dy=t.dy, nx=t.nx, ny=t.ny, edge=EDGE, max_levels=ph.split_levels,
                           reach=0.5 * ph.split_length * min(t.dx, t.dy))
        if not k:
            return
        idx = idx[:k]
        n0 = len(self._store)
        self._store.duplicate(idx)             # the second halves: copies of their parents, changed below
        p = self.p
        leaving, xmin, xmax, ymin, ymax = mpm.split_apply(
            idx, n0, p["position"], p["footprint"], p["id"], p["mass"], p["volume"], p["area"],
            self._store.extra("flags"), self._store.extra("cell"), hist, x0=t.x0, y0=t.y0, dx=t.dx, dy=t.dy,
            axis=self.balance.axis, own_lo=own_lo, own_hi=own_hi)
        st[_ST["leaving"]] += leaving
        st[_ST["xmin"]] = min(st[_ST["xmin"]], xmin)
        st[_ST["xmax"]] = max(st[_ST["xmax"]], xmax)
        st[_ST["ymin"]] = min(st[_ST["ymin"]], ymin)
        st[_ST["ymax"]] = max(st[_ST["ymax"]], ymax)
        self.splits += k

    def _peaks(self, grid, nodes, box, tiles):
        j0, i0, _, _ = box
        t, pk = self.terrain, self.peaks
        mpm.update_peaks(grid, nodes, self.tf.slope, pk.thickness, pk.speed, pk.pressure, pk.arrival, j0=j0, i0=i0,
                         cell_area=t.dx * t.dy, rho=self.phys.rho, threshold=self.arrival_threshold, time=self.time,
                         tiles=tiles)

    def _row(self, st, hist):
        """Reduce this step's accounting over the ranks (one sum, one max); the time-series row."""
        bad = st[_ST["nonfinite"]]
        sums = self.balance.reduce_sums({
            "mass": st[_ST["mass"]], "kinetic_energy": st[_ST["kinetic_energy"]],
            "gone_mass": 0.0 if bad else st[_ST["gone_mass"]], "nonfinite": bad, "mx": st[_ST["mx"]],
            "my": st[_ST["my"]], "leaving": st[_ST["leaving"]], "count": float(len(self.p))}, hist)
        mx = self.dec.allreduce_fields({**_extent_maxima(st), "max_speed": st[_ST["max_speed"]]}, "max")
        if sums["nonfinite"] > 0:
            self._ext = None
            raise SolverFault(f"non-finite state at t = {self.time:.4g} s (step {self.step_count}): "
                              f"{int(sums['nonfinite'])} particles", kind=FaultKind.NONFINITE, details=self._nonfinite())
        self.outflow_mass += sums["gone_mass"]
        # the next step's time step and active box come from the same reductions
        self._ext = Extent.of(mx, sums["count"])
        mass = sums["mass"]
        ke = sums["kinetic_energy"]
        self.peak_ke = max(self.peak_ke, ke)
        cx, cy = (sums["mx"] / mass, sums["my"] / mass) if mass > 0 else (float("nan"), float("nan"))
        return {"time": self.time, "dt": self.dt, "step": self.step_count, "mass": mass,
                "outflow": self.outflow_mass, "kinetic_energy": ke, "max_speed": mx["max_speed"],
                "centroid_x": cx, "centroid_y": cy}

    def _fastest(self):
        """The particle with the largest CFL speed ``|v| + sqrt(K g h)`` over all ranks (collective)."""
        local = {}
        if len(self.p):
            v, h = self.p["velocity"], self.p["thickness"]
            c = np.hypot(v[:, 0], v[:, 1]) + np.sqrt(self._g_wave * np.maximum(h, 0.0))
            k = int(np.argmax(c))
            local = {"speed": float(c[k]), "id": int(self.p["id"][k]), "position": self.p["position"][k].tolist(),
                     "velocity": v[k].tolist(), "thickness": float(h[k])}
        found = self.dec.gather(local, 0)
        best = max((d for d in found if d), key=lambda d: d["speed"], default={}) if found is not None else None
        return self.dec.bcast(best, 0)

    def _nonfinite(self):
        bad = ~(np.isfinite(self.p["position"]).all(1) & np.isfinite(self.p["velocity"]).all(1))
        return {"count_on_rank": int(bad.sum()), "ids": self.p["id"][bad][:20].tolist()}

    # --- global views --------------------------------------------------------------------------------
    def gather_particles(self, root=0):
        """All particles on ``root`` sorted by id (None elsewhere)."""
        parts = self.dec.gather({k: a for k, a in self.p.items()}, root)
        if parts is None:
            return None
        arrays = {k: np.concatenate([d[k] for d in parts]) for k in parts[0]}
        order = np.argsort(arrays["id"], kind="stable")
        return ParticleSet(COLUMNS, {k: a[order] for k, a in arrays.items()})

    def global_peaks(self):
        """Peak fields reduced over ranks (valid on every rank)."""
        pk = self.peaks
        arrival = -self.dec.allreduce(-pk.arrival, "max")
        return Peaks(self.dec.allreduce(pk.thickness, "max"), self.dec.allreduce(pk.speed, "max"),
                     self.dec.allreduce(pk.pressure, "max"), arrival)
