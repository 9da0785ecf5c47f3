"""Where the columns go inside the release zone Ψ: the samplings of Algorithm 1.

Every sampler returns positions and plan-view areas whose sum is the area of Ψ (to round-off), so
that volume is conserved by construction, and a particle count that does not depend on the raster
resolution.

- ``lattice`` (default): square cells of side ``s``; a cell wholly inside Ψ gives one particle at
  its centre with area ``s²``; a cell cut by ∂Ψ gives one particle at the centroid of the cut
  ``cell ∩ Ψ`` with that exact area. For a smooth thickness the volume error against the exact integral
  is then O(s²) (midpoint rule).
- ``jitter``: stratified random — one uniform point in each ``cell ∩ Ψ``, same areas as the lattice.
- ``halton`` / ``sobol``: N scrambled low-discrepancy points inside Ψ, each of area ``|Ψ| / N``.
- ``gradient``: the lattice, with cells where the terrain slope exceeds a threshold split into
  ``f × f`` sub-cells (more particles where the flow accelerates).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import InputError
from ..kernels.columns import lattice_columns
from ..kernels.interp import bilinear


@dataclasses.dataclass
class Samples:
    """Particle positions and areas.

    Attributes
    ----------
    position : ndarray, shape (n, 2), m
    area : ndarray, shape (n,), m²
    spacing : float, m
        Lattice spacing (nominal spacing ``sqrt(|Ψ|/n)`` for the point samplings).
    boundary : int
        Number of particles in cells cut by ∂Ψ.
    """

    position: np.ndarray
    area: np.ndarray
    spacing: float
    boundary: int = 0
    height: np.ndarray | None = None  #: bilinear heights, when the sampler was asked to fill them (fused pass)


@dataclasses.dataclass
class Lattice:
    """A square lattice over a bounding box, in raster order (row 0 at the north)."""

    xmin: float
    ymax: float
    s: float
    rows: int
    cols: int

    @classmethod
    def over(cls, bounds, s):
        xmin, ymin, xmax, ymax = bounds
        cols = max(1, math.ceil((xmax - xmin) / s - 1e-9))
        rows = max(1, math.ceil((ymax - ymin) / s - 1e-9))
        return cls(xmin, ymax, s, rows, cols)

    @property
    def transform(self):
        from affine import Affine
        return Affine(self.s, 0.0, self.xmin, 0.0, -self.s, self.ymax)

    def boxes(self, r, c):
        import shapely
        x0 = self.xmin + c * self.s
        y1 = self.ymax - r * self.s
        return shapely.box(x0, y1 - self.s, x0 + self.s, y1)


def _rasterize(geom, lat: Lattice, all_touched=False):
    from rasterio.features import rasterize
    return rasterize([(geom, 1)], out_shape=(lat.rows, lat.cols), transform=lat.transform, fill=0,
                     all_touched=all_touched, dtype="uint8")


def _split_cells(polygon, lat: Lattice):
    """Interior mask and the cut cells (row, col) of a lattice against Ψ."""
    import shapely
    edge = _rasterize(shapely.boundary(polygon), lat, all_touched=True)
    r0, c0 = np.nonzero(edge)
    # grow the cells touched by ∂Ψ by one cell in each direction (a safety margin for GDAL's line walk)
    d = np.array([-1, 0, 1])
    rr = (r0[:, None, None] + d[None, :, None] + 0 * d[None, None, :]).ravel()
    cc = (c0[:, None, None] + 0 * d[None, :, None] + d[None, None, :]).ravel()
    ok = (rr >= 0) & (rr < lat.rows) & (cc >= 0) & (cc < lat.cols)
    flat = np.unique(rr[ok] * lat.cols + cc[ok])
    rr, cc = flat // lat.cols, flat % lat.cols
    interior = _rasterize(polygon, lat)
    interior[rr, cc] = 0
    return interior, rr, cc


def _cut_cells(polygon, lat: Lattice, rr, cc):
    """Exact ``cell ∩ Ψ`` of the candidate cells: (geometries, areas, rows, cols) of the non-empty ones.

    Candidates wholly inside Ψ (a prepared-geometry test) keep their box; only the cells that ∂Ψ
    really cuts are intersected.
    """
    import shapely
    shapely.prepare(polygon)
    boxes = lat.boxes(rr, cc)
    full = shapely.contains_properly(polygon, boxes)
    touch = ~full & shapely.intersects(polygon, boxes)
    cut = boxes.copy()
    cut[touch] = shapely.intersection(boxes[touch], polygon)
    area = np.where(full, lat.s * lat.s, 0.0)
    area[touch] = shapely.area(cut[touch])
    keep = area > 1e-12 * lat.s * lat.s
    return cut[keep], area[keep], rr[keep], cc[keep]


def lattice(polygon, spacing: float, thickness=None) -> Samples:
    """Regular lattice sampling of Ψ (see the module docstring).

    Parameters
    ----------
    polygon : shapely Polygon or MultiPolygon
    spacing : float, m
    thickness : tuple (field, x0, y0, dx, dy), optional
        A nodal field to interpolate bilinearly at the particles in the same pass (fills ``height``).
    """
    import shapely
    lat = Lattice.over(polygon.bounds, spacing)
    interior, rr, cc = _split_cells(polygon, lat)
    cut, carea, _, _ = _cut_cells(polygon, lat, rr, cc)
    n_in = int(np.count_nonzero(interior))
    n = n_in + len(cut)
    pos = np.empty((n, 2))
    area = np.empty(n)
    height = np.empty(n) if thickness is not None else None
    field, gx0, gy0, gdx, gdy = thickness if thickness is not None else (np.zeros((2, 2)), 0.0, 0.0, 1.0, 1.0)
    lattice_columns(interior, lat.xmin, lat.ymax, spacing, field, gx0, gy0, gdx, gdy, thickness is not None,
                    pos[:n_in], area[:n_in], height[:n_in] if height is not None else area[:0])
    if len(cut):
        pos[n_in:] = shapely.get_coordinates(shapely.centroid(cut))
        area[n_in:] = carea
        if height is not None:
            bilinear(field, pos[n_in:, 0], pos[n_in:, 1], x0=gx0, y0=gy0, dx=gdx, dy=gdy, out=height[n_in:])
    return Samples(pos, area, spacing, len(cut), height)


def jitter(polygon, spacing: float, seed: int = 0) -> Samples:
    """Stratified random sampling: one uniform point in each ``cell ∩ Ψ`` of the lattice."""
    import shapely
    rng = np.random.default_rng(seed)
    lat = Lattice.over(polygon.bounds, spacing)
    interior, rr, cc = _split_cells(polygon, lat)
    cut, carea, rk, ck = _cut_cells(polygon, lat, rr, cc)
    r, c = np.nonzero(interior)
    n_in = len(r)
    n = n_in + len(cut)
    pos = np.empty((n, 2))
    area = np.empty(n)
    u = rng.random((n_in, 2))
    pos[:n_in, 0] = lat.xmin + (c + u[:, 0]) * spacing
    pos[:n_in, 1] = lat.ymax - (r + u[:, 1]) * spacing
    area[:n_in] = spacing * spacing
    if len(cut):
        pts = shapely.get_coordinates(shapely.point_on_surface(cut))
        todo = np.arange(len(cut))
        for _ in range(32):  # rejection sampling inside each cut; few rounds suffice
            if not len(todo):
                break
            u = rng.random((len(todo), 2))
            x = lat.xmin + (ck[todo] + u[:, 0]) * spacing
            y = lat.ymax - (rk[todo] + u[:, 1]) * spacing
            ok = shapely.contains_xy(cut[todo], x, y)
            pts[todo[ok], 0] = x[ok]
            pts[todo[ok], 1] = y[ok]
            todo = todo[~ok]
        pos[n_in:] = pts
        area[n_in:] = carea
    return Samples(pos, area, spacing, len(cut))


def low_discrepancy(polygon, n: int, kind: str = "halton", seed: int = 0) -> Samples:
    """``n`` scrambled Halton or Sobol points inside Ψ, each of area ``|Ψ|/n``."""
    import shapely
    from scipy.stats import qmc
    xmin, ymin, xmax, ymax = polygon.bounds
    frac = polygon.area / ((xmax - xmin) * (ymax - ymin))
    eng = qmc.Halton(d=2, scramble=True, seed=seed) if kind == "halton" else qmc.Sobol(d=2, scramble=True, seed=seed)
    shapely.prepare(polygon)
    chunks, have = [], 0
    while have < n:
        m = int(1.1 * (n - have) / frac) + 64
        if kind == "sobol":
            m = 1 << max(6, math.ceil(math.log2(m)))
        u = eng.random(m)
        x = xmin + u[:, 0] * (xmax - xmin)
        y = ymin + u[:, 1] * (ymax - ymin)
        ok = shapely.contains_xy(polygon, x, y)
        chunks.append(np.column_stack([x[ok], y[ok]]))
        have += int(ok.sum())
    pos = np.concatenate(chunks)[:n]
    return Samples(np.ascontiguousarray(pos), np.full(n, polygon.area / n), math.sqrt(polygon.area / n), 0)


def gradient(polygon, n: int, slope_at, threshold: float, factor: int) -> Samples:
    """Lattice refined where the slope exceeds ``threshold``: steep interior cells split into factor² particles.

    Parameters
    ----------
    slope_at : callable (x, y) -> slope [rad]
    """
    import shapely
    base = math.sqrt(polygon.area / n)
    for it in range(3):  # the steep fraction depends on the base spacing only weakly
        lat = Lattice.over(polygon.bounds, base)
        interior, rr, cc = _split_cells(polygon, lat)
        r, c = np.nonzero(interior)
        xc = lat.xmin + (c + 0.5) * base
        yc = lat.ymax - (r + 0.5) * base
        steep = slope_at(xc, yc) > threshold
        frac = steep.sum() * base * base / polygon.area
        new = math.sqrt(polygon.area * (1 + frac * (factor * factor - 1)) / n)
        if abs(new - base) < 1e-3 * base or it == 2:
            break  # keep ``base`` the spacing of ``lat``: the cells below are that lattice's
        base = new
    cut, carea, _, _ = _cut_cells(polygon, lat, rr, cc)
    sub = base / factor
    offs = (np.arange(factor) + 0.5) * sub - 0.5 * base
    ox, oy = np.meshgrid(offs, offs)
    fine = (xc[steep, None] + ox.ravel()[None, :]).ravel(), (yc[steep, None] + oy.ravel()[None, :]).ravel()
    flat = ~steep
    pos = np.concatenate([np.column_stack([xc[flat], yc[flat]]), np.column_stack(fine),
                          shapely.get_coordinates(shapely.centroid(cut)).reshape(-1, 2)])
    area = np.concatenate([np.full(flat.sum(), base * base), np.full(len(fine[0]), sub * sub), carea])
    return Samples(np.ascontiguousarray(pos), area, base, len(cut))


def spacing_for(polygon, n: int) -> float:
    """Lattice spacing that gives about ``n`` particles in Ψ."""
    if n < 1:
        raise InputError(f"the number of particles must be at least 1, got {n}", field="particles.n")
    return math.sqrt(polygon.area / n)
