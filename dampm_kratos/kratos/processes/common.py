"""Helpers shared by the processes: fast reads of material-point data and the deck's grid."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import KratosMultiphysics as KM
import KratosMultiphysics.MPMApplication as MPM

from ..grid import TerrainGrid


def gauss(model_part, variable) -> np.ndarray:
    """Values of a material-point variable for every element of ``model_part``, in element order.

    Shape (n,) for scalars, (n, k) for vectors.
    """
    n = model_part.NumberOfElements()
    if n == 0:
        return np.zeros((0,))
    ta = KM.TensorAdaptors.GaussPointVariableTensorAdaptor(model_part.Elements, variable, model_part.ProcessInfo)
    ta.CollectData()
    a = np.array(ta.data, dtype=np.float64)
    a = a.reshape(n, -1)
    return a[:, 0] if a.shape[1] == 1 else a


def element_ids(model_part) -> np.ndarray:
    return np.fromiter((e.Id for e in model_part.Elements), dtype=np.int64, count=model_part.NumberOfElements())


def load_grid(deck=".") -> TerrainGrid:
    deck = Path(deck)
    meta = json.loads((deck / "state" / "grid.json").read_text())
    return TerrainGrid.from_dict(meta, np.load(deck / "state" / "grid_ground.npy"))


def load_points(deck=".") -> np.ndarray:
    return np.load(Path(deck) / "state" / "points.npy")


def local_positions(state, grid) -> np.ndarray:
    """Deck (local) coordinates of the state's points: map x, y minus the grid's origin (as the deck
    writer computes them for the body elements)."""
    pos = np.array(state["position"], dtype=np.float64)
    pos[:, 0] -= grid.origin[0]
    pos[:, 1] -= grid.origin[1]
    return pos


class PointTracker:
    """Maps the material-point elements to rows of ``state/points.npy``.

    Elements are generated with consecutive ids in body-element order, so row = id - first id; the
    ids are read again (a Python loop) only when the number of elements changed (points left the grid).
    """

    def __init__(self, model_part):
        self.mp = model_part
        ids = element_ids(model_part)
        self.first = int(ids[0]) if len(ids) else 0
        self.count = len(ids)
        self.rows = ids - self.first

    def update(self) -> np.ndarray:
        n = self.mp.NumberOfElements()
        if n != self.count:
            self.rows = element_ids(self.mp) - self.first
            self.count = n
        return self.rows


def params_dict(settings) -> dict:
    """A KRATOS Parameters object as a plain dictionary."""
    return json.loads(settings.WriteJsonString())


__all__ = ["KM", "MPM", "gauss", "element_ids", "load_grid", "load_points", "local_positions", "PointTracker",
           "params_dict"]
