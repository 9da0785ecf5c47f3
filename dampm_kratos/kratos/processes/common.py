"""Helpers shared by the processes: the KRATOS MPM application of either generation, fast reads of
material-point and nodal data, the deck's grid and state, and a ParaView writer.

Imports only KRATOS, numpy and the standard library (and siblings of this package): a deck carries a copy
of this package (``DECK/dampm_processes/``) and runs with nothing but KRATOS installed.

- ``MPM`` is ``KratosMultiphysics.MPMApplication`` (KRATOS 10) or
  ``KratosMultiphysics.ParticleMechanicsApplication`` (KRATOS 9); ``GENERATION`` says which.
- :func:`gauss` reads a material-point variable of every element: with
  ``KM.TensorAdaptors.GaussPointVariableTensorAdaptor`` where KRATOS has it (10), else with a loop over
  the elements (9: about 5 µs per element and variable).
- :func:`nodal` / :func:`set_nodal` read and write a nodal (historical) variable of a node container
  as an array (``VariableUtils`` in both generations); :class:`NodalField` does the same for one
  variable of one container every step, through a tensor adaptor where KRATOS has them (10).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

import KratosMultiphysics as KM

try:
    import KratosMultiphysics.MPMApplication as MPM
    GENERATION = 10
except ImportError:  # KRATOS 9.x: the application's old name
    import KratosMultiphysics.ParticleMechanicsApplication as MPM
    GENERATION = 9

from .terrain_grid import TerrainGrid, load_grid  # noqa: F401  (load_grid: re-exported)

HAS_TENSOR_ADAPTORS = hasattr(KM, "TensorAdaptors") and hasattr(KM.TensorAdaptors, "GaussPointVariableTensorAdaptor")
_VU = KM.VariableUtils()


def _components(variable) -> int:
    t = type(variable).__name__
    for n in (3, 4, 6, 9):
        if t.endswith(f"Variable{n}"):
            return n
    return 1


def gauss(model_part, variable) -> np.ndarray:
    """Values of a material-point variable for every element of ``model_part``, in element order.

    Shape (n,) for scalars, (n, k) for vectors (Vector variables such as MP_CAUCHY_STRESS_VECTOR: k = 6
    in 3D).
    """
    n = model_part.NumberOfElements()
    if n == 0:
        return np.zeros((0,))
    if HAS_TENSOR_ADAPTORS:
        ta = KM.TensorAdaptors.GaussPointVariableTensorAdaptor(model_part.Elements, variable, model_part.ProcessInfo)
        ta.CollectData()
        a = np.array(ta.data, dtype=np.float64).reshape(n, -1)
    else:  # KRATOS 9: one call per element (indexing the result is the fastest way to copy it out)
        pi = model_part.ProcessInfo
        els = model_part.Elements
        first = next(iter(els)).CalculateOnIntegrationPoints(variable, pi)[0]
        k = 1 if isinstance(first, (int, float)) else len(first)
        values = (e.CalculateOnIntegrationPoints(variable, pi)[0] for e in els)
        if k == 1:
            return np.fromiter(values, dtype=np.float64, count=n)
        if k == 3:
            a = np.array([(v[0], v[1], v[2]) for v in values], dtype=np.float64)
        elif k == 6:
            a = np.array([(v[0], v[1], v[2], v[3], v[4], v[5]) for v in values], dtype=np.float64)
        else:
            a = np.array([[v[c] for c in range(k)] for v in values], dtype=np.float64)
    return a[:, 0] if a.shape[1] == 1 else a


def nodal(nodes, variable) -> np.ndarray:
    """A nodal solution-step variable of every node of ``nodes`` (in the container's order), shape (n,)
    or (n, 3)."""
    k = _components(variable)
    if k == 1:
        return np.asarray(_VU.GetSolutionStepValuesVector(nodes, variable, 0), dtype=np.float64).copy()
    return np.asarray(_VU.GetSolutionStepValuesVector(nodes, variable, 0, k), dtype=np.float64).reshape(-1, k).copy()


def set_nodal(nodes, variable, values) -> None:
    """Write a nodal solution-step variable of every node of ``nodes`` from an array (n,) or (n, 3)."""
    flat = np.ascontiguousarray(values, dtype=np.float64).ravel()
    _VU.SetSolutionStepValuesVector(nodes, variable, KM.Vector(flat), 0)


def variable(name):
    """A KRATOS variable by name, from the core or the MPM application."""
    for mod in (KM, MPM):
        if hasattr(mod, name):
            return getattr(mod, name)
    raise AttributeError(f"dampm: KRATOS has no variable {name}")


class NodalField:
    """Read and write one historical nodal variable of a node container as an (n, k) array, every step
    (a tensor adaptor in KRATOS 10, ``VariableUtils`` in 9)."""

    def __init__(self, nodes, var, k: int):
        self.nodes, self.var, self.k = nodes, var, k
        ta = getattr(KM, "TensorAdaptors", None)
        self._ta = ta.HistoricalVariableTensorAdaptor(nodes, var) if ta is not None and hasattr(
            ta, "HistoricalVariableTensorAdaptor") else None

    def get(self) -> np.ndarray:
        if self._ta is not None:
            self._ta.CollectData()
            return np.array(self._ta.data, dtype=np.float64).reshape(-1, self.k)
        if self.k == 1:
            return np.asarray(_VU.GetSolutionStepValuesVector(self.nodes, self.var, 0), dtype=np.float64).reshape(-1, 1)
        return np.asarray(_VU.GetSolutionStepValuesVector(self.nodes, self.var, 0, self.k),
                          dtype=np.float64).reshape(-1, self.k)

    def set(self, a):
        a = np.ascontiguousarray(a, dtype=np.float64)
        if self._ta is not None:
            self._ta.data[:] = a.reshape(self._ta.data.shape)
            self._ta.StoreData()
            return
        _VU.SetSolutionStepValuesVector(self.nodes, self.var, KM.Vector(a.ravel()), 0)


def node_ids(nodes) -> np.ndarray:
    return np.fromiter((nd.Id for nd in nodes), dtype=np.int64)


def element_ids(model_part) -> np.ndarray:
    return np.fromiter((e.Id for e in model_part.Elements), dtype=np.int64, count=model_part.NumberOfElements())


def load_points(deck=".") -> np.ndarray:
    return np.load(Path(deck) / "state" / "points.npy")


def local_positions(state, grid) -> np.ndarray:
    """Deck (local) coordinates of the state's points (map frame in the state; the local frame is the
    map minus the grid's origin, rotated by its angle, as the deck writer computes the body elements)."""
    return grid.to_local(np.array(state["position"], dtype=np.float64))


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
        self.version = 0

    def update(self) -> np.ndarray:
        n = self.mp.NumberOfElements()
        if n != self.count:
            self.rows = element_ids(self.mp) - self.first
            self.count = n
            self.version += 1
        return self.rows


def params_dict(settings) -> dict:
    """A KRATOS Parameters object as a plain dictionary."""
    return json.loads(settings.WriteJsonString())


def write_text_atomic(path, text: str) -> None:
    """Write a text file through a temporary file and a rename (never a half-written file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


# --- ParaView output (VTK XML UnstructuredGrid of vertices, numpy only) --------------------------

def write_vtu_points(path, points, point_data: dict) -> None:
    """Write points as VTK vertices with point data (binary, base64-inlined; ParaView and meshio read it).

    Parameters
    ----------
    path : path of the ``.vtu`` file (written atomically)
    points : ndarray, shape (n, 3)
    point_data : dict of name -> ndarray, shape (n,) or (n, k), float64 or int
    """
    import base64
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(points)

    def arr(a, name=None, dtype=None, ncomp=None):
        a = np.ascontiguousarray(a, dtype=dtype or (np.float64 if np.asarray(a).dtype.kind == "f" else np.int64))
        raw = a.tobytes()
        blob = base64.b64encode(np.array([len(raw)], dtype=np.uint64).tobytes() + raw).decode()
        vtype = {"float64": "Float64", "int64": "Int64", "uint8": "UInt8"}[a.dtype.name]
        k = ncomp or (1 if a.ndim == 1 else a.shape[1])
        nm = f' Name="{name}"' if name else ""
        nc = f' NumberOfComponents="{k}"' if k > 1 else ""
        return (f'        <DataArray type="{vtype}"{nm}{nc} format="binary">\n'
                f"          {blob}\n        </DataArray>\n")

    parts = ['<?xml version="1.0"?>\n',
             '<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n',
             "  <UnstructuredGrid>\n", f'    <Piece NumberOfPoints="{n}" NumberOfCells="{n}">\n',
             "      <Points>\n", arr(points, ncomp=3), "      </Points>\n", "      <Cells>\n",
             arr(np.arange(n, dtype=np.int64), "connectivity"), arr(np.arange(1, n + 1, dtype=np.int64), "offsets"),
             arr(np.ones(n, dtype=np.uint8), "types", dtype=np.uint8), "      </Cells>\n", "      <PointData>\n"]
    for name, a in point_data.items():
        a = np.asarray(a)
        parts.append(arr(a.reshape(n, -1) if a.ndim > 1 else a.reshape(n), name))
    parts += ["      </PointData>\n", "    </Piece>\n", "  </UnstructuredGrid>\n", "</VTKFile>\n"]
    write_text_atomic(path, "".join(parts))


__all__ = ["KM", "MPM", "GENERATION", "HAS_TENSOR_ADAPTORS", "gauss", "nodal", "set_nodal", "variable", "NodalField",
           "node_ids",
           "element_ids", "load_grid", "load_points", "local_positions", "PointTracker", "params_dict",
           "write_text_atomic", "write_vtu_points"]
