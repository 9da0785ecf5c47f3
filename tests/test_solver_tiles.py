"""The step visits only the tiles of nodes the particles reach (:data:`dampm_kratos.kernels.mpm.TILE`).

The grid update and the peak fields skip the tiles P2G did not mark, and the node block of a step is left
uninitialised there (``solver._new_nodes``). Shown here: a spreading pile on a slope, stepped with that block
filled with NaN instead, gives bit for bit the state, the peaks and the time series of a block filled with
zeros — G2P reads no node outside the marked tiles — while many tiles are skipped; both bases, the marking
forced at every density (by default a box of one particle per node or more is marked whole).
(Several ranks, where the halo exchanges' tiles are marked as well, are covered by tests/test_mpi.py, whose
runs on 2 and 4 ranks must match the one-rank run.)
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from dampm_kratos.dampm import solver as solver_module
from dampm_kratos.dampm.rheology import Physics
from dampm_kratos.dampm.solver import Solver
from dampm_kratos.io.terrain import Terrain
from dampm_kratos.kernels import mpm
from dampm_kratos.particles.particleset import ParticleSet


def _pile(order):
    ter = Terrain.from_function(lambda x, y: -0.5 * x + 3.0 * np.exp(-((x - 60) ** 2 + (y - 40) ** 2) / 200.0),
                                nx=120, ny=80, dx=1.0)
    X, Y = np.meshgrid(np.arange(14.0, 26.0, 0.5), np.arange(34.0, 46.0, 0.5))
    pos = np.column_stack([X.ravel(), Y.ravel()])
    r2 = (pos[:, 0] - 20.0) ** 2 + (pos[:, 1] - 40.0) ** 2
    h = np.maximum(2.0 * (1.0 - r2 / 36.0), 0.05)
    area = np.full(len(pos), 0.25)
    parts = ParticleSet("columns", {"position": pos, "area": area, "thickness": h, "volume": h * area,
                                    "mass": 1000.0 * h * area, "id": np.arange(len(pos))})
    return Solver(ter, parts, Physics(order=order, model=mpm.VOELLMY, mu=0.2, xi=500.0, k_earth=1.0,
                                      curvature_friction=True, thickness=mpm.THICKNESS_GRID, split_length=1.0))


def _run(order, fill, monkeypatch, steps=150):
    monkeypatch.setattr(solver_module, "_new_nodes", lambda shape: np.full(shape, fill))
    monkeypatch.setattr(mpm, "SPARSE_BELOW", 1e9)      # mark tiles at any density (the path under test)
    marked = []
    real = mpm.grid_update

    def spy(*a, tiles=None, **k):
        marked.append(float(tiles.mean()))
        return real(*a, tiles=tiles, **k)

    monkeypatch.setattr(mpm, "grid_update", spy)
    s = _pile(order)
    rows = [s.advance() for _ in range(steps)]
    monkeypatch.undo()
    return s, rows, marked


@pytest.mark.parametrize("order", [1, 2])
def test_nodes_outside_the_marked_tiles_are_never_read(order, monkeypatch):
    a, rows_a, marked = _run(order, 0.0, monkeypatch)
    b, rows_b, _ = _run(order, math.nan, monkeypatch)
    assert len(a.p) == len(b.p) > 0
    for key in ("position", "velocity", "thickness", "area", "stress", "id"):
        assert np.array_equal(a.p[key], b.p[key]), key
    for key in ("thickness", "speed", "pressure", "arrival"):
        assert np.array_equal(getattr(a.peaks, key), getattr(b.peaks, key)), key
    assert rows_a == rows_b
    assert np.isfinite(b.p["velocity"]).all()
    # the pile spreads down the slope: its box fills only partly, so tiles were skipped
    assert min(marked) < 0.9 and a.p["position"][:, 0].mean() > 25.0, (min(marked), a.p["position"][:, 0].mean())
