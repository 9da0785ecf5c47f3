"""A split places its halves near their parent, whatever its footprint grew to while it was not split.

A column sheared long but not thinned is not split (its neighbours cover its length), and its footprint,
deformed with ``(I + dt L)`` every step, keeps growing; before ``mpm.limit_split_reach`` such a column, once
thinned, was split into halves at ``x ∓ d/2`` of that footprint — on the avaAlr runout half the splits moved
their halves more than 3.8 cells, the largest 430 cells (docs/physics.md, "Splitting of stretched columns").
"""
from __future__ import annotations

import numpy as np

from dampm_kratos.dampm.rheology import Physics
from dampm_kratos.dampm.solver import Solver
from dampm_kratos.io.terrain import Terrain
from dampm_kratos.kernels import mpm
from dampm_kratos.particles.particleset import ParticleSet


def test_limit_split_reach_shortens_only_the_long_half_axes_and_keeps_their_direction():
    rng = np.random.default_rng(5)
    fp = rng.normal(0.0, 3.0, (200, 4)).astype(np.float32)
    fp[:20] *= 0.01                                   # short ones: untouched
    before = fp.copy()
    idx = np.arange(0, 200, 2, dtype=np.int64)
    reach = 1.5
    n = mpm.limit_split_reach(fp, idx, reach)
    axes0 = before.reshape(-1, 2, 2).astype(np.float64)
    axes1 = fp.reshape(-1, 2, 2).astype(np.float64)
    len0 = np.linalg.norm(axes0, axis=2)
    len1 = np.linalg.norm(axes1, axis=2)
    chosen = np.zeros(200, bool)
    chosen[idx] = True
    assert np.array_equal(fp[~chosen], before[~chosen])                 # other columns untouched
    long = (len0 > reach) & chosen[:, None]
    assert n == int(long.sum()) > 0
    np.testing.assert_allclose(len1[long], reach, rtol=1e-6)
    assert np.array_equal(axes1[~long & chosen[:, None]], axes0[~long & chosen[:, None]])
    # the direction is kept: parallel and the same way
    cross = axes0[..., 0] * axes1[..., 1] - axes0[..., 1] * axes1[..., 0]
    dot = np.einsum("kai,kai->ka", axes0, axes1)
    assert np.all(np.abs(cross[long]) <= 1e-5 * len0[long] * len1[long]) and np.all(dot[long] > 0)
    assert mpm.limit_split_reach(fp, np.zeros(0, np.int64), reach) == 0


def _plate(long_axis):
    """A 20 x 20 m plate of 0.1 m thick columns (1 m apart) at rest on flat ground; the centre column's
    footprint half-axis r1 set to ``long_axis`` [m] along x (as a long shear would leave it)."""
    ter = Terrain.from_function(lambda x, y: 0.0 * x, nx=61, ny=61, dx=1.0, x0=-30.0, y0=-30.0)
    X, Y = np.meshgrid(np.arange(-9.5, 10.0), np.arange(-9.5, 10.0))
    pos = np.column_stack([X.ravel(), Y.ravel()])
    n = len(pos)
    parts = ParticleSet("columns", {"position": pos, "area": np.ones(n), "thickness": np.full(n, 0.1),
                                    "volume": np.full(n, 0.1), "mass": np.full(n, 100.0), "id": np.arange(n)})
    sol = Solver(ter, parts, Physics(order=2, flip=0.95, thickness=mpm.THICKNESS_GRID, split_length=1.0,
                                     model=mpm.FRICTIONLESS, k_earth=1.0))
    centre = int(np.argmin(np.hypot(pos[:, 0] - 0.5, pos[:, 1] - 0.5)))
    sol.p["footprint"][centre] = (long_axis, 0.0, 0.0, 0.5)
    return sol, centre


def test_a_long_column_is_split_into_halves_beside_it():
    """The centre column's footprint is 20 cells long: split in the first step, its halves lie within a
    quarter cell (half the split length's half) of where it was — not 10 cells away — and they keep its
    mass and centre of mass."""
    sol, centre = _plate(20.0)
    x0 = sol.p["position"][centre].copy()
    m0, id0 = float(sol.p["mass"][centre]), int(sol.p["id"][centre])
    sol.advance()
    low = sol.p["id"] & ((1 << mpm.ID_BITS) - 1)
    halves = np.flatnonzero(low == id0)
    assert len(halves) == 2
    xs = sol.p["position"][halves]
    reach = 0.5 * 1.0 * 1.0
    moved = float(np.abs(xs - x0).max())
    # a quarter cell along x, plus the few millimetres the plate moves in one step
    assert abs(moved - 0.5 * reach) < 0.01, moved
    assert np.allclose(sol.p["mass"][halves], 0.5 * m0, rtol=0, atol=0)
    assert np.linalg.norm(xs.mean(0) - x0) < 0.01
    # the halves' footprints: the limited half-axis halved
    np.testing.assert_allclose(np.abs(sol.p["footprint"][halves][:, 0]), 0.5 * reach, rtol=0.05)
