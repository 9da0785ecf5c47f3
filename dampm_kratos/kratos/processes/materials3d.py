"""The 3D material models of a deck: rate-form stress updates as pure functions of arrays (numpy only).

Why the deck has its own: KRATOS's explicit MPM element (10.4 and the 9.x series) builds each point's
deformation gradient as a product of *symmetric* increments ``F ← (I + D Δt) F`` (no rotation), so in
any sustained shear flow ``F`` stretches exponentially, and every constitutive law that reads it (the
Newtonian fluid law inverts ``F Fᵀ`` every step, the Hencky laws take its logarithm) fails after a few
seconds ("Condition number of the matrix is too high", or points that the search cannot place). Its
Newtonian law also computes the viscous stress from the *total* deformation over one time step,
because the explicit path never calls ``FinalizeMaterialResponse``. The models here are the classical
rate forms, objective with the Jaumann rate, which hold for any duration: the point state is its
Cauchy stress ``σ`` and its volume ratio ``J = V / V₀`` (updated from ``tr D``), nothing that grows.

Models (``σ`` in Voigt order xx, yy, zz, xy, yz, xz, compression negative, Pa):

- :func:`fluid_update` — weakly compressible Newtonian fluid (water): ``p = K (1/J − 1)``, never
  negative (the fluid cannot pull: ``J`` is kept ≤ 1, a point in spray has its rest volume), and
  ``σ = −p I + 2 μ D'``.
- :func:`viscoplastic_update` — Herschel–Bulkley fluid (Bingham for ``n = 1``; mud and debris):
  the same pressure, ``σ' = 2 η D'`` with ``η = τ_y / γ̇ + k γ̇ⁿ⁻¹`` (``γ̇ = sqrt(2 D':D')``), capped at
  ``η_max`` (the bi-viscous regularisation of Bercovier & Engelman; ``η_max`` is set by the explicit
  step's viscous stability limit and reported by the deck).
- :func:`drucker_prager_update` — cohesionless (or cohesive) granular material: hypoelastic with the
  Jaumann rate, Drucker–Prager yield ``sqrt(J2) ≤ A + B I1c`` (``I1c = −tr σ``) matched to Mohr–Coulomb
  in plane strain (``B = tan φ / sqrt(9 + 12 tan² φ)``, ``A = 3 c / sqrt(9 + 12 tan² φ)``),
  non-dilatant (radial return in the deviatoric plane), tension cut off at the apex; optionally with a
  compaction cap on the mean pressure (:func:`compaction_return`: permanent compaction towards a
  compacted density, so that an impact's compression is dissipated instead of given back).
"""
from __future__ import annotations

import math

import numpy as np

#: Voigt order of KRATOS's stress vectors
VOIGT = ((0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (0, 2))


def velocity_gradient(v_nodes, dN):
    """``L_ij = Σ_a v_ai ∂N_a/∂x_j`` at points.

    Parameters
    ----------
    v_nodes : ndarray, shape (n, 8, 3), m/s
        Velocities of each point's 8 element nodes.
    dN : ndarray, shape (n, 8, 3), 1/m

    Returns
    -------
    ndarray, shape (n, 3, 3), 1/s
    """
    return np.einsum("pai,paj->pij", v_nodes, dN, optimize=False)


def to_voigt(T):
    """(n, 3, 3) symmetric tensors → (n, 6) Voigt vectors (xx, yy, zz, xy, yz, xz)."""
    return np.stack([T[:, 0, 0], T[:, 1, 1], T[:, 2, 2], T[:, 0, 1], T[:, 1, 2], T[:, 0, 2]], axis=1)


def from_voigt(s):
    """(n, 6) Voigt vectors → (n, 3, 3) symmetric tensors."""
    T = np.empty((len(s), 3, 3))
    T[:, 0, 0], T[:, 1, 1], T[:, 2, 2] = s[:, 0], s[:, 1], s[:, 2]
    T[:, 0, 1] = T[:, 1, 0] = s[:, 3]
    T[:, 1, 2] = T[:, 2, 1] = s[:, 4]
    T[:, 0, 2] = T[:, 2, 0] = s[:, 5]
    return T


def _rate_parts(L):
    """Deformation rate D (Voigt, engineering shears not used: tensor components), its trace and
    deviator, and the spin W (n, 3, 3)."""
    D = 0.5 * (L + L.transpose(0, 2, 1))
    W = 0.5 * (L - L.transpose(0, 2, 1))
    tr = D[:, 0, 0] + D[:, 1, 1] + D[:, 2, 2]
    Dd = D.copy()
    for c in range(3):
        Dd[:, c, c] -= tr / 3.0
    return D, tr, Dd, W


def update_volume_ratio(J, tr, dt):
    """``J ← J exp(tr D Δt)``, kept ≤ 1 (a point never has less than its rest density)."""
    return np.minimum(J * np.exp(tr * dt), 1.0)


def fluid_update(J, L, dt, *, bulk, viscosity, density=1000.0, size=None, wave_speed=0.0,
                 bulk_viscosity=0.0, smagorinsky=0.0):
    """Weakly compressible Newtonian fluid, with the two standard dissipations of resolved free-surface
    flows as options.

    Parameters
    ----------
    J : ndarray (n,)
        Volume ratio V/V₀ before the step.
    L : ndarray (n, 3, 3), 1/s
        Velocity gradient at the points.
    dt : float, s
    bulk : float, Pa
        Bulk modulus K (= ρ c² for wave speed c).
    viscosity : float, Pa s
    density, size, wave_speed : float, kg/m3; ndarray (n,) or float, m; m/s
        For the dissipations: ρ, the grid cell size Δ at each point, c.
    bulk_viscosity : float
        Linear artificial bulk viscosity (von Neumann–Richtmyer, Landshoff): an extra pressure
        ``q = −c_q ρ c Δ tr D`` in compression (``tr D < 0``): damps the acoustic ringing of the weakly
        compressible fluid over a few wave periods, leaves incompressible motion alone.
    smagorinsky : float
        Smagorinsky constant ``C_s`` of a subgrid eddy viscosity ``μ_t = ρ (C_s Δ)² γ̇``: dissipates the
        kinetic energy that a breaking bore or a splash would lose to turbulence below the grid scale.

    Returns
    -------
    J : ndarray (n,)
    sigma : ndarray (n, 6), Pa
    """
    _, tr, Dd, _ = _rate_parts(L)
    J = update_volume_ratio(J, tr, dt)
    p = bulk * (1.0 / J - 1.0)
    mu = viscosity
    if (bulk_viscosity > 0 or smagorinsky > 0) and size is not None:
        p = p + bulk_viscous_pressure(tr, density=density, wave_speed=wave_speed, size=size,
                                      coefficient=bulk_viscosity)
        if smagorinsky > 0:
            mu = viscosity + density * (smagorinsky * size) ** 2 * shear_rate(Dd)
    S = (2.0 * mu)[:, None, None] * Dd if np.ndim(mu) else 2.0 * mu * Dd
    for c in range(3):
        S[:, c, c] -= p
    return J, to_voigt(S)


def fluid_state_stress(J, bulk):
    """The stress that holds a (weakly compressible or viscoplastic) fluid's state: the elastic pressure of
    its volume ratio, ``σ = −K (1/J − 1) I`` (n, 6) [Pa], without the rate terms (viscous stress,
    artificial bulk viscosity). A deck that starts from it (``J₀ = 1 / (1 + p₀/K)``, ``p₀ = −σ_zz``)
    has the same ``J``; the full Cauchy stress would add the rate terms to ``J``."""
    p = bulk * (1.0 / np.asarray(J, float) - 1.0)
    out = np.zeros((len(p), 6))
    out[:, :3] = -p[:, None]
    return out


def fluid_start_volume_ratio(sigma, bulk):
    """``J₀ = 1 / (1 + p₀/K)`` with ``p₀ = max(−σ_zz, 0)``: a fluid point's volume ratio from its start stress
    (n, 6) [Pa] (the converter's geostatic stress, or :func:`fluid_state_stress` of a rebuilt deck)."""
    p0 = np.maximum(-np.asarray(sigma, float)[:, 2], 0.0)
    return 1.0 / (1.0 + p0 / bulk), p0


def shear_rate(Dd):
    """``γ̇ = sqrt(2 D':D')`` [1/s] of deviatoric rates (n, 3, 3)."""
    return np.sqrt(2.0 * np.einsum("pij,pij->p", Dd, Dd))


def bulk_viscous_pressure(tr, *, density, wave_speed, size, coefficient):
    """Linear artificial bulk viscosity ``q = −c_q ρ c Δ tr D`` where the material is compressed
    (``tr D < 0``), zero elsewhere [Pa]."""
    if coefficient <= 0 or size is None:
        return 0.0
    return -coefficient * density * wave_speed * size * np.minimum(tr, 0.0)


#: ``c₀²`` of the quadratic shock viscosity (von Neumann & Richtmyer 1950; Wilkins 1980: ``c₀`` 1.5-2)
SHOCK_VISCOSITY = 2.25


def shock_viscous_pressure(tr, *, density, size, coefficient=SHOCK_VISCOSITY):
    """Quadratic artificial viscosity ``q = c₀² ρ (Δ tr D)²`` where the material is compressed, zero
    elsewhere [Pa]: it spreads a compaction shock over a few cells and dissipates there the energy that
    the shock's jump conditions take from the flow (a rate-independent cap alone cannot: the collapse of
    one cell after another would be a chain of elastic collisions)."""
    c = np.minimum(tr, 0.0) * size
    return coefficient * density * c * c


def viscoplastic_update(J, L, dt, *, bulk, tau_y, consistency, exponent=1.0, eta_max, density=1000.0,
                        size=None, wave_speed=0.0, bulk_viscosity=0.0):
    """Herschel–Bulkley fluid (Bingham for ``exponent = 1``), bi-viscous regularisation.

    Parameters
    ----------
    J, L, dt, bulk : as :func:`fluid_update`
    tau_y : float, Pa
        Yield stress.
    consistency : float, Pa sⁿ
        ``k`` (the plastic viscosity of a Bingham fluid, Pa s).
    exponent : float
        Flow index ``n``.
    eta_max : float, Pa s
        Largest effective viscosity (below the yield stress the material creeps with it).

    Returns
    -------
    J : ndarray (n,), sigma : ndarray (n, 6), Pa, eta : ndarray (n,), Pa s
    """
    _, tr, Dd, _ = _rate_parts(L)
    J = update_volume_ratio(J, tr, dt)
    p = bulk * (1.0 / J - 1.0) + bulk_viscous_pressure(tr, density=density, wave_speed=wave_speed, size=size,
                                                        coefficient=bulk_viscosity)
    gd = shear_rate(Dd)
    with np.errstate(divide="ignore", invalid="ignore"):
        eta = tau_y / gd + consistency * np.power(gd, exponent - 1.0)
    eta = np.where(np.isfinite(eta), np.minimum(eta, eta_max), eta_max)
    S = 2.0 * eta[:, None, None] * Dd
    for c in range(3):
        S[:, c, c] -= p
    return J, to_voigt(S), eta


def drucker_prager_constants(phi: float, cohesion: float = 0.0):
    """(A, B) of ``sqrt(J2) ≤ A + B I1c`` matched to Mohr–Coulomb (φ [rad], c [Pa]) in plane strain."""
    t = math.tan(phi)
    r = math.sqrt(9.0 + 12.0 * t * t)
    return 3.0 * cohesion / r, t / r


def compaction_pressure(density_plastic, *, pressure, density_ref, density_max):
    """Mean pressure at which a granular material of plastic density ``ρ_p`` compacts further [Pa].

    ``p_c(ρ_p) = p_c0 (ρ_max − ρ_ref) / (ρ_max − ρ_p)``: ``p_c0`` (``pressure``) at the material's
    uncompacted density ``ρ_ref``, rising without bound as ``ρ_p`` approaches the compacted density
    ``ρ_max`` (a locking material with a finite onset). ``inf`` at and beyond ``ρ_max``.
    """
    rho = np.asarray(density_plastic, float)
    with np.errstate(divide="ignore"):
        return np.where(rho < density_max, pressure * (density_max - density_ref) / (density_max - rho), np.inf)


def compaction_return(p_trial, density_plastic, bulk, *, pressure, density_ref, density_max, iterations=60):
    """Return onto the compaction cap ``p ≤ p_c(ρ_p)`` (:func:`compaction_pressure`).

    A trial mean pressure above the cap is the elastic image of a volumetric strain that is partly
    plastic: the plastic part ``δ = −Δ ln J_p ≥ 0`` solves ``g(δ) = p_trial − K δ − p_c(ρ_p e^δ) = 0``.
    ``g`` falls and is concave in ``δ`` (``p_c`` is convex), so Newton's iterates from the right of the
    root stay right of it and fall onto it quadratically: the first from ``δ = 0`` lands right of the
    root (the tangent lies above ``g``), capped at ``p_trial / K`` (where ``g = −p_c < 0``); the iteration
    stops when no point's ``δ`` moves by more than 1e-15 of it (typically 4-6 steps, at most
    ``iterations``). The pressure returned is at or below the cap. Below the cap nothing changes.

    Parameters
    ----------
    p_trial : ndarray (n,), Pa
        Mean pressure of the elastic trial stress (compression positive).
    density_plastic : ndarray (n,), kg/m3
        Plastic density ``ρ_p`` before the step.
    bulk : float, Pa
        Elastic bulk modulus ``K``.

    Returns
    -------
    p : ndarray (n,), Pa
        Mean pressure after the return.
    density_plastic : ndarray (n,), kg/m3
        Plastic density after the return.
    capped : ndarray of bool (n,)
        The points that compacted in this step.
    """
    p_trial = np.asarray(p_trial, float)
    rho = np.asarray(density_plastic, float)
    a = pressure * (density_max - density_ref)
    capped = p_trial * (density_max - rho) > a      # p_trial > p_c(rho); never at or beyond rho_max (cap inf)
    p, rho_out = p_trial.copy(), rho.copy()
    if not capped.any():
        return p, rho_out, capped
    pt, r = p_trial[capped], rho[capped]

    def g_and_slope(d):
        rd = r * np.exp(d)
        gap = density_max - rd
        return pt - bulk * d - a / gap, -bulk - a * rd / (gap * gap)
    d_hi = pt / bulk
    g0, s0 = g_and_slope(np.zeros(len(pt)))
    d = np.minimum(-g0 / s0, d_hi)
    gap_lock = np.log(density_max / r)            # p_c is infinite there: stay short of it
    d = np.minimum(d, gap_lock * (1.0 - 1e-12))
    for _ in range(iterations):
        g, s_ = g_and_slope(d)
        step = g / s_                             # g <= 0, s_ < 0: step >= 0, d falls onto the root
        d = d - step
        if not (np.abs(step) > 1e-15 * d).any():
            break
    p[capped] = pt - bulk * d
    rho_out[capped] = r * np.exp(d)
    return p, rho_out, capped


def drucker_prager_update(sig, J, L, dt, *, bulk, shear, A, B, density=1000.0, size=None, wave_speed=0.0,
                          bulk_viscosity=0.0, compaction=None, density_plastic=None, shock_viscosity=None):
    """Hypoelastic–plastic granular material (Jaumann rate, non-dilatant Drucker–Prager), with an
    optional compaction cap.

    Parameters
    ----------
    sig : ndarray (n, 6), Pa
        Cauchy stress before the step.
    J, L, dt : as :func:`fluid_update`
    bulk, shear : float, Pa
        Elastic bulk and shear moduli.
    A, B : float
        Yield constants (:func:`drucker_prager_constants`).
    compaction : dict, optional
        ``{"pressure": p_c0 [Pa], "density_ref": ρ_ref, "density_max": ρ_max [kg/m3]}``: the mean pressure
        is capped by :func:`compaction_pressure` of the point's plastic density (:func:`compaction_return`),
        so the volumetric strain of a compression beyond the cap is permanent (dissipated, not given
        back as the elastic cone alone would at any stiffness). The artificial bulk viscosity acts only on
        the points below the cap (its pressure scales with the elastic wave speed; a compacting point's
        compression is plastic, not acoustic). ``None``: no cap (the volumetric response is elastic).
    density_plastic : ndarray (n,), kg/m3
        Plastic density of each point before the step (``ρ_ref`` at the start); needed with ``compaction``.
    shock_viscosity : float, optional
        ``c₀²`` of the compacting points' shock viscosity (default :data:`SHOCK_VISCOSITY`).

    Returns
    -------
    J : ndarray (n,)
    sigma : ndarray (n, 6), Pa
        Stress of the step (with the bulk-viscous pressure).
    yielded : ndarray of bool (n,)
        On the cone (or at its apex) or on the cap.
    stored : ndarray (n, 6), Pa
        The state stress (without the bulk-viscous pressure, a rate term).
    density_plastic : ndarray (n,) or None
        The plastic density after the step (``None`` without ``compaction``).
    """
    _, tr, Dd, W = _rate_parts(L)
    J = update_volume_ratio(J, tr, dt)
    S = from_voigt(sig)
    # objective (Jaumann) rotation W S - S W (= W S + (W S)^T, S symmetric, W antisymmetric), elastic trial
    WS = np.matmul(W, S)
    S = S + dt * (WS + WS.transpose(0, 2, 1))
    S += (2.0 * shear * dt) * Dd
    for c in range(3):
        S[:, c, c] += bulk * dt * tr
    I1c = -(S[:, 0, 0] + S[:, 1, 1] + S[:, 2, 2])
    s = S.copy()                   # the trial deviator
    for c in range(3):
        s[:, c, c] += I1c / 3.0
    capped = np.zeros(len(I1c), bool)
    if compaction is not None:     # the mean pressure first onto the cap, then the deviator onto the cone
        if density_plastic is None:
            raise ValueError("drucker_prager_update: compaction needs density_plastic")
        p_cap, density_plastic, capped = compaction_return(I1c / 3.0, density_plastic, bulk, **compaction)
        I1c = 3.0 * p_cap
    tau = np.sqrt(0.5 * np.einsum("pij,pij->p", s, s))
    limit = A + B * I1c
    apex = limit <= 0.0
    yielded = (tau > limit) | apex | capped
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where((tau > limit) & ~apex, limit / tau, 1.0)
    S = s * scale[:, None, None]
    S[apex] = 0.0
    p = np.where(apex, -A / (3.0 * B) if B > 0 else 0.0, I1c / 3.0)  # mean pressure, compression positive
    for c in range(3):
        S[:, c, c] -= p
    q = bulk_viscous_pressure(tr, density=density, wave_speed=wave_speed, size=size, coefficient=bulk_viscosity)
    if size is not None and capped.any():
        # a compacting point: the quadratic (von Neumann-Richtmyer) shock viscosity, whose pressure does not
        # scale with the elastic wave speed, in place of the linear one
        c0 = SHOCK_VISCOSITY if shock_viscosity is None else shock_viscosity
        q = np.where(capped, shock_viscous_pressure(tr, density=density, size=size, coefficient=c0), q)
    sig_out = to_voigt(S)          # the stored stress excludes the viscous pressure (a rate term)
    out = sig_out.copy()
    if np.ndim(q):
        out[:, :3] -= q[:, None]
    return J, out, yielded, sig_out, density_plastic


def wave_speed(bulk: float, shear: float, density: float) -> float:
    """P-wave speed ``sqrt((K + 4G/3) / ρ)`` [m/s]."""
    return math.sqrt((bulk + 4.0 * shear / 3.0) / density)


def viscous_eta_max(density: float, h_min: float, dt: float) -> float:
    """Largest viscosity the explicit step resolves: ``η_max = ρ h² / (6 Δt)`` (diffusion number 1/6 in 3D)."""
    return density * h_min * h_min / (6.0 * dt)
