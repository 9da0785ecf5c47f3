"""The deck's rate-form material models (dampm_kratos/kratos/processes/materials3d.py) on homogeneous
motions with known answers: objectivity of the granular model under a rigid spin, its elastic moduli, its
Drucker-Prager yield surface, and the weakly compressible fluid's pressure and viscous stress."""
import math

import numpy as np
import pytest

from dampm_kratos.kratos.processes import materials3d as M


def _spin(omega):
    """Velocity gradient of a rigid rotation about z at omega [rad/s] (v = omega x r)."""
    L = np.zeros((1, 3, 3))
    L[0, 0, 1], L[0, 1, 0] = -omega, omega
    return L


def test_granular_stress_corotates_with_a_rigid_spin():
    """Before: the rotation term was W S + S W (not objective): a spun uniaxial stress grew a shear of the
    wrong sign. Under a rigid spin the Jaumann rate rotates the stress with the body: sigma(t) = R sigma0 R^T."""
    s0 = np.array([[-2e4, 0.0, -1e4, 0.0, 0.0, 0.0]])       # xx, yy, zz, xy, yz, xz [Pa], compression
    A, B = M.drucker_prager_constants(math.radians(40.0), cohesion=1e6)   # stays elastic
    omega, T, n = 1.0, 0.3, 3000
    dt = T / n
    s, J = s0.copy(), np.ones(1)
    for _ in range(n):
        J, s, yielded, s_store, _ = M.drucker_prager_update(s, J, _spin(omega), dt, bulk=1e7, shear=5e6, A=A, B=B)
        s = s_store
        assert not yielded.any()
    a = omega * T
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    exact = M.to_voigt((R @ M.from_voigt(s0)[0] @ R.T)[None])
    err = np.abs(s - exact).max() / np.abs(s0).max()
    assert err < 2e-3, (s, exact)          # forward Euler in the angle: error ~ omega dt per unit angle ... O(dt)
    # first order in dt: halving the step halves the error
    s, J = s0.copy(), np.ones(1)
    for _ in range(2 * n):
        J, _, _, s, _ = M.drucker_prager_update(s, J, _spin(omega), dt / 2, bulk=1e7, shear=5e6, A=A, B=B)
    err2 = np.abs(s - exact).max() / np.abs(s0).max()
    assert 1.6 < err / err2 < 2.4, (err, err2)
    # invariants are kept: the trace and the norm do not change under a spin
    assert abs(s[0, :3].sum() / s0[0, :3].sum() - 1) < 1e-12


def test_granular_elastic_moduli():
    """Small homogeneous strains: a pure shear rate gives 2 G gamma_dot dt, a volumetric rate K tr D dt."""
    A, B = M.drucker_prager_constants(math.radians(30.0), cohesion=1e6)
    G, K, dt = 5e6, 1e7, 1e-4
    L = np.zeros((1, 3, 3))
    L[0, 0, 1] = L[0, 1, 0] = 0.01                       # D_xy = 0.01 1/s, no spin
    _, _, _, s, _ = M.drucker_prager_update(np.zeros((1, 6)), np.ones(1), L, dt, bulk=K, shear=G, A=A, B=B)
    assert math.isclose(s[0, 3], 2 * G * 0.01 * dt, rel_tol=1e-12) and np.abs(s[0, :3]).max() < 1e-9
    L = -0.01 * np.eye(3)[None]                          # isotropic compression
    _, _, _, s, _ = M.drucker_prager_update(np.zeros((1, 6)), np.ones(1), L, dt, bulk=K, shear=G, A=A, B=B)
    np.testing.assert_allclose(s[0, :3], -3 * 0.01 * K * dt, rtol=1e-12)


@pytest.mark.parametrize("phi_deg", [20.0, 35.0])
def test_granular_yield_returns_onto_the_drucker_prager_cone(phi_deg):
    """A large shear under confinement p: the returned stress lies on sqrt(J2) = A + B I1c, its mean
    stress unchanged (non-dilatant return)."""
    A, B = M.drucker_prager_constants(math.radians(phi_deg))
    p = 1e4
    s0 = np.array([[-p, -p, -p, 0.0, 0.0, 0.0]])
    L = np.zeros((1, 3, 3))
    L[0, 0, 2] = L[0, 2, 0] = 1.0
    _, _, yielded, s, _ = M.drucker_prager_update(s0, np.ones(1), L, 1e-2, bulk=1e8, shear=5e7, A=A, B=B)
    assert yielded.all()
    I1c = -s[0, :3].sum()
    dev = M.from_voigt(s)[0] + (I1c / 3) * np.eye(3)
    tau = math.sqrt(0.5 * (dev * dev).sum())
    assert math.isclose(I1c, 3 * p, rel_tol=1e-12)
    assert math.isclose(tau, A + B * I1c, rel_tol=1e-12)
    # plane-strain match to Mohr-Coulomb: B = tan(phi) / sqrt(9 + 12 tan^2 phi)
    t = math.tan(math.radians(phi_deg))
    assert math.isclose(B, t / math.sqrt(9 + 12 * t * t), rel_tol=1e-15) and A == 0.0


def test_fluid_pressure_and_viscous_stress():
    """p = K (1/J - 1) from the volume ratio; deviatoric stress 2 mu D'."""
    K, mu, dt = 1e7, 1e-3, 1e-3
    L = np.zeros((1, 3, 3))
    L[0, 0, 0] = -0.1                                    # compression along x
    L[0, 0, 1] = L[0, 1, 0] = 2.0
    J, s = M.fluid_update(np.ones(1), L, dt, bulk=K, viscosity=mu)
    Jx = math.exp(-0.1 * dt)
    assert math.isclose(J[0], Jx, rel_tol=1e-14)
    p = K * (1 / Jx - 1)
    assert math.isclose(-s[0, :3].mean(), p, rel_tol=1e-12)
    assert math.isclose(s[0, 3], 2 * mu * 2.0, rel_tol=1e-12)
    assert math.isclose(s[0, 0] - s[0, 1], 2 * mu * (-0.1), rel_tol=1e-9)
    # expansion below the rest density is not allowed: J stays <= 1 and the fluid carries no tension
    J, s = M.fluid_update(np.ones(1), -L, dt, bulk=K, viscosity=0.0)
    assert J[0] == 1.0 and np.abs(s).max() == 0.0


def test_a_rebuilt_deck_continues_a_compressed_fluid_from_its_volume_ratio():
    """Coupled runs rebuild the deck between intervals from each point's stress. During an impact the
    fluid's Cauchy stress holds rate terms (artificial bulk viscosity, viscous stress) besides the elastic
    pressure of its volume ratio J; a deck started from the Cauchy stress would turn them into elastic
    pressure (a J that was never there). The state stress restarts the same J, and the same pressure."""
    K, rho, c = 1.08e7, 1000.0, 104.0
    L = np.zeros((3, 3, 3))
    L[:, 0, 0] = [-20.0, -5.0, 0.0]                       # compressed at 20 and 5 1/s, and at rest
    L[:, 0, 1] = 3.0                                      # with shear
    J0 = np.array([0.995, 0.999, 1.0])
    J, sig = M.fluid_update(J0, L, 1e-4, bulk=K, viscosity=1e-3, density=rho, size=np.full(3, 0.5),
                            wave_speed=c, bulk_viscosity=0.5, smagorinsky=0.15)
    J_cauchy, _ = M.fluid_start_volume_ratio(sig, K)
    assert abs(J_cauchy[0] / J[0] - 1) > 1e-2               # the rate terms: 7.5 times the elastic compression here
    st = M.fluid_state_stress(J, K)
    J_state, p_state = M.fluid_start_volume_ratio(st, K)
    np.testing.assert_allclose(J_state, J, rtol=1e-14)
    np.testing.assert_allclose(p_state, K * (1 / J - 1), rtol=1e-12)
    assert np.all(st[:, 3:] == 0) and np.allclose(st[:, 0], st[:, 2])
