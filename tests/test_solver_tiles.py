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
from dampm_kratos.kernels import mpm
from piles import spreading_pile


def _run(order, fill, monkeypatch, steps=150):
    monkeypatch.setattr(solver_module, "_new_nodes", lambda shape: np.full(shape, fill))
    monkeypatch.setattr(mpm, "SPARSE_BELOW", 1e9)      # mark tiles at any density (the path under test)
    marked = []
    real = mpm.grid_update

    def spy(*a, tiles=None, **k):
        marked.append(float(tiles.mean()))
        return real(*a, tiles=tiles, **k)

    monkeypatch.setattr(mpm, "grid_update", spy)
    s = spreading_pile(order)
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
