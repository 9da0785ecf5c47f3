"""The terrain-following background grid of a KRATOS deck (numpy only: the deck's processes use it).

Geometry (the one place it is stated)
-------------------------------------
The grid lives in the deck's *local frame*: map coordinates minus ``origin``, rotated by ``-angle``
about the vertical (``angle`` counter-clockwise from the map's x axis, radians), z unchanged::

    local = R(-angle) (map_xy - origin),        map_xy = origin + R(angle) local

so that the grid can be aligned with a barrier's faces. In the local frame the grid is a tensor
product of node lines ``xs[0..nx]`` and ``ys[0..ny]`` (increasing; uniform ``x0 + i*h`` by default, or
piecewise uniform so that node planes fall exactly on the 3D region's edges and the barrier's faces).
Plan node ``(i, j)`` is at ``(xs[i], ys[j])``; its ground elevation is ``zb[j, i]`` (the DTM
interpolated bilinearly, lowered locally where a material point would otherwise sit below the grid). Node ``(i, j, k)``,
``k = 0..nz``, is at elevation ``zb[j, i] + levels[k]``: node columns are vertical and every node layer
follows the ground at a constant height ``levels[k]`` above it (``levels[0] = 0``; uniform layers
``levels[k] = k*dz`` or graded ones, fine near the ground). Element ``(i, j, k)`` is the hexahedron
(``Element3D8N``) between layers ``k`` and ``k+1`` over column ``(i, j)``; its trilinear map is
``x = xs[i] + ξ Δx_i``, ``y = ys[j] + η Δy_j``, ``z = B(ξ, η) + levels[k] + ζ (levels[k+1] - levels[k])``
with ``B`` the bilinear ground of the column, so a point's element and local coordinates have a closed
form (:meth:`TerrainGrid.locate`), identical to KRATOS's isoparametric map of the same hexahedron.

Ids (1-based, as KRATOS wants): node ``1 + i + (nx+1)*(j + (ny+1)*k)``, element
``1 + i + nx*(j + ny*k)``. Node order in an element: the lower face ``(i,j) (i+1,j) (i+1,j+1) (i,j+1)``
counter-clockwise seen from above, then the upper face in the same order.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

#: local node offsets (di, dj, dk) of the 8 element nodes, in KRATOS hexahedron order
HEX_OFFSETS = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0),
                        (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)], dtype=np.int64)


def _cell_of(lines, x):
    """Cell index and local coordinate in [0, 1] of ``x`` on the node lines ``lines`` (clamped)."""
    n = len(lines) - 1
    i = np.clip(np.searchsorted(lines, x, side="right") - 1, 0, max(n - 1, 0))
    w = lines[np.minimum(i + 1, n)] - lines[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(w > 0, (x - lines[i]) / w, 0.0)
    return i, np.clip(a, 0.0, 1.0)


def bilinear_grid(z, x, y, xs, ys):
    """Bilinear interpolation of node values ``z[j, i]`` on node lines ``xs``, ``ys`` at points ``x, y``
    (1D arrays); clamped to the grid outside it."""
    ny1, nx1 = z.shape
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    i, a = _cell_of(xs, x)
    j, b = _cell_of(ys, y)
    i1, j1 = np.minimum(i + 1, nx1 - 1), np.minimum(j + 1, ny1 - 1)
    return ((1 - a) * (1 - b) * z[j, i] + a * (1 - b) * z[j, i1] + a * b * z[j1, i1] + (1 - a) * b * z[j1, i])


@dataclasses.dataclass
class TerrainGrid:
    """A terrain-following hexahedral grid (see the module docstring for the geometry).

    Attributes
    ----------
    x0, y0 : float, m
        Local plan coordinates of node (0, 0).
    h : float, m
        Plan cell size (of a uniform grid; ``xs``/``ys`` override it).
    dz : float, m
        Height of the bottom layer (all layers for a uniform grid).
    nx, ny, nz : int
        Cells along x, y and up.
    zb : ndarray, shape (ny+1, nx+1), m
        Ground elevation of the node columns.
    origin : (float, float), map m
        Map coordinates of the local origin.
    levels : ndarray, shape (nz+1,), m, optional
        Heights of the node layers above the ground (default ``k * dz``).
    angle : float, rad
        Rotation of the local frame, counter-clockwise from the map's x axis.
    xs, ys : ndarray, shapes (nx+1,), (ny+1,), m, optional
        Node lines (default ``x0 + i*h``, ``y0 + j*h``).
    """

    x0: float
    y0: float
    h: float
    dz: float
    nx: int
    ny: int
    nz: int
    zb: np.ndarray
    origin: tuple = (0.0, 0.0)
    levels: np.ndarray | None = None
    angle: float = 0.0
    xs: np.ndarray | None = None
    ys: np.ndarray | None = None

    def __post_init__(self):
        self.zb = np.ascontiguousarray(self.zb, dtype=np.float64)
        if self.zb.shape != (self.ny + 1, self.nx + 1):
            raise ValueError(f"zb must have shape {(self.ny + 1, self.nx + 1)}, got {self.zb.shape}")
        if self.levels is None:
            self.levels = self.dz * np.arange(self.nz + 1, dtype=np.float64)
        self.levels = np.ascontiguousarray(self.levels, dtype=np.float64)
        if self.levels.shape != (self.nz + 1,) or self.levels[0] != 0.0 or np.any(np.diff(self.levels) <= 0):
            raise ValueError("levels must be nz+1 increasing heights starting at 0")
        self.dz = float(self.levels[1] - self.levels[0])
        self.layer = np.diff(self.levels)
        self.uniform = bool(np.allclose(self.layer, self.layer[0], rtol=1e-12, atol=0.0))
        self.angle = float(self.angle)
        self._c, self._s = math.cos(self.angle), math.sin(self.angle)
        if self.xs is None:
            self.xs = self.x0 + self.h * np.arange(self.nx + 1, dtype=np.float64)
        if self.ys is None:
            self.ys = self.y0 + self.h * np.arange(self.ny + 1, dtype=np.float64)
        self.xs = np.ascontiguousarray(self.xs, dtype=np.float64)
        self.ys = np.ascontiguousarray(self.ys, dtype=np.float64)
        if self.xs.shape != (self.nx + 1,) or self.ys.shape != (self.ny + 1,) or np.any(np.diff(self.xs) <= 0) \
                or np.any(np.diff(self.ys) <= 0):
            raise ValueError("xs, ys must be nx+1, ny+1 increasing node lines")
        self.x0, self.y0 = float(self.xs[0]), float(self.ys[0])
        self.hx, self.hy = np.diff(self.xs), np.diff(self.ys)
        self.uniform_plan = bool(np.allclose(self.hx, self.h, rtol=1e-9, atol=0) and np.allclose(self.hy, self.h, rtol=1e-9, atol=0))

    # --- sizes ----------------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return (self.nx + 1) * (self.ny + 1) * (self.nz + 1)

    @property
    def n_elements(self) -> int:
        return self.nx * self.ny * self.nz

    @property
    def height(self) -> float:
        """Height of the grid above the ground [m]."""
        return float(self.levels[-1])

    @property
    def bounds_local(self):
        """(xmin, ymin, xmax, ymax) of the plan rectangle, local coordinates."""
        return (float(self.xs[0]), float(self.ys[0]), float(self.xs[-1]), float(self.ys[-1]))

    @property
    def h_min(self) -> float:
        """Smallest plan cell size [m]."""
        return float(min(self.hx.min(), self.hy.min()))

    def column_of(self, x, y):
        """Plan cell (i, j) of local points (clamped to the grid)."""
        return _cell_of(self.xs, np.asarray(x, float))[0], _cell_of(self.ys, np.asarray(y, float))[0]

    @property
    def corners_map(self) -> np.ndarray:
        """Map coordinates of the plan rectangle's corners, shape (4, 2), counter-clockwise."""
        a, b, c, d = self.bounds_local
        return self.to_map(np.array([[a, b], [c, b], [c, d], [a, d]], float))

    @property
    def bounds_map(self):
        """(xmin, ymin, xmax, ymax) of the plan rectangle in map coordinates (its bounding box)."""
        c = self.corners_map
        return (float(c[:, 0].min()), float(c[:, 1].min()), float(c[:, 0].max()), float(c[:, 1].max()))

    # --- frames -----------------------------------------------------------------------------------
    def to_local(self, xy):
        """Local plan coordinates of map points, shape (..., 2) (or (..., 3): z passes through)."""
        a = np.array(xy, dtype=np.float64, copy=True)
        dx, dy = a[..., 0] - self.origin[0], a[..., 1] - self.origin[1]
        a[..., 0] = self._c * dx + self._s * dy
        a[..., 1] = -self._s * dx + self._c * dy
        return a

    def to_map(self, xy):
        """Map coordinates of local points, shape (..., 2) (or (..., 3): z passes through)."""
        a = np.array(xy, dtype=np.float64, copy=True)
        x, y = a[..., 0].copy(), a[..., 1].copy()
        a[..., 0] = self.origin[0] + self._c * x - self._s * y
        a[..., 1] = self.origin[1] + self._s * x + self._c * y
        return a

    def vector_to_local(self, v):
        """Rotate map-frame vectors (..., 3) into the local frame."""
        a = np.array(v, dtype=np.float64, copy=True)
        x, y = a[..., 0].copy(), a[..., 1].copy()
        a[..., 0] = self._c * x + self._s * y
        a[..., 1] = -self._s * x + self._c * y
        return a

    def vector_to_map(self, v):
        """Rotate local-frame vectors (..., 3) into the map frame."""
        a = np.array(v, dtype=np.float64, copy=True)
        x, y = a[..., 0].copy(), a[..., 1].copy()
        a[..., 0] = self._c * x - self._s * y
        a[..., 1] = self._s * x + self._c * y
        return a

    def stress_to_map(self, s):
        """Rotate Voigt stresses (..., 6) (xx, yy, zz, xy, yz, xz) from the local to the map frame."""
        return self._rotate_stress(s, self.angle)

    def stress_to_local(self, s):
        """Rotate Voigt stresses (..., 6) from the map to the local frame."""
        return self._rotate_stress(s, -self.angle)

    @staticmethod
    def _rotate_stress(s, angle):
        s = np.asarray(s, float)
        if angle == 0.0:
            return s.copy()
        c, si = math.cos(angle), math.sin(angle)
        T = np.empty(s.shape[:-1] + (3, 3))
        T[..., 0, 0], T[..., 1, 1], T[..., 2, 2] = s[..., 0], s[..., 1], s[..., 2]
        T[..., 0, 1] = T[..., 1, 0] = s[..., 3]
        T[..., 1, 2] = T[..., 2, 1] = s[..., 4]
        T[..., 0, 2] = T[..., 2, 0] = s[..., 5]
        R = np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])
        M = R @ T @ R.T
        return np.stack([M[..., 0, 0], M[..., 1, 1], M[..., 2, 2], M[..., 0, 1], M[..., 1, 2], M[..., 0, 2]], axis=-1)

    # --- ids and coordinates --------------------------------------------------------------------
    def node_id(self, i, j, k):
        return 1 + np.asarray(i) + (self.nx + 1) * (np.asarray(j) + (self.ny + 1) * np.asarray(k))

    def node_ijk(self, node_id):
        n = np.asarray(node_id) - 1
        i = n % (self.nx + 1)
        j = (n // (self.nx + 1)) % (self.ny + 1)
        k = n // ((self.nx + 1) * (self.ny + 1))
        return i, j, k

    def node_coordinates(self) -> np.ndarray:
        """Local coordinates of all nodes in id order, shape (n_nodes, 3)."""
        k, j, i = np.meshgrid(np.arange(self.nz + 1), np.arange(self.ny + 1), np.arange(self.nx + 1), indexing="ij")
        x = self.xs[i]
        y = self.ys[j]
        z = self.zb[j, i] + self.levels[k]
        return np.column_stack([x.ravel(), y.ravel(), z.ravel()])

    def connectivity(self) -> np.ndarray:
        """Node ids of every element in id order, shape (n_elements, 8)."""
        k, j, i = np.meshgrid(np.arange(self.nz), np.arange(self.ny), np.arange(self.nx), indexing="ij")
        i, j, k = i.ravel(), j.ravel(), k.ravel()
        return np.stack([self.node_id(i + a, j + b, k + c) for a, b, c in HEX_OFFSETS], axis=1)

    def ground_at(self, x, y):
        """Elevation of the grid's bottom face at local plan points (bilinear over each column;
        clamped to the grid outside it)."""
        return bilinear_grid(self.zb, np.ravel(x), np.ravel(y), self.xs, self.ys)

    def ground_normals(self) -> np.ndarray:
        """Unit normals of the bottom surface at the plan nodes (local frame), shape ((ny+1)*(nx+1), 3),
        in node-id order of the bottom layer: from central differences of ``zb`` (one-sided at the edges)."""
        gy, gx = (np.gradient(self.zb, self.ys, self.xs) if min(self.zb.shape) > 1
                  else (np.zeros_like(self.zb), np.zeros_like(self.zb)))
        n = np.stack([-gx.ravel(), -gy.ravel(), np.ones(self.zb.size)], axis=1)
        return n / np.linalg.norm(n, axis=1)[:, None]

    def ground_face_normals(self) -> np.ndarray:
        """Unit normals of the (up to four) bottom faces around each plan node (local frame), shape
        ((ny+1)*(nx+1), 4, 3) in node-id order of the bottom layer; zero where a node has no such cell
        (the grid's edges). A face's normal is that of its mean plane."""
        z = self.zb
        dzdx = ((z[:-1, 1:] - z[:-1, :-1]) + (z[1:, 1:] - z[1:, :-1])) / (2.0 * self.hx[None, :])
        dzdy = ((z[1:, :-1] - z[:-1, :-1]) + (z[1:, 1:] - z[:-1, 1:])) / (2.0 * self.hy[:, None])
        n = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], axis=-1)
        n /= np.linalg.norm(n, axis=-1)[..., None]
        out = np.zeros((self.ny + 1, self.nx + 1, 4, 3))
        out[1:, 1:, 0] = n          # the cell to the south-west of the node
        out[1:, :-1, 1] = n         # south-east
        out[:-1, 1:, 2] = n         # north-west
        out[:-1, :-1, 3] = n        # north-east
        return out.reshape(-1, 4, 3)

    def _layer_of(self, s):
        """Layer index and local ζ of heights ``s`` above the ground (clamped inside)."""
        if self.uniform:
            fz = s / self.dz
            k = np.floor(fz).astype(np.int64)
            k = np.where(fz == self.nz, self.nz - 1, k)
            kc = np.clip(k, 0, self.nz - 1)
            return k, kc, fz - kc, np.full(s.shape, self.dz)
        k = np.searchsorted(self.levels, s, side="right") - 1
        k = np.where(s == self.levels[-1], self.nz - 1, k)
        kc = np.clip(k, 0, self.nz - 1)
        dzk = self.layer[kc]
        return k, kc, (s - self.levels[kc]) / dzk, dzk

    def node_plan_areas(self) -> np.ndarray:
        """Plan (horizontal) area of each node column's tributary rectangle, shape (ny+1, nx+1) [m2]:
        half of each adjacent cell along each axis (a quarter cell at a corner)."""
        ax = np.zeros(self.nx + 1)
        ax[:-1] += 0.5 * self.hx
        ax[1:] += 0.5 * self.hx
        ay = np.zeros(self.ny + 1)
        ay[:-1] += 0.5 * self.hy
        ay[1:] += 0.5 * self.hy
        return ay[:, None] * ax[None, :]

    def plan_depth(self, x, y, volume) -> np.ndarray:
        """Vertical depth of material over each node column, shape (ny+1, nx+1) [m].

        The points' volumes spread onto the plan nodes with the bilinear hat functions of the plan cells
        and divided by the nodes' tributary areas, ``h_a = Σ_p V_p N_a(x_p, y_p) / A_a`` — the nodal
        thickness of the depth-averaged solver's P2G (``Σ V N / A``), here of a 3D point cloud: the total
        volume is kept (``Σ_a h_a A_a = Σ_p V_p`` for points inside the plan), and a layer of uniform
        depth ``H`` sampled on a regular lattice gives ``H`` at the nodes it covers. Points outside the
        plan are clamped onto its edge (their volume is kept).

        Parameters
        ----------
        x, y : ndarray (n,), m
            Local plan coordinates of the points.
        volume : ndarray (n,), m3
            Their volumes.
        """
        x = np.ravel(np.asarray(x, float))
        y = np.ravel(np.asarray(y, float))
        v = np.ravel(np.asarray(volume, float))
        nx1, ny1 = self.nx + 1, self.ny + 1
        acc = np.zeros(ny1 * nx1)
        if len(x):
            i, a = _cell_of(self.xs, x)
            j, b = _cell_of(self.ys, y)
            i1, j1 = np.minimum(i + 1, nx1 - 1), np.minimum(j + 1, ny1 - 1)
            for jj, ii, w in ((j, i, (1 - a) * (1 - b)), (j, i1, a * (1 - b)), (j1, i, (1 - a) * b), (j1, i1, a * b)):
                acc += np.bincount(jj * nx1 + ii, weights=v * w, minlength=ny1 * nx1)
        return acc.reshape(ny1, nx1) / self.node_plan_areas()

    # --- point location and shape functions -------------------------------------------------------
    def cell_index(self, pos):
        """Whether points (local coordinates) are inside the grid, and their 0-based element index
        (-1 outside). The cheap part of :meth:`locate` (no shape functions)."""
        pos = np.asarray(pos, float).reshape(-1, 3)
        i, j = self.column_of(pos[:, 0], pos[:, 1])
        ok = ((pos[:, 0] >= self.xs[0]) & (pos[:, 0] <= self.xs[-1]) & (pos[:, 1] >= self.ys[0])
              & (pos[:, 1] <= self.ys[-1]))
        s = pos[:, 2] - self.ground_at(pos[:, 0], pos[:, 1])
        k = self._layer_of(s)[0]
        ok &= (s >= 0) & (s <= self.levels[-1])
        el = np.where(ok, np.clip(i, 0, self.nx - 1) + self.nx * (np.clip(j, 0, self.ny - 1)
                                                                 + self.ny * np.clip(k, 0, self.nz - 1)), -1)
        return ok, el

    def locate(self, pos, gradients: bool = True):
        """Element and trilinear shape functions of points.

        Parameters
        ----------
        pos : ndarray, shape (n, 3), local coordinates, m
        gradients : bool
            Also compute ∇N (else ``dN`` is None).

        Returns
        -------
        inside : ndarray of bool, shape (n,)
            Points inside the grid (the others get element -1 and zero weights).
        element : ndarray of int, shape (n,)
            0-based element index (id - 1).
        nodes : ndarray of int, shape (n, 8)
            Node ids of the element (0 outside).
        N : ndarray, shape (n, 8)
            Shape function values at the points.
        dN : ndarray, shape (n, 8, 3), 1/m
            Their gradients ∇N_a(x_p) in the local frame.
        """
        pos = np.asarray(pos, float).reshape(-1, 3)
        px, py = pos[:, 0], pos[:, 1]
        ok = (px >= self.xs[0]) & (px <= self.xs[-1]) & (py >= self.ys[0]) & (py <= self.ys[-1])
        ic, xi = _cell_of(self.xs, px)   # points on the far faces belong to the last cell
        jc, eta = _cell_of(self.ys, py)
        hx, hy = self.hx[ic], self.hy[jc]
        zb = self.zb
        z00, z10, z11, z01 = zb[jc, ic], zb[jc, ic + 1], zb[jc + 1, ic + 1], zb[jc + 1, ic]
        B = (1 - xi) * (1 - eta) * z00 + xi * (1 - eta) * z10 + xi * eta * z11 + (1 - xi) * eta * z01
        k, kc, zeta, dzk = self._layer_of(pos[:, 2] - B)
        ok &= (k >= 0) & (k < self.nz)
        # 1D linear shapes per local axis, for offset 0 and 1
        sx = np.stack([1 - xi, xi], axis=1)
        sy = np.stack([1 - eta, eta], axis=1)
        sz = np.stack([1 - zeta, zeta], axis=1)
        a, b, c = HEX_OFFSETS[:, 0], HEX_OFFSETS[:, 1], HEX_OFFSETS[:, 2]
        N = sx[:, a] * sy[:, b] * sz[:, c]
        dN = None
        if gradients:
            d = np.array([-1.0, 1.0])
            dB_dxi = (1 - eta) * (z10 - z00) + eta * (z11 - z01)
            dB_deta = (1 - xi) * (z01 - z00) + xi * (z11 - z10)
            dN_dxi = d[a] * sy[:, b] * sz[:, c]
            dN_deta = sx[:, a] * d[b] * sz[:, c]
            dN_dzeta = sx[:, a] * sy[:, b] * d[c]
            # chain rule: ξ = (x - xs[i])/Δx_i, η likewise, ζ = (z - B(ξ, η) - levels[k])/dz_k
            dzeta_dx = -dB_dxi / (hx * dzk)
            dzeta_dy = -dB_deta / (hy * dzk)
            dN = np.empty(N.shape + (3,))
            dN[:, :, 0] = dN_dxi / hx[:, None] + dN_dzeta * dzeta_dx[:, None]
            dN[:, :, 1] = dN_deta / hy[:, None] + dN_dzeta * dzeta_dy[:, None]
            dN[:, :, 2] = dN_dzeta / dzk[:, None]
            dN[~ok] = 0.0
        base = self.node_id(ic, jc, kc)
        step = np.array([self.node_id(o[0], o[1], o[2]) - 1 for o in HEX_OFFSETS])
        nodes = base[:, None] + step[None, :]
        element = ic + self.nx * (jc + self.ny * kc)
        element = np.where(ok, element, -1)
        N[~ok] = 0.0
        nodes[~ok] = 0
        return ok, element, nodes, N, dN

    # --- serialisation (the processes rebuild the grid from the deck) ----------------------------
    def to_dict(self) -> dict:
        d = {"x0": self.x0, "y0": self.y0, "h": self.h, "dz": self.dz, "nx": self.nx, "ny": self.ny,
             "nz": self.nz, "origin": list(self.origin)}
        if not self.uniform:
            d["levels"] = [float(v) for v in self.levels]
        if self.angle != 0.0:
            d["angle"] = self.angle
        if not self.uniform_plan:
            d["xs"] = [float(v) for v in self.xs]
            d["ys"] = [float(v) for v in self.ys]
        return d

    @classmethod
    def from_dict(cls, d: dict, zb) -> "TerrainGrid":
        return cls(float(d["x0"]), float(d["y0"]), float(d["h"]), float(d["dz"]), int(d["nx"]), int(d["ny"]),
                   int(d["nz"]), zb, tuple(d.get("origin", (0.0, 0.0))),
                   np.asarray(d["levels"], float) if "levels" in d else None, float(d.get("angle", 0.0)),
                   np.asarray(d["xs"], float) if "xs" in d else None, np.asarray(d["ys"], float) if "ys" in d else None)


def load_grid(deck=".") -> TerrainGrid:
    """The grid of a deck folder (``state/grid.json`` and ``state/grid_ground.npy``); needs no KRATOS."""
    deck = Path(deck)
    meta = json.loads((deck / "state" / "grid.json").read_text())
    return TerrainGrid.from_dict(meta, np.load(deck / "state" / "grid_ground.npy"))
