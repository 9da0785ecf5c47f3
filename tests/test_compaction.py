"""The granular material's compaction cap (dampm_kratos/kratos/processes/materials3d.py): the return onto
the cap, the dissipation of a compression cycle, and a column of granular material stopped by a rigid
wall, against the shock solution of a compacting material — which holds at any wave speed (the elastic
cone alone gives the wall a load that changes with the wave speed: the reason the cap exists)."""
import math
from pathlib import Path

import numpy as np
import pytest

from dampm_kratos.kratos.processes import materials3d as M

CAP = {"pressure": 2e4, "density_ref": 200.0, "density_max": 450.0}


def _moduli(rho, c, nu=0.3):
    """Bulk and shear moduli whose P-wave speed is c (as the deck's dampm_material)."""
    Mp = rho * c * c
    return Mp * (1 + nu) / (3 * (1 - nu)), Mp * (1 - 2 * nu) / (2 * (1 - nu))


def test_cap_pressure_law():
    p = M.compaction_pressure(np.array([200.0, 325.0, 449.0, 450.0, 500.0]), **CAP)
    np.testing.assert_allclose(p[:3], [2e4, 2e4 * 250 / 125, 2e4 * 250], rtol=1e-14)
    assert np.isinf(p[3:]).all()


@pytest.mark.parametrize("bulk", [1e6, 1e8, 1e10])
def test_return_lands_on_the_cap_and_keeps_the_volume_split(bulk):
    """A trial pressure above the cap: the returned pressure is the cap's at the new plastic density, and
    the pressure removed is K times the plastic strain (p_trial - p = K ln(rho_p' / rho_p)); below the cap
    nothing changes."""
    rho = np.array([200.0, 300.0, 200.0, 440.0])
    pt = np.array([5e4, 1e6, 1e4, 3e7])
    p, rho2, capped = M.compaction_return(pt, rho, bulk, **CAP)
    assert capped.tolist() == [True, True, False, True]
    np.testing.assert_allclose(p[capped], M.compaction_pressure(rho2[capped], **CAP), rtol=1e-9)
    np.testing.assert_allclose(pt[capped] - p[capped], bulk * np.log(rho2[capped] / rho[capped]), rtol=1e-9)
    assert p[2] == pt[2] and rho2[2] == rho[2]
    assert (rho2 < CAP["density_max"]).all() and (rho2 >= rho).all()


def test_compression_cycle_is_dissipative_at_any_stiffness():
    """Uniaxial compression by a third of the volume and back: the elastic cone alone gives back 90 % and
    more of the loading work (its shear yielding dissipates the rest), at any stiffness; with the cap
    90 % and more of it stays in the material, the same work at wave speeds 100 and 400 m/s (to the
    elastic part of the strain), and the peak stress is the cap's, not the stiffness's."""
    A, B = M.drucker_prager_constants(math.radians(30.0))
    rate, dt, n = 2.0, 1e-4, 2000
    out = {}
    for c in (100.0, 400.0):
        K, G = _moduli(200.0, c)
        for cap in (None, CAP):
            s, J, rho_p, w, w_load = np.zeros((1, 6)), np.ones(1), np.full(1, 200.0), 0.0, 0.0
            for k in range(2 * n):
                L = np.zeros((1, 3, 3))
                L[0, 0, 0] = -rate if k < n else rate
                J0 = J.copy()
                J, sig, _, s, rho_p = M.drucker_prager_update(s, J, L, dt, bulk=K, shear=G, A=A, B=B,
                                                              compaction=cap, density_plastic=rho_p if cap else None)
                dw = sig[0, 0] * L[0, 0, 0] * dt * J0[0]         # work done on the material per unit V0
                w += dw
                if k < n:
                    w_load += dw
                if k == n - 1:
                    peak = -s[0, 0]
            out[(c, cap is not None)] = (w / w_load, w, peak)
    for c in (100.0, 400.0):
        assert out[(c, False)][0] < 0.1, out
        assert out[(c, True)][0] > 0.9, out
    assert math.isclose(out[(100.0, True)][1], out[(400.0, True)][1], rel_tol=0.1), out
    assert math.isclose(out[(100.0, True)][2], out[(400.0, True)][2], rel_tol=0.05), out
    assert out[(400.0, False)][2] > 10 * out[(100.0, False)][2], out


def _wall_column(c, cap, v0=40.0, rho0=200.0, length=12.0, dx=0.04, t_end=0.12, phi=30.0, shock_viscosity=None):
    """A granular column (uniaxial strain, per unit area) at v0 into a rigid wall at x = 0: the axial
    stress in the cell at the wall against time (Lagrangian 1D with the deck's update: velocity gradient
    from the nodes, stress from drucker_prager_update, symplectic Euler)."""
    K, G = _moduli(rho0, c)
    A, B = M.drucker_prager_constants(math.radians(phi))
    n = int(round(length / dx))
    x = dx * np.arange(n + 1)
    v = np.full(n + 1, -v0)
    v[0] = 0.0
    m_cell = rho0 * dx
    m_node = np.full(n + 1, m_cell)
    m_node[[0, -1]] = 0.5 * m_cell
    s, J, rho_p = np.zeros((n, 6)), np.ones(n), np.full(n, rho0)
    dt = 0.4 * dx / c
    t, ts, wall = 0.0, [], []
    L = np.zeros((n, 3, 3))
    while t < t_end:
        h = np.diff(x)
        L[:, 0, 0] = np.diff(v) / h
        J, sig, _, s, rho_p = M.drucker_prager_update(s, J, L, dt, bulk=K, shear=G, A=A, B=B, density=rho0,
                                                      size=np.full(n, dx), wave_speed=c, bulk_viscosity=0.5,
                                                      compaction=cap, density_plastic=rho_p if cap else None,
                                                      shock_viscosity=shock_viscosity)
        sxx = sig[:, 0]
        f = np.zeros(n + 1)
        f[:-1] += sxx
        f[1:] -= sxx
        v += dt * f / m_node
        v[0] = 0.0
        x += dt * v
        t += dt
        ts.append(t)
        wall.append(-sxx[0])
    return np.array(ts), np.array(wall), B


def _shock_stress(v0, rho0, B, cap):
    """Axial stress behind the compaction shock: mass and momentum across it give
    sigma = rho0 v0^2 rho1 / (rho1 - rho0), the material sigma = p_c(rho1) (1 + 2 sqrt(3) B) on the cone
    (uniaxial strain: sqrt(J2) = |s_xx - s_yy| / sqrt(3) = 3 B p); solved for rho1 by bisection."""
    lo, hi = rho0 * (1 + 1e-12), cap["density_max"] * (1 - 1e-15)
    for _ in range(200):
        r = 0.5 * (lo + hi)
        if M.compaction_pressure(r, **cap) * (1 + 2 * math.sqrt(3) * B) < rho0 * v0 * v0 * r / (r - rho0):
            lo = r
        else:
            hi = r
    return rho0 * v0 * v0 * r / (r - rho0), r


def test_column_on_a_wall_gives_the_compaction_shock_at_any_wave_speed():
    """The wall's load behind the compaction shock (40 m/s, 200 -> ~437 kg/m3), averaged over the run after
    the first arrival, converges to the shock solution as the wave speed grows: within 10 % at 125 m/s,
    5 % at 250 and 500 m/s, each closer than the one before (the difference is the elastic precursor, which
    slows the column ahead of the shock by p_c0 (1 + 2 sqrt(3) B) / (rho0 c)); without the cap the same
    run's peak is the elastic water hammer rho0 c v0, 4x over that range."""
    v0, rho0 = 40.0, 200.0
    capped, plain = {}, {}
    for c in (125.0, 250.0, 500.0):
        t, w, B = _wall_column(c, CAP)
        capped[c] = w[t > 0.02].mean()
        t, w, _ = _wall_column(c, None)
        plain[c] = w.max()
    exact, rho1 = _shock_stress(v0, rho0, B, CAP)
    assert 400 < rho1 < 450 and 3e5 < exact < 8e5
    err = {c: abs(val / exact - 1) for c, val in capped.items()}
    assert err[125.0] < 0.10 and err[250.0] < 0.05 and err[500.0] < 0.05, (capped, exact)
    assert err[500.0] < err[250.0] < err[125.0], err
    for c, val in plain.items():
        assert abs(val / (rho0 * c * v0) - 1) < 0.1, (c, val)



def test_the_wall_load_holds_against_the_cell_and_the_shock_viscosity():
    """The shock viscosity's coefficient (c0^2 1.0 / 2.25 / 4.0) and the cell (0.16 / 0.04 m) spread the
    shock over more or fewer metres; the load behind it holds to 2 % (measured: 0.4 % and 0.1 %)."""
    loads = []
    for c0, dx in ((1.0, 0.04), (2.25, 0.04), (4.0, 0.04), (2.25, 0.16)):
        t, w, _ = _wall_column(250.0, CAP, shock_viscosity=c0, dx=dx)
        loads.append(w[t > 0.02].mean())
    assert max(loads) / min(loads) < 1.02, loads


# --- the cap in the deck: keys, refusals, and a run in KRATOS ---------------------------------------------
def test_cap_keys_reach_the_deck_options_and_half_a_cap_is_refused():
    from dampm_kratos.chain import deck_options
    from dampm_kratos.config.chain import ChainCase
    from dampm_kratos.errors import InputError
    root = Path(__file__).resolve().parents[1]
    case = ChainCase.load(root / "cases/sliding_wall/case.toml",
                          ["kratos.compaction_pressure=20 kPa", "kratos.compacted_density=0.45 t/m3"])
    opts = deck_options(case.kratos)
    assert (opts.compaction_pressure, opts.compacted_density) == (2e4, 450.0)
    opts.compacted_density = None
    with pytest.raises(InputError) as e:
        opts.check()
    assert e.value.field == "--compacted-density" and "both" in str(e.value)


def _granular_block(speed=10.0):
    from dampm_kratos.kratos.synthetic import block_case
    parts, terrain, wall = block_case(n=(12, 4, 4), spacing=0.25, speed=speed, density=200.0, block_x=2.0,
                                      wall_x=6.0, dtm_size=(30, 12))
    z = parts["position"][:, 2]
    p = 200.0 * 9.81 * (z.max() + 0.125 - z)                 # overburden, K0 = 1 (a few kPa at most)
    parts["stress"][:] = 0.0
    parts["stress"][:, :3] = -p[:, None]
    return parts, terrain, wall


@pytest.mark.parametrize("rheology, changes, field, words", [
    ({"model": "water"}, {}, "--compacted-density", "granular"),
    ({"model": "coulomb", "mu": 0.4}, {"compacted_density": 150.0}, "--compacted-density", "not above"),
    ({"model": "coulomb", "mu": 0.4}, {"compaction_pressure": 1000.0}, "--compaction-pressure", "own weight"),
])
def test_deck_refuses_a_cap_that_cannot_hold(tmp_path, rheology, changes, field, words):
    from dampm_kratos.errors import InputError
    from dampm_kratos.kratos.deck import DeckOptions, write_deck
    parts, terrain, wall = _granular_block()
    kw = {"compaction_pressure": 5e3, "compacted_density": 450.0, **changes}
    with pytest.raises(InputError) as e:
        write_deck(parts, terrain, wall, tmp_path / "deck", DeckOptions(cell=0.5, rheology=rheology, end_time=0.1,
                                                                          check_kratos=False, **kw))
    assert e.value.field == field and words in str(e.value), str(e.value)


def test_deck_refuses_a_compacted_point_above_its_own_cap(tmp_path):
    """A rebuilt deck's compacted point is checked against the cap of its own density (not the onset): at
    its cap it is accepted, above it refused (the points were compacted under another cap)."""
    from dampm_kratos.errors import InputError
    from dampm_kratos.kratos.deck import DeckOptions, write_deck
    parts, terrain, wall = _granular_block()
    opts = dict(cell=0.5, rheology={"model": "coulomb", "mu": 0.4}, end_time=0.1, check_kratos=False,
                compaction_pressure=5e3, compacted_density=450.0)
    parts["compaction"][0] = math.log(300.0 / 200.0)
    cap = float(M.compaction_pressure(300.0, pressure=5e3, density_ref=200.0, density_max=450.0))   # 12.5 kPa
    parts["stress"][0, :3] = -cap
    write_deck(parts, terrain, wall, tmp_path / "ok", DeckOptions(**opts))
    parts["stress"][0, :3] = -1.5 * cap
    with pytest.raises(InputError) as e:
        write_deck(parts, terrain, wall, tmp_path / "bad", DeckOptions(**opts))
    assert e.value.field == "--compacted-density" and "above the cap of their density" in str(e.value)


def test_compaction_is_optional_in_points_files_and_carried_by_the_end_state(tmp_path):
    """POINTS3D's compaction is optional: a points file written before it reads as zeros (uncompacted), one
    with it as stored; a KRATOS end state's compaction goes into the next deck's points (coupled runs)."""
    import h5py
    from dampm_kratos.couple.exchange import points_from_end_state
    from dampm_kratos.io.h5group import read_group, write_group
    from dampm_kratos.kratos.processes.point_output import END_STATE_DTYPE
    parts, _, _ = _granular_block()
    parts["compaction"][:] = np.linspace(0.0, 0.7, len(parts))
    with h5py.File(tmp_path / "a.h5", "w") as h:
        write_group(h, parts)
    with h5py.File(tmp_path / "a.h5", "r") as h:
        np.testing.assert_array_equal(read_group(h["particles"], "points3d")["compaction"], parts["compaction"])
    with h5py.File(tmp_path / "a.h5", "a") as h:
        del h["particles/compaction"]                     # as written before the field existed
    with h5py.File(tmp_path / "a.h5", "r") as h:
        old = read_group(h["particles"], "points3d")
    assert (old["compaction"] == 0).all() and np.array_equal(old["mass"], parts["mass"])
    end = np.zeros(len(parts), END_STATE_DTYPE)
    for f in ("id", "position", "velocity", "mass", "volume", "material"):
        end[f] = parts[f]
    end["compaction"] = parts["compaction"]
    nxt = points_from_end_state(end, parts)
    np.testing.assert_array_equal(nxt["compaction"], parts["compaction"])


@pytest.mark.slow
def test_a_granular_block_compacts_against_the_wall_in_kratos(tmp_path):
    """A block of snow (200 kg/m3, 10 m/s) into a wall, in KRATOS with the cap: the points at the wall
    compact (their density rises towards 450 kg/m3, never beyond it but for the elastic part), most of the
    others keep theirs."""
    pytest.importorskip("KratosMultiphysics.MPMApplication")
    from dampm_kratos.kratos.deck import DeckOptions, write_deck
    from dampm_kratos.kratos.runner import run_deck
    parts, terrain, wall = _granular_block()
    write_deck(parts, terrain, wall, tmp_path / "deck",
                     DeckOptions(cell=0.5, rheology={"model": "coulomb", "mu": 0.3}, internal_friction=30.0,
                                 compaction_pressure=5e3, compacted_density=450.0, end_time=0.6,
                                 grid_height=3.0, margin=2.0, output_interval=0.3))
    import json
    cfg = json.loads((tmp_path / "deck" / "state" / "materials3d.json").read_text())
    assert cfg["parts"][0]["compaction"] == {"pressure": 5e3, "density_ref": 200.0, "density_max": 450.0}
    run_deck(tmp_path / "deck", plot=False)
    end = np.load(tmp_path / "deck" / "run" / "end_state.npy")
    rho = end["mass"] / end["volume_current"]
    assert end["mass"].sum() > 0.95 * parts["mass"].sum()     # a few points splash over the 3 m grid's top
    assert rho.max() > 300.0, rho.max()              # compacted at the wall
    assert rho.max() < 450.0 * 1.05, rho.max()       # the cap's density, and the elastic part
    assert np.median(rho) < 260.0                    # the rest of the block much less
    # a deck rebuilt from the end state (as a coupled run does) goes on from the compacted state: its
    # points start with the compaction and the volume it took, not at the flow's density
    from dampm_kratos.couple.exchange import points_from_end_state
    assert end["compaction"].max() > math.log(300.0 / 200.0) - 0.05
    nxt = points_from_end_state(end, parts)
    write_deck(nxt, terrain, wall, tmp_path / "deck2",
               DeckOptions(cell=0.5, rheology={"model": "coulomb", "mu": 0.3}, internal_friction=30.0,
                           compaction_pressure=5e3, compacted_density=450.0, end_time=0.02,
                           grid_height=3.0, margin=2.0, output_interval=0.02))
    state = np.load(tmp_path / "deck2" / "state" / "points.npy")
    order = np.argsort(end["id"])
    np.testing.assert_array_equal(state["compaction"], end["compaction"][order][np.searchsorted(end["id"][order], state["id"])])
    run_deck(tmp_path / "deck2", plot=False)
    end2 = np.load(tmp_path / "deck2" / "run" / "end_state.npy")
    k1 = np.argsort(end["id"])[np.searchsorted(np.sort(end["id"]), end2["id"])]
    rho1, rho2 = rho[k1], end2["mass"] / end2["volume_current"]
    dense = rho1 > 300.0
    assert dense.any() and (rho2[dense] > 0.95 * rho1[dense]).all(), (rho1[dense].min(), rho2[dense].min())
    assert (end2["compaction"] >= end["compaction"][k1] - 1e-12).all()      # compaction is permanent
