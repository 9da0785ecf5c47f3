"""KRATOS process: ParaView output of the material points, point and mass accounting, barrier crossings.

- ``run/start_state.npy``: id, position (map), velocity, mass, volume of every point as read back from
  KRATOS right after the start-up (after :mod:`.set_material_point_state`).
- ``run/points/points_<step>.vtu`` every ``output_interval`` seconds and at the end, with ``points.pvd``
  (the series with its times, for ParaView). Map coordinates; point data: id, velocity, speed,
  displacement (from the start), mass, volume, density (mass / volume), stress (xx, yy, zz, xy, yz, xz), material.
- Points that leave the grid are deleted by KRATOS at the start of the next step; this process books
  their ids, mass and where they were last seen (``top``, ``side`` or ``bottom`` of the grid).
- A point *crosses the barrier* when it is found inside a solid barrier cell (an element whose 8
  nodes are all fixed barrier nodes), checked every ``check_every`` steps (chosen by the deck so that a
  point moves less than half a cell between checks).
- Barrier flow (when the deck classifies the grid columns, ``state/columns.npy``: 1 = the band just
  upstream of the impacted face, 2 = behind the barrier): every ``check_every`` steps, the run-up height
  (the highest point above the ground in the band) and the mass behind the barrier
  (``run/barrier_flow.csv``: time, runup, mass_behind, mass_band) — the overtopping hydrograph is its
  time derivative.
- ``run/points_summary.json`` at the end, and ``run/end_state.npy``: every point still in the grid
  (:data:`END_STATE_DTYPE`: id, position, velocity (map), mass, reference volume ``volume`` — the
  volume a deck's state takes, so that a deck rebuilt from it has the same current volume — current
  volume, stress (map), material): the state a coupled run (``dampm couple``) hands to the next interval;
  ``run/lost_state.npy``: the points that left the grid (same layout, stress zero), each at its last
  position in the grid with its velocity then — a coupled run returns them to the runout.

Positions, velocities and stresses are written in the map frame (the deck computes in its rotated local
frame); the stress and volume are the deck material model's (:mod:`.material_model`) when it runs.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import runtime
from .common import KM, MPM, PointTracker, gauss, load_grid, params_dict, write_text_atomic, write_vtu_points


#: the points at the end of the run (``run/end_state.npy``); positions, velocities, stresses in the map frame
#: (``stress``: the Cauchy stress; ``state_stress``: the stress a rebuilt deck starts from, the material model's
#: state without its rate terms — a fluid's elastic pressure of its volume ratio, a granular point's stored stress)
END_STATE_DTYPE = np.dtype([("id", "i8"), ("position", "f8", 3), ("velocity", "f8", 3), ("mass", "f8"),
                            ("volume", "f8"), ("volume_current", "f8"), ("stress", "f8", 6), ("material", "i4"),
                            ("state_stress", "f8", 6), ("compaction", "f8")])


def Factory(settings, model):
    if not isinstance(settings, KM.Parameters):
        raise Exception("expected a Parameters object")
    return PointOutputProcess(model, settings["Parameters"])


class PointOutputProcess(KM.Process):
    def __init__(self, model, settings):
        super().__init__()
        settings.ValidateAndAssignDefaults(KM.Parameters("""{
            "model_part_name": "MPM_Material",
            "deck_folder": ".",
            "output_folder": "run/points",
            "output_interval": 0.1,
            "check_every": 1,
            "solid_elements_file": "state/barrier_solid_elements.npy",
            "summary_file": "run/points_summary.json",
            "start_state_file": "run/start_state.npy",
            "columns_file": "state/columns.npy",
            "flow_file": "run/barrier_flow.csv"
        }"""))
        p = params_dict(settings)
        self.model = model
        self.p = p
        self.deck = Path(p["deck_folder"])
        self.folder = Path(p["output_folder"])
        self.interval = float(p["output_interval"])
        self.check_every = max(1, int(p["check_every"]))
        self.series = []

    # --- start ---------------------------------------------------------------------------------
    def ExecuteBeforeSolutionLoop(self):
        self.mp = self.model[self.p["model_part_name"]]
        self.grid = load_grid(self.deck)
        self.state = np.load(self.deck / "state" / "points.npy")
        solid = np.load(self.deck / self.p["solid_elements_file"])
        self.solid = np.zeros(self.grid.n_elements, bool)
        self.solid[solid - 1] = True
        self.tracker = PointTracker(self.mp)
        rows = self.tracker.rows
        pos = gauss(self.mp, MPM.MP_COORD).reshape(-1, 3)
        vel = gauss(self.mp, MPM.MP_VELOCITY).reshape(-1, 3)
        mass = gauss(self.mp, MPM.MP_MASS).reshape(-1)
        vol = gauss(self.mp, MPM.MP_VOLUME).reshape(-1)
        start = np.zeros(len(rows), dtype=[("id", "i8"), ("position", "f8", 3), ("velocity", "f8", 3),
                                          ("mass", "f8"), ("volume", "f8")])
        start["id"] = self.state["id"][rows]
        start["position"] = self.grid.to_map(pos)
        start["velocity"] = self.grid.vector_to_map(vel)
        start["mass"] = mass
        start["volume"] = vol
        Path(self.p["start_state_file"]).parent.mkdir(parents=True, exist_ok=True)
        np.save(self.p["start_state_file"], start)
        self.start_pos = pos.copy()
        self.mass_start = float(mass.sum())
        self.points_start = int(len(rows))
        self.prev_rows = rows.copy()
        self.prev_pos = pos
        self.lost = []  # (row, time, where)
        # every point's last two positions (local frame, by state row): the state a point had when KRATOS
        # erased it, for run/lost_state.npy (its velocity from the last step's displacement)
        self.last_pos = np.zeros((len(self.state), 3))
        self.last_pos[rows] = pos
        self.last2_pos = self.last_pos.copy()
        self.last_dt = np.zeros(len(self.state))
        self.lost_state = []    # (row, position (local), velocity (local))
        self.crossed = np.zeros(len(self.state), bool)
        self.max_speed = float(np.linalg.norm(vel, axis=1).max()) if len(vel) else 0.0
        self.next_output = self.interval
        cf = self.deck / self.p["columns_file"]
        self.columns = np.load(cf) if cf.exists() else None
        self.flow = []
        self.behind_start = np.zeros(len(self.state), bool)
        if self.columns is not None:
            self.behind_start[rows] = self._column_class(pos) == 2
        self.folder.mkdir(parents=True, exist_ok=True)
        for old in self.folder.glob("points_*.vtu"):
            old.unlink()
        # the start stress: the deck material model's (a fluid's isotropic pressure of its start volume ratio),
        # else the handed-over stress the deck holds (both map frame); not zeros
        mat = runtime.SHARED.get("material")
        stress0 = mat.stress_map(rows) if mat is not None else np.asarray(self.state["stress"][rows], float) \
            if "stress" in (self.state.dtype.names or ()) else None
        self._write(0.0, 0, rows, pos, vel, mass, vol, stress0)

    # --- every step ----------------------------------------------------------------------------
    @runtime.timed("output")
    def ExecuteFinalizeSolutionStep(self):
        pi = self.mp.ProcessInfo
        step, time = pi[KM.STEP], pi[KM.TIME]
        rows = self.tracker.update()
        if len(rows) != len(self.prev_rows):
            gone = ~np.isin(self.prev_rows, rows)
            for r, x in zip(self.prev_rows[gone], self.prev_pos[gone]):
                self.lost.append((int(r), float(time), self._where(x)))
                dt_r = self.last_dt[r]
                v = (self.last_pos[r] - self.last2_pos[r]) / dt_r if dt_r > 0 else np.zeros(3)
                self.lost_state.append((int(r), self.last_pos[r].copy(), v))
        pos = gauss(self.mp, MPM.MP_COORD).reshape(-1, 3)
        if step % self.check_every == 0 and self.solid.any():
            ok, el = self.grid.cell_index(pos)
            inside = ok & self.solid[np.maximum(el, 0)]
            if inside.any():
                self.crossed[rows[inside]] = True
            if self.columns is not None:
                self._barrier_flow(time, rows, pos)
        self.prev_rows = rows.copy()
        self.prev_pos = pos
        self.last2_pos[rows] = self.last_pos[rows]
        self.last_pos[rows] = pos
        self.last_dt[rows] = pi[KM.DELTA_TIME]
        if time >= self.next_output - 1e-12:
            self._output(time, step, rows, pos)
            while self.next_output <= time + 1e-12:
                self.next_output += self.interval

    def _column_class(self, pos):
        i, j = self.grid.column_of(pos[:, 0], pos[:, 1])
        return self.columns[j, i]

    def _barrier_flow(self, time, rows, pos):
        cls = self._column_class(pos)
        band = cls == 1
        runup = float((pos[band, 2] - self.grid.ground_at(pos[band, 0], pos[band, 1])).max()) if band.any() else 0.0
        m = self.state["mass"][rows]
        behind = (cls == 2) & ~self.behind_start[rows]
        self.flow.append((float(time), runup, float(m[behind].sum()), float(m[band].sum())))

    def _where(self, x):
        g = self.grid
        zb = g.ground_at(x[0], x[1])
        x0, y0, x1, y1 = g.bounds_local
        tol = 0.5 * g.h_min
        if x[2] >= zb + g.height - 0.5 * g.layer[-1]:
            return "top"
        if x[0] <= x0 + tol or x[0] >= x1 - tol or x[1] <= y0 + tol or x[1] >= y1 - tol:
            return "side"
        if x[2] <= zb + 0.5 * g.dz:
            return "bottom"
        return "inside"

    def _output(self, time, step, rows, pos):
        vel = gauss(self.mp, MPM.MP_VELOCITY).reshape(-1, 3)
        mass = gauss(self.mp, MPM.MP_MASS).reshape(-1)
        mat = runtime.SHARED.get("material")
        if mat is not None:
            vol, stress = mat.volume(rows), mat.stress_map(rows)
        else:
            vol = gauss(self.mp, MPM.MP_VOLUME).reshape(-1)
            stress = self.grid.stress_to_map(gauss(self.mp, MPM.MP_CAUCHY_STRESS_VECTOR).reshape(-1, 6))
        if len(vel):
            self.max_speed = max(self.max_speed, float(np.linalg.norm(vel, axis=1).max()))
        self._write(time, step, rows, pos, vel, mass, vol, stress)

    def _write(self, time, step, rows, pos, vel, mass, vol, stress):
        n = len(rows)
        disp = pos - self.start_pos[rows] if n else np.zeros((0, 3))
        vel = self.grid.vector_to_map(vel)
        data = {"id": self.state["id"][rows].astype(np.float64), "velocity": vel, "speed": np.linalg.norm(vel, axis=1),
                "displacement": disp, "mass": mass, "volume": vol,
                "density": np.divide(mass, vol, out=np.zeros(n), where=vol > 0),
                "stress": stress if stress is not None else np.zeros((n, 6)),
                "material": self.state["material"][rows].astype(np.float64)}
        name = f"points_{step:07d}.vtu"
        disp = self.grid.vector_to_map(disp) if n else disp
        data["displacement"] = disp
        write_vtu_points(self.folder / name, self.grid.to_map(pos), data)
        self.series.append((float(time), name))
        self._write_pvd()

    def _write_end_state(self, rows, pos, mass, sel):
        """``run/end_state.npy`` beside the summary: the points in the grid now (``rows``, ``pos``,
        ``mass`` of them; ``sel`` selects them among the material points; see the module docstring)."""
        vel = gauss(self.mp, MPM.MP_VELOCITY).reshape(-1, 3)[sel]
        mat = runtime.SHARED.get("material")
        if mat is not None:
            vol_ref, vol, stress = mat.V0[rows], mat.volume(rows), mat.stress_map(rows)
            state_stress = mat.state_stress_map(rows)
        else:
            vol = gauss(self.mp, MPM.MP_VOLUME).reshape(-1)[sel]
            vol_ref = vol
            stress = self.grid.stress_to_map(gauss(self.mp, MPM.MP_CAUCHY_STRESS_VECTOR).reshape(-1, 6)[sel])
            state_stress = stress
        end = np.zeros(len(rows), END_STATE_DTYPE)
        end["id"] = self.state["id"][rows]
        end["position"] = self.grid.to_map(pos)
        end["velocity"] = self.grid.vector_to_map(vel)
        end["mass"] = mass
        end["volume"] = vol_ref
        end["volume_current"] = vol
        end["stress"] = stress
        end["state_stress"] = state_stress
        if mat is not None:
            end["compaction"] = mat.compaction(rows)
        end["material"] = self.state["material"][rows]
        path = Path(self.p["summary_file"]).parent / "end_state.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npy")
        np.save(tmp, end)
        tmp.replace(path)

    def _write_lost_state(self):
        """``run/lost_state.npy`` beside the summary: the points that left the grid, each with its last
        position in the grid, its velocity then (from its last step's displacement), mass and reference
        volume (:data:`END_STATE_DTYPE`; stress zero) — a coupled run returns them to the runout."""
        n = len(self.lost_state)
        out = np.zeros(n, END_STATE_DTYPE)
        if n:
            rows = np.array([r for r, _, _ in self.lost_state], dtype=np.int64)
            out["id"] = self.state["id"][rows]
            out["position"] = self.grid.to_map(np.array([x for _, x, _ in self.lost_state]))
            out["velocity"] = self.grid.vector_to_map(np.array([v for _, _, v in self.lost_state]))
            out["mass"] = self.state["mass"][rows]
            out["volume"] = self.state["volume"][rows]
            out["volume_current"] = out["volume"]
            out["material"] = self.state["material"][rows]
        path = Path(self.p["summary_file"]).parent / "lost_state.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npy")
        np.save(tmp, out)
        tmp.replace(path)

    def _write_pvd(self):
        lines = ['<?xml version="1.0"?>', '<VTKFile type="Collection" version="0.1">', "  <Collection>"]
        lines += [f'    <DataSet timestep="{t:.9g}" part="0" file="{f}"/>' for t, f in self.series]
        lines += ["  </Collection>", "</VTKFile>", ""]
        write_text_atomic(self.folder / "points.pvd", "\n".join(lines))

    # --- end -----------------------------------------------------------------------------------
    def ExecuteFinalize(self):
        if not hasattr(self, "mp"):
            return
        pi = self.mp.ProcessInfo
        rows = self.tracker.update()
        pos = gauss(self.mp, MPM.MP_COORD).reshape(-1, 3)
        if not self.series or self.series[-1][1] != f"points_{pi[KM.STEP]:07d}.vtu":
            self._output(pi[KM.TIME], pi[KM.STEP], rows, pos)
        mass = gauss(self.mp, MPM.MP_MASS).reshape(-1)
        ok, _ = self.grid.cell_index(pos)
        # points outside the grid now are deleted at the next step's search: count them as lost
        pending = [(int(r), float(pi[KM.TIME]), self._where(x)) for r, x in zip(rows[~ok], pos[~ok])]
        lost = self.lost + pending
        lost_rows = np.array([r for r, _, _ in lost], dtype=np.int64)
        mass_lost = float(self.state["mass"][lost_rows].sum()) if len(lost_rows) else 0.0
        mass_end = float(mass[ok].sum())
        self._write_end_state(rows[ok], pos[ok], mass[ok], ok)
        vel_now = gauss(self.mp, MPM.MP_VELOCITY).reshape(-1, 3)
        for r, x, v in zip(rows[~ok], pos[~ok], vel_now[~ok]):
            self.lost_state.append((int(r), x.copy(), v.copy()))
        self._write_lost_state()
        where, where_mass = {}, {}
        for r, _, w in lost:
            where[w] = where.get(w, 0) + 1
            where_mass[w] = where_mass.get(w, 0.0) + float(self.state["mass"][r])
        crossed = np.flatnonzero(self.crossed)
        contact = runtime.SHARED.get("contact")
        flow = np.asarray(self.flow, float).reshape(-1, 4)
        if self.columns is not None:
            lines = ["time,runup,mass_behind,mass_band"] + [",".join("%.10g" % v for v in row) for row in flow]
            write_text_atomic(self.p["flow_file"], "\n".join(lines) + "\n")
        out = {"end_time": float(pi[KM.TIME]), "steps": int(pi[KM.STEP]),
               "points_start": self.points_start, "points_end": int(ok.sum()),
               "mass_start": self.mass_start, "mass_end": mass_end,
               "points_lost": int(len(lost)), "mass_lost": mass_lost, "lost_where": where,
               "mass_lost_where": where_mass,
               "lost_ids": self.state["id"][lost_rows][:1000].tolist(),
               "mass_balance_error": abs(mass_end + mass_lost - self.mass_start) / self.mass_start if self.mass_start else 0.0,
               "points_crossing_barrier": int(len(crossed)),
               "crossing_ids": self.state["id"][crossed][:1000].tolist(),
               "check_every": self.check_every, "max_speed_sampled": self.max_speed,
               "series": str(self.folder / "points.pvd"), "outputs": len(self.series),
               "ground_projections": int(contact.ground_projections) if contact is not None else 0,
               "ground_projection_max": float(contact.ground_projection_max) if contact is not None else 0.0,
               "wall_shear_depth": contact.depth_summary() if contact is not None else None,
               "process_seconds": dict(runtime.TIMERS),
               "process_cpu_seconds": dict(runtime.CPU_TIMERS),
               "runup_max": float(flow[:, 1].max()) if len(flow) else None,
               "mass_behind_barrier": float(flow[-1, 2]) if len(flow) else None}
        write_text_atomic(self.p["summary_file"], json.dumps(out, indent=1))
