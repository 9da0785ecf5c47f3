"""KRATOS process: rigid ground and barrier faces as frictional contact along their true normals.

KRATOS's explicit scheme can only fix velocity components in global axes, so a sloping ground is either
stuck (all components fixed) or leaks (the vertical one fixed: the points slide horizontally into rising
ground, and along-slope gravity is cancelled). This process enforces, at each contact node ``a`` with
outward unit normal ``n_a`` (from the rigid body into the material), the classical rigid-body contact of
the MPM (Bardenhagen et al. 2000; York et al. 2000):

- *normal*: after KRATOS's momentum update (``ExecuteAfterMomentumUpdate``, before G2P), a node
  whose end-of-step velocity ``v = p / m`` moves into the body (``v·n < 0``) is to lose that component,
  ``Δv_n = −(v·n) n``; the material can separate (unilateral), it cannot penetrate;
- *tangential*: the tangential velocity ``v_t`` is reduced by the basal resistance, never reversed:
  ``|Δv_t| = min(|v_t|, μ |Δv_n| + (ρ g |v_t|² / ξ + τ_y + k_v |v_t|^n_v) A Δt / m)`` — Coulomb friction
  ``μ`` of the runout's rheology, Voellmy's turbulent drag ``ξ``, a yield-stress resistance ``τ_y`` and
  a yield-stress fluid's viscous wall shear ``k_v |v_t|^n_v`` (Bingham: ``3 η |v_t| / h``) over the
  node's contact area ``A`` (each optional per node); with a reference ``depth`` ``h_0`` per node the
  coefficient follows the flow: ``k_v = k_v(h_0) (h_0 / h)^n_v`` with ``h`` the depth of the points over
  the node (:meth:`TerrainGrid.plan_depth`, from the points' positions and volumes after the previous
  step's G2P; at least ``DEPTH_FLOOR``) — as the depth-averaged solver takes its nodal thickness. The
  rate and yield terms act at a node in contact, and on a *wet* ground (rows with ``wet`` set, the
  deck's ``--ground-shear wet``) at every node carrying material, also where it moves away from the
  ground this step: the depth-averaged solver applies its basal law under the whole flow, and a node's
  normal velocity flickers around zero under a flowing layer, so gating the wall shear by it dropped most
  of the resistance (``cases/lbarrier_mudflow`` on its ground smoothed by 20 m: the mud's horizontal speed
  went from 21.0 to 25.3 m/s in 2 s on the ``contact`` rule, to 19.0 m/s on the ``wet`` one). Coulomb's ``μ |Δv_n|`` needs the normal impulse either way;
- the change reaches the points as the nodal force ``Δf = m Δv / Δt`` (``FORCE_RESIDUAL``, from which
  G2P takes the points' acceleration): in the central-difference scheme a step's force acts on the
  points over a whole step — half in this step's corrector, half in the next step's predictor — so the
  points get exactly ``Δv`` (a force of ``m Δv / (Δt/2)`` would give them ``2 Δv``, a spurious kick);
  the force of the material on the body is ``−Δf``;
- before the stress update (``ExecuteBeforeForceAssembly``), the grid velocity that KRATOS moves the points with and that
  the material model differentiates loses its inward normal component too, so no point is carried
  into the body.

Nodes of several sets (a barrier's foot is ground and barrier) get each set's constraint in turn. After
G2P a point found below the ground (round-off on curved ground) is put back on it and counted
(``ground_projections`` in the summary; zero in the shipped cases).

Contact data (``contact_folder/contact_S.npy`` for each set ``S``, one row per node): ``nodes`` (node
id, sorted), ``normal`` (3, local frame), ``mu``, ``xi`` [m/s2, inf: none], ``tau`` [Pa], ``k_visc``
[Pa (s/m)^n_visc] and ``n_visc`` (viscous wall shear; absent in older decks: none), ``depth`` [m]
(``k_visc``'s reference depth, 0 or absent: ``k_visc`` as it stands), ``wet`` (1: the rate and yield
terms act under material in or out of contact; absent: contact only), ``area``
[m2], ``segment`` (barrier segment of the node, -1 none), ``level`` (node layer k).

Parameters: ``model_part_name``, ``grid_model_part_name``, ``deck_folder``, ``contact_folder``,
``sets`` ([names]), ``density`` [kg/m3] (for the turbulent drag), ``gravity`` [m/s2],
``scheme`` ("central_difference" | "forward_euler"), ``ground_set`` (name of the ground set or "").
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import runtime
from .common import KM, MPM, NodalField, PointTracker, gauss, load_grid, params_dict

#: smallest local flow depth of the viscous wall shear [m] (a node at the flow's fringe, under a sliver of
#: a point's volume; the shear is capped at stopping the node's tangential motion anyway)
DEPTH_FLOOR = 1e-3


def Factory(settings, model):
    if not isinstance(settings, KM.Parameters):
        raise Exception("expected a Parameters object")
    return ContactProcess(model, settings["Parameters"])


def project_out(v, faces, where=None, sweeps: int = 2):
    """Remove from ``v`` (n, 3) its components into any of the faces' normals ``faces`` (n, k, 3; zero rows:
    no face), in turn (``sweeps`` passes): the velocity of a node at a kink of the ground (a valley's
    bottom, a bank's toe) may not enter any of the faces that meet there."""
    v = v.copy()
    for _ in range(sweeps):
        for q in range(faces.shape[1]):
            nf = faces[:, q]
            vn = np.einsum("ij,ij->i", v, nf)
            bad = vn < 0.0
            if where is not None:
                bad &= where
            if bad.any():
                v[bad] -= vn[bad, None] * nf[bad]
    return v


def contact_increment(p, f, m, normal, mu, xi, tau, area, rho, g, dt, gamma, faces=None, k_visc=None, n_visc=None,
                      wet=None):
    """Change of the nodal force and end momentum of contact nodes (the arithmetic of the module docstring).

    A node is in contact when its end-of-step velocity ``v = p / m`` points into the body. Its normal
    velocity is then to be removed and its tangential velocity reduced by the basal resistance (never
    reversed): ``Δv_n = −(v·n) n``, ``|Δv_t| = min(|v_t|, μ |Δv_n| + (ρ g |v_t|² / ξ + τ_y + k_v |v_t|^n_v) A Δt / m)``.
    The change reaches the points as a nodal force ``Δf = m Δv / Δt``: in the central-difference scheme a
    step's force acts on the points over a whole step (half in this step's corrector, half in the next
    step's predictor), so the points receive exactly ``Δv`` and no impulse is counted twice.

    Parameters
    ----------
    p, f : ndarray (n, 3)
        End-of-step nodal momenta [kg m/s] and nodal forces (FORCE_RESIDUAL) [N].
    m : ndarray (n,), kg
        Nodal masses (> 0 where the node carries material).
    normal : ndarray (n, 3)
        Outward unit normals of the body.
    mu, xi, tau, area : ndarray (n,)
        Coulomb coefficient, Voellmy turbulence [m/s2] (inf: none), yield stress [Pa], contact area [m2].
    rho, g, dt, gamma : float
        Density, gravity, time step, and the scheme's corrector weight (1/2 central differences).
    faces : ndarray (n, k, 3), optional
        Normals of the faces meeting at each node (zero rows: none).
    k_visc, n_visc : ndarray (n,), optional
        Viscous wall shear ``k_visc |v_t|^n_visc`` [Pa] (default none).
    wet : ndarray of bool (n,), optional
        Nodes whose drag, yield stress and wall shear act whenever they carry material, also when it moves
        away from the body (a wetted ground: the runout's basal law under the whole flow); elsewhere
        (default everywhere) only in contact. Coulomb's ``μ |Δv_n|`` needs the contact in either case.

    Returns
    -------
    dp, df : ndarray (n, 3)
        Zero where the node moves away from the body or carries no material; ``-df`` is the force of the
        material on the body.
    """
    active = m > 0.0
    ms = np.where(active, m, 1.0)
    v = p / ms[:, None]
    vn = np.einsum("ij,ij->i", v, normal)
    into = active & (vn < 0.0)
    dvn = np.where(into, -vn, 0.0)
    vt = v - vn[:, None] * normal
    vtm = np.sqrt(np.einsum("ij,ij->i", vt, vt))
    with np.errstate(divide="ignore", invalid="ignore"):
        shear = rho * g * vtm * vtm / xi + tau
        if k_visc is not None:
            shear = shear + k_visc * vtm ** n_visc
        drag = shear * area * dt / ms
    acts = into if wet is None else (into | (active & wet))
    drag = np.where(acts & np.isfinite(drag), drag, 0.0)
    red = np.minimum(vtm, mu * dvn + drag)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(vtm > 0.0, red / vtm, 0.0)
    dv = dvn[:, None] * normal - k[:, None] * vt
    if faces is not None:                       # no component into any face meeting at the node
        dv = project_out(v + dv, faces, where=active) - v
    df = ms[:, None] * dv / dt * active[:, None]
    dp = gamma * dt * df
    return dp, df


def local_wall_shear(k_ref, n_visc, depth_ref, depth):
    """Coefficient of the viscous wall shear ``k |v_t|^n`` at the local flow ``depth`` [m] from the one at
    the reference depth: ``k = k_ref (depth_ref / depth)^n`` (Bingham ``3 η / h``, Herschel–Bulkley
    ``K ((2n+1) / (n h))^n``); rows without a reference depth (0) keep ``k_ref``. Arrays of shape (n,)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        k = k_ref * (depth_ref / depth) ** n_visc
    return np.where(depth_ref > 0.0, k, k_ref)


class ContactSet:
    def __init__(self, name, data, grid_model_part):
        self.name = name
        self.ids = np.asarray(data["nodes"], dtype=np.int64)
        self.normal = np.asarray(data["normal"], dtype=np.float64)
        self.mu = np.asarray(data["mu"], dtype=np.float64)
        self.xi = np.asarray(data["xi"], dtype=np.float64)
        self.tau = np.asarray(data["tau"], dtype=np.float64)
        names = data.dtype.names or ()
        kv = np.asarray(data["k_visc"], dtype=np.float64) if "k_visc" in names else None
        self.k_visc = kv if kv is not None and np.any(kv != 0.0) else None
        self.n_visc = np.asarray(data["n_visc"], dtype=np.float64) if self.k_visc is not None else None
        dref = np.asarray(data["depth"], dtype=np.float64) if "depth" in names else None
        #: reference depths of a local wall shear (None: k_visc fixed), and this step's coefficients
        self.depth_ref = dref if self.k_visc is not None and dref is not None and np.any(dref > 0.0) else None
        #: nodes whose resistance acts under material whether or not it presses in (older decks: none)
        wet = np.asarray(data["wet"], dtype=bool) if "wet" in names else None
        self.wet = wet if wet is not None and wet.any() else None
        self.k_now = self.k_visc
        self.depth_now = None
        self.area = np.asarray(data["area"], dtype=np.float64)
        self.segment = np.asarray(data["segment"], dtype=np.int64)
        self.level = np.asarray(data["level"], dtype=np.int64)
        fc = np.asarray(data["faces"], dtype=np.float64) if "faces" in (data.dtype.names or ()) else None
        self.faces = fc if fc is not None and np.any(fc != 0.0) else None
        sub_name = f"dampm_contact_{name}"
        if grid_model_part.HasSubModelPart(sub_name):
            sub = grid_model_part.GetSubModelPart(sub_name)
        else:
            sub = grid_model_part.CreateSubModelPart(sub_name)
            sub.AddNodes([int(i) for i in self.ids])
        self.sub = sub
        self.m = NodalField(sub.Nodes, KM.NODAL_MASS, 1)
        self.p = NodalField(sub.Nodes, MPM.NODAL_MOMENTUM, 3)
        self.f = NodalField(sub.Nodes, KM.FORCE_RESIDUAL, 3)
        self.v = NodalField(sub.Nodes, KM.VELOCITY, 3)
        self.node_force = np.zeros((len(self.ids), 3))
        self.n_segments = int(self.segment.max()) + 1 if len(self.segment) and self.segment.max() >= 0 else 0


class ContactProcess(KM.Process):
    def __init__(self, model, settings):
        super().__init__()
        settings.ValidateAndAssignDefaults(KM.Parameters("""{
            "model_part_name": "MPM_Material",
            "grid_model_part_name": "Background_Grid",
            "deck_folder": ".",
            "contact_folder": "state",
            "sets": [],
            "density": 1000.0,
            "gravity": 9.81,
            "scheme": "central_difference",
            "ground_set": "ground"
        }"""))
        self.model = model
        self.p = params_dict(settings)
        self.deck = Path(self.p["deck_folder"])
        self.gamma = 0.5 if self.p["scheme"] == "central_difference" else 1.0
        self.ground_projections = 0
        self.ground_projection_max = 0.0

    def ExecuteBeforeSolutionLoop(self):
        self.mp = self.model[self.p["model_part_name"]]
        gm = self.model[self.p["grid_model_part_name"]]
        self.grid = load_grid(self.deck)
        folder = self.deck / self.p["contact_folder"]
        self.sets = [ContactSet(name, np.load(folder / f"contact_{name}.npy"), gm) for name in self.p["sets"]]
        self.by_name = {s.name: s for s in self.sets}
        self.tracker = PointTracker(self.mp)
        runtime.SHARED["contact"] = self
        self.calls = 0
        self.local = [s for s in self.sets if s.depth_ref is not None]
        self.depth_last, self.depth_median_sum, self.depth_steps = None, 0.0, 0
        for s in self.local:
            i, j, _ = self.grid.node_ijk(s.ids)
            s.ij = (np.asarray(i), np.asarray(j))
        self.update_depths()

    def update_depths(self, x=None):
        """The local flow depth over the nodes of the sets with a local wall shear, and their coefficients
        (:func:`local_wall_shear`), from the points' positions (local frame, (n, 3), read if not given)
        and volumes (the deck material model's, else KRATOS's ``MP_VOLUME``)."""
        if not self.local:
            return
        if x is None:
            x = gauss(self.mp, MPM.MP_COORD).reshape(-1, 3)
        mat = runtime.SHARED.get("material")      # the deck's material model tracks the points' volumes
        if not len(x):
            vol = np.zeros(0)
        elif mat is not None:
            vol = mat.volume(self.tracker.update())
        else:
            vol = gauss(self.mp, MPM.MP_VOLUME).reshape(-1)
        h = self.grid.plan_depth(x[:, 0], x[:, 1], vol)
        for s in self.local:
            i, j = s.ij
            s.depth_now = np.maximum(h[j, i], DEPTH_FLOOR)
            s.k_now = local_wall_shear(s.k_visc, s.n_visc, s.depth_ref, s.depth_now)

    # --- hooks (called by MainKratos.py) --------------------------------------------------------------
    @runtime.timed("contact")
    def ExecuteBeforeForceAssembly(self):
        """The grid velocity (points' transport, strain rate): no component into the body."""
        for s in self.sets:
            v = s.v.get()
            vn = np.einsum("ij,ij->i", v, s.normal)
            if (vn < 0.0).any() or s.faces is not None:
                v -= np.minimum(vn, 0.0)[:, None] * s.normal
                if s.faces is not None:
                    v = project_out(v, s.faces)
                s.v.set(v)

    @runtime.timed("contact")
    def ExecuteAfterMomentumUpdate(self):
        self.calls += 1
        dt = self.mp.ProcessInfo[KM.DELTA_TIME]
        rho, g = float(self.p["density"]), float(self.p["gravity"])
        for s in self.sets:
            m = s.m.get()[:, 0]
            p = s.p.get()
            f = s.f.get()
            if s.depth_now is not None:
                self._record_depths(s, m)
            dp, df = contact_increment(p, f, m, s.normal, s.mu, s.xi, s.tau, s.area, rho, g, dt, self.gamma, s.faces,
                                        s.k_now, s.n_visc, s.wet)
            s.node_force = -df
            if np.any(dp != 0.0):
                s.p.set(p + dp)
                s.f.set(f + df)

    # --- after G2P ------------------------------------------------------------------------------------
    @runtime.timed("contact")
    def ExecuteFinalizeSolutionStep(self):
        runtime.check_hooks(self.calls, "the ground and barrier contact")
        if not self.p["ground_set"] or self.p["ground_set"] not in self.by_name:
            self.update_depths()
            return
        x = gauss(self.mp, MPM.MP_COORD).reshape(-1, 3)
        if not len(x):
            self.update_depths(x)
            return
        zg = self.grid.ground_at(x[:, 0], x[:, 1])
        eps = 1e-4 * self.grid.dz
        below = np.flatnonzero(x[:, 2] < zg)
        if len(below):
            pi = self.mp.ProcessInfo
            rows = self.tracker.update()
            for k in below:
                xn = x[k].copy()
                self.ground_projection_max = max(self.ground_projection_max, float(zg[k] - xn[2]))
                xn[2] = zg[k] + eps
                e = self.mp.GetElement(int(self.tracker.first + rows[k]))
                e.SetValuesOnIntegrationPoints(MPM.MP_COORD, [KM.Array3(xn)], pi)
                x[k] = xn
            self.ground_projections += len(below)
        self.update_depths(x)

    def _record_depths(self, s, m):
        under = s.depth_now[m > 0.0]       # the nodes carrying material
        if len(under):
            self.depth_last = {"set": s.name, "nodes": int(len(under)), "min": float(under.min()),
                               "median": float(np.median(under)), "max": float(under.max())}
            self.depth_median_sum += self.depth_last["median"]
            self.depth_steps += 1

    def depth_summary(self):
        """The local wall-shear depths for the run summary (None without a local wall shear): the nodes
        carrying material at the last step (count, min, median, max [m]) and the mean over the steps of
        their median."""
        if not self.local:
            return None
        return {"reference": float(self.local[0].depth_ref.max()), "floor": DEPTH_FLOOR, "last": self.depth_last,
                "median_mean": self.depth_median_sum / self.depth_steps if self.depth_steps else None}

    # --- what the force process reads --------------------------------------------------------------
    def forces(self):
        """Force of the material on each set this step (dict name -> (3,) local frame, N)."""
        return {s.name: s.node_force.sum(axis=0) for s in self.sets}
