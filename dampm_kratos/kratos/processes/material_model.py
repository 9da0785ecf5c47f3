"""KRATOS process: the deck's 3D material model — each point's stress, and the grid's internal forces.

Every step, after KRATOS has mapped the points to the grid (the grid velocity is known) and before the
nodal forces are assembled (``ExecuteBeforeForceAssembly``, called by ``MainKratos.py``), this process

1. locates every material point in the terrain-following grid (closed form, :mod:`.grid`),
2. evaluates the velocity gradient ``L = Σ_a v_a ⊗ ∇N_a`` from the grid velocity that KRATOS moves the
   points with (after the fixities and the contact of :mod:`.contact`),
3. updates each point's stress and volume ratio with its material model (:mod:`.materials3d`:
   weakly compressible fluid, Herschel–Bulkley fluid, Drucker–Prager granular), and
4. writes the internal nodal forces ``f_a = −Σ_p V_p σ_p · ∇N_a(x_p)`` into ``FORCE_RESIDUAL``, to
   which KRATOS then adds the points' weight and with which it updates the momenta.

KRATOS's own constitutive law is then a placeholder: the deck sets ``compressible: false``, so KRATOS's
deformation gradient stays the identity and its law (``LinearElasticIsotropic3DLaw``) returns zero
stress; the stress of the run is this process's (``stress`` in the ParaView output).

Start state: each point's stress from the deck state (the converter's geostatic stress): a fluid starts
at the pressure of its overburden (``p₀ = −σ_zz``, ``J₀ = 1 / (1 + p₀/K)``), a granular point with the
whole tensor.

Parameters: ``model_part_name`` (MPM_Material), ``grid_model_part_name`` (Background_Grid),
``deck_folder`` ("."), ``materials_file`` (state/materials3d.json), ``state_file`` (state/points.npy).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import materials3d as m3
from . import runtime
from .common import KM, MPM, NodalField, PointTracker, gauss, load_grid, params_dict


def Factory(settings, model):
    if not isinstance(settings, KM.Parameters):
        raise Exception("expected a Parameters object")
    return MaterialModelProcess(model, settings["Parameters"])


class MaterialModelProcess(KM.Process):
    def __init__(self, model, settings):
        super().__init__()
        settings.ValidateAndAssignDefaults(KM.Parameters("""{
            "model_part_name": "MPM_Material",
            "grid_model_part_name": "Background_Grid",
            "deck_folder": ".",
            "materials_file": "state/materials3d.json",
            "state_file": "state/points.npy"
        }"""))
        self.model = model
        self.p = params_dict(settings)
        self.deck = Path(self.p["deck_folder"])
        self.steps = 0

    # --- start -------------------------------------------------------------------------------
    def ExecuteBeforeSolutionLoop(self):
        self.mp = self.model[self.p["model_part_name"]]
        self.gm = self.model[self.p["grid_model_part_name"]]
        self.grid = load_grid(self.deck)
        cfg = json.loads((self.deck / self.p["materials_file"]).read_text())
        self.models = {int(c["part"]): c for c in cfg["parts"]}
        state = np.load(self.deck / self.p["state_file"])
        n = len(state)
        self.V0 = np.array(state["volume"], dtype=np.float64)
        self.mass = np.array(state["mass"], dtype=np.float64)
        self.part = np.array(state["part"], dtype=np.int64)
        self.groups = {k: np.flatnonzero(self.part == k) for k in self.models}
        missing = set(np.unique(self.part).tolist()) - set(self.models)
        if missing:
            raise RuntimeError(f"dampm: no material model for body part(s) {sorted(missing)} in {self.p['materials_file']}")
        s0 = self.grid.stress_to_local(state["stress"]) if "stress" in state.dtype.names else np.zeros((n, 6))
        self.sigma = np.zeros((n, 6))
        self.J = np.ones(n)
        self.rho_p = np.full(n, np.nan)      # plastic density of a granular point with a compaction cap [kg/m3]
        for k, rows in self.groups.items():
            c = self.models[k]
            if c["model"] in ("fluid", "viscoplastic"):
                self.J[rows], p0 = m3.fluid_start_volume_ratio(s0[rows], c["bulk"])
                self.sigma[rows, :3] = -p0[:, None]
            elif c["model"] == "drucker_prager":
                self.sigma[rows] = s0[rows]
                p0 = np.maximum(-(s0[rows, 0] + s0[rows, 1] + s0[rows, 2]) / 3.0, 0.0)
                self.J[rows] = 1.0 / (1.0 + p0 / c["bulk"])
                if c.get("compaction"):
                    # plastic density ρ_0 e^ε from the state's compaction ε = ln(ρ_p/ρ_0) (0: uncompacted; a
                    # rebuilt deck's points carry the deck before's), and the volume it took: J = e^-ε J_e
                    eps = (np.asarray(state["compaction"], np.float64)[rows] if "compaction" in state.dtype.names
                           else np.zeros(len(rows)))
                    self.rho_p[rows] = c["compaction"]["density_ref"] * np.exp(eps)
                    self.J[rows] = np.minimum(self.J[rows] * np.exp(-eps), 1.0)
            else:
                raise RuntimeError(f"dampm: unknown material model {c['model']!r} in {self.p['materials_file']}")
        self.tracker = PointTracker(self.mp)
        g = self.grid
        K, J_, I_ = np.meshgrid(g.layer, g.hy, g.hx, indexing="ij")
        self.cell_size = np.cbrt((K * J_ * I_).ravel())      # Δ of each grid element, in element order
        self.nn = self.gm.NumberOfNodes()
        self.vel_field = NodalField(self.gm.Nodes, KM.VELOCITY, 3)
        self.force_field = NodalField(self.gm.Nodes, KM.FORCE_RESIDUAL, 3)
        self.f_int = np.zeros((self.nn, 3))
        self.f_weight = np.zeros(self.nn)
        self.gravity = np.asarray(cfg.get("gravity", [0.0, 0.0, -9.81]), float)
        runtime.SHARED["material"] = self

    def ExecuteFinalizeSolutionStep(self):
        runtime.check_hooks(self.steps, "the material model")

    # --- every step ---------------------------------------------------------------------------------
    @runtime.timed("material_model")
    def ExecuteBeforeForceAssembly(self):
        dt = self.mp.ProcessInfo[KM.DELTA_TIME]
        rows = self.tracker.update()
        x = gauss(self.mp, MPM.MP_COORD).reshape(-1, 3)
        ok, el, nodes, N, dN = self.grid.locate(x)
        size = self.cell_size[np.maximum(el, 0)]
        v = self.vel_field.get()
        # a point just outside the grid (within KRATOS's search tolerance; it leaves at the next search)
        # contributes nothing
        idx = np.where(ok[:, None], nodes - 1, 0)
        L = m3.velocity_gradient(v[idx], dN)
        J = self.J[rows]
        sig = self.sigma[rows]
        part = self.part[rows]
        is_dp = np.zeros(len(rows), bool)
        stored_all = sig.copy()
        for k, c in self.models.items():
            sel = np.flatnonzero(part == k) if len(self.models) > 1 else slice(None)
            model = c["model"]
            visc = {"density": c.get("density", 1000.0), "size": size[sel], "wave_speed": c.get("wave_speed", 0.0),
                    "bulk_viscosity": c.get("bulk_viscosity", 0.0)}
            if model == "drucker_prager":
                is_dp[sel] = True
            if model == "fluid":
                Jk, sk = m3.fluid_update(J[sel], L[sel], dt, bulk=c["bulk"], viscosity=c["viscosity"],
                                         smagorinsky=c.get("smagorinsky", 0.0), **visc)
            elif model == "viscoplastic":
                Jk, sk, _ = m3.viscoplastic_update(J[sel], L[sel], dt, bulk=c["bulk"], tau_y=c["tau_y"],
                                                   consistency=c["consistency"], exponent=c["exponent"],
                                                   eta_max=c["eta_max"], **visc)
            else:
                cap = c.get("compaction")
                Jk, sk, _, stored, rho_p = m3.drucker_prager_update(
                    sig[sel], J[sel], L[sel], dt, bulk=c["bulk"], shear=c["shear"], A=c["A"], B=c["B"],
                    compaction=cap, density_plastic=self.rho_p[rows][sel] if cap else None, **visc)
                if cap:
                    self.rho_p[rows[sel]] = rho_p
            J[sel] = Jk
            sig[sel] = sk
            if model == "drucker_prager":
                stored_all[sel] = stored
        self.J[rows] = J
        self.sigma[rows] = np.where(is_dp[:, None], stored_all, sig) if is_dp.any() else sig
        V = self.V0[rows] * J
        # f_a = -Σ_p V_p σ_p·∇N_a
        s = sig
        fx = s[:, None, 0] * dN[:, :, 0] + s[:, None, 3] * dN[:, :, 1] + s[:, None, 5] * dN[:, :, 2]
        fy = s[:, None, 3] * dN[:, :, 0] + s[:, None, 1] * dN[:, :, 1] + s[:, None, 4] * dN[:, :, 2]
        fz = s[:, None, 5] * dN[:, :, 0] + s[:, None, 4] * dN[:, :, 1] + s[:, None, 2] * dN[:, :, 2]
        flat = idx.ravel()
        Vn = -V[:, None]
        f = self.f_int
        f[:, 0] = np.bincount(flat, weights=(Vn * fx).ravel(), minlength=self.nn)
        f[:, 1] = np.bincount(flat, weights=(Vn * fy).ravel(), minlength=self.nn)
        f[:, 2] = np.bincount(flat, weights=(Vn * fz).ravel(), minlength=self.nn)
        self.f_weight = np.bincount(flat, weights=(N * self.mass[rows][:, None]).ravel(), minlength=self.nn)
        self.force_field.set(f)
        self.steps += 1

    # --- what the other processes read --------------------------------------------------------------
    def stress_map(self, rows) -> np.ndarray:
        """Cauchy stress of the points ``rows`` in the map frame (n, 6), Pa."""
        return self.grid.stress_to_map(self.sigma[rows])

    def state_stress_map(self, rows) -> np.ndarray:
        """The stress a deck rebuilt from these points must start from (n, 6), map frame, Pa: a fluid's
        (and a viscoplastic fluid's) elastic pressure ``K (1/J − 1)``, isotropic — the state that its volume
        ratio ``J`` holds, without the rate terms (viscous stress, artificial bulk viscosity) that the next
        step recomputes from the velocity gradient; a granular point's stored stress (also without the
        bulk-viscous pressure). :meth:`ExecuteBeforeSolutionLoop` turns it back into the same ``J`` and
        stress, so a coupled run's rebuilt deck continues the material's state."""
        rows = np.asarray(rows)
        out = np.array(self.sigma[rows], dtype=np.float64)
        part = self.part[rows]
        for k, c in self.models.items():
            if c["model"] in ("fluid", "viscoplastic"):
                sel = part == k
                out[sel] = m3.fluid_state_stress(self.J[rows][sel], c["bulk"])
        return self.grid.stress_to_map(out)

    def compaction(self, rows) -> np.ndarray:
        """Permanent compaction ``ln(ρ_p / ρ_0)`` of the points ``rows`` (0 without a compaction cap)."""
        rows = np.asarray(rows)
        out = np.zeros(len(rows))
        part = self.part[rows]
        for k, c in self.models.items():
            if c.get("compaction"):
                sel = part == k
                out[sel] = np.log(self.rho_p[rows][sel] / c["compaction"]["density_ref"])
        return out

    def volume(self, rows) -> np.ndarray:
        """Current volume of the points ``rows`` [m3]."""
        return self.V0[rows] * self.J[rows]

    def nodal_external(self):
        """Weight of the material at each grid node (n_nodes, 3) [N], as KRATOS adds it."""
        return self.f_weight[:, None] * self.gravity[None, :]
