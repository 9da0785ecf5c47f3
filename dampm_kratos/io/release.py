"""The release zone Ψ and its thickness, from any of the inputs a study starts from.

Inputs (``release.kind``)
-------------------------
- ``polygons``: ESRI Shapefile or GeoJSON polygons, with a constant thickness or a thickness attribute;
- ``mask``: a raster whose non-zero pixels are Ψ (any integer or float type), with a constant thickness;
- ``thickness``: a raster of thickness [m]; Ψ is where it is > 0;
- ``surface``: a raster of the release surface elevation [m]; thickness = surface − Z where > 0;
- ``expression``: an analytic thickness h(x, y) (a restricted formula in case files, any callable in the
  API) over the polygons of ``path`` if given, else over the whole terrain footprint.

The thickness stored is always the **vertical** one; a slope-normal input ``d`` becomes ``h = d / cos θ``
with θ the terrain slope. ``release.direction = 'auto'`` (the default) reads a thickness taken from a
polygon attribute as slope-normal (AvaFrame's convention: its release thickness is the snow thickness
normal to the slope) and every other thickness (``release.thickness``, rasters, expressions) as vertical. For rasters the boundary ∂Ψ is the outline of the pixel region (holes kept),
and the nodes of the release grid are the pixel centres, as for the DTM.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from .terrain import Terrain, parse_crs, _open_raster, _check_orientation
from .vector import VECTOR_SUFFIXES, read_features, to_crs

RASTER_SUFFIXES = (".tif", ".tiff", ".asc", ".img", ".vrt")


@dataclasses.dataclass
class ReleaseZone:
    """Ψ with its vertical thickness.

    Attributes
    ----------
    polygon : shapely Polygon or MultiPolygon
        Ψ in the terrain's map coordinates.
    thickness : ndarray, shape (ny, nx), m
        Vertical thickness at the nodes of the release grid, extended outside Ψ by the nearest node
        inside Ψ (so that bilinear interpolation does not taper at ∂Ψ).
    inside : ndarray of bool, shape (ny, nx)
        Nodes in Ψ (the input data the conservation check sums over).
    x0, y0, dx, dy : float, m
        Release grid (node (0, 0) and spacing); the DTM grid unless a release raster has its own.
    exact : callable or None
        ``exact(x, y) -> h`` evaluated at particles instead of interpolating (analytic or constant input).
    exact_volume : float or None, m³
        ∫_Ψ h dA where it is known exactly: polygons (area × thickness, or the quadrature of d / cos θ for a
        slope-normal thickness d) and expressions (quadrature); None for raster releases.
    source : str
        One line describing the input.
    exact_source : str
        How ``exact_volume`` was obtained (named in the conservation check's message).
    direction : {'vertical', 'slope_normal'}
        How the input thickness was read (the stored one is always vertical).
    """

    polygon: object
    thickness: np.ndarray
    inside: np.ndarray
    x0: float
    y0: float
    dx: float
    dy: float
    exact: object = None
    exact_volume: float | None = None
    source: str = ""
    exact_source: str = ""
    direction: str = "vertical"

    @property
    def input_volume(self) -> float:
        """Σ h_i × pixel area over the nodes in Ψ [m³] (the paper's check against the input data)."""
        return float(np.sum(self.thickness[self.inside], dtype=np.float64) * self.dx * self.dy)

    def thickness_at(self, x, y, out=None, *, interpolate: bool | None = None):
        """Vertical thickness at points [m]: exact where known, else bilinear from the release grid."""
        from ..kernels.interp import bilinear
        if self.exact is not None and not interpolate:
            h = np.asarray(self.exact(x, y), dtype=float)
            if out is None:
                return np.broadcast_to(h, np.shape(x)).copy()
            out[...] = h
            return out
        return bilinear(self.thickness, x, y, x0=self.x0, y0=self.y0, dx=self.dx, dy=self.dy, out=out)


def _extend(thickness, inside, dx, dy):
    """Fill nodes outside Ψ with the value of the nearest node inside."""
    if inside.all():
        return thickness
    vals = thickness[inside]
    if len(vals) and (vals == vals[0]).all():     # one thickness (a polygon's attribute): any nearest node's
        return np.full_like(thickness, vals[0])   # value is this one
    from ..kernels.filters import nearest_valid_index
    return thickness[nearest_valid_index(inside, sampling=(dy, dx))]


def _check_values(h, inside, *, x0, y0, dx, dy, file, field):
    bad_nan = inside & ~np.isfinite(h)
    if bad_nan.any():
        j, i = np.argwhere(bad_nan)[0]
        raise InputError(f"{int(bad_nan.sum())} NaN thickness values inside the release zone "
                         f"(first at x={x0 + i * dx:.2f}, y={y0 + j * dy:.2f})", file=file, field=field,
                         fix="mark them as nodata or give finite values")
    neg = inside & (h < 0)
    if neg.any():
        j, i = np.argwhere(neg)[0]
        raise InputError(f"{int(neg.sum())} negative thickness values (min {np.nanmin(h[inside]):.4g} m, first at "
                         f"x={x0 + i * dx:.2f}, y={y0 + j * dy:.2f})", file=file, field=field,
                         fix="thickness must be >= 0; check the sign or the units of the input")


def _check_inside(polygon, terrain: Terrain, clip: bool, file):
    import shapely
    foot = shapely.box(*terrain.footprint)
    inside = polygon.intersection(foot)
    if inside.is_empty or inside.area <= 0:
        b = [round(v, 2) for v in polygon.bounds]
        t = [round(v, 2) for v in terrain.footprint]
        raise InputError(f"the release zone lies wholly outside the DTM (release bounds {b}, DTM bounds {t})",
                         file=file, field="release.path",
                         fix="check that the release and the DTM are in the same CRS and area")
    out = polygon.area - inside.area
    if out > 1e-9 * polygon.area:
        if not clip:
            raise InputError(f"{out:.1f} m² ({100 * out / polygon.area:.2f} %) of the release zone lies outside the DTM",
                             file=file, field="release.path",
                             fix="enlarge the DTM domain, or clip the release with release.clip = true (--clip)")
        return inside
    return polygon


def _same_crs(a, b) -> bool:
    if a is None or b is None:
        return True
    if a == b:
        return True
    ea, eb = a.to_epsg(), b.to_epsg()
    return ea is not None and ea == eb


def release_file_crs(path):
    """The CRS a release file declares (or None), to give an ESRI ASCII DTM without one its CRS."""
    path = Path(path)
    if path.suffix.lower() in VECTOR_SUFFIXES:
        if path.suffix.lower() == ".shp" and not path.with_suffix(".prj").exists():
            return None
        return read_features(path, field="release.path")[1]
    if path.exists():
        with _open_raster(path, "release.path") as src:
            return src.crs
    return None


def _kind_of(path: Path, kind: str) -> str:
    if kind != "auto":
        return kind
    suf = path.suffix.lower()
    if suf in VECTOR_SUFFIXES:
        return "polygons"
    if suf in RASTER_SUFFIXES:
        return "thickness"
    raise InputError(f"cannot tell the kind of release file from its extension '{suf}'", file=path,
                     field="release.kind", fix="set release.kind = polygons, mask, thickness or surface")


def build_release(terrain: Terrain, section, *, thickness_function=None) -> ReleaseZone:
    """Build Ψ and its thickness from a :class:`~dampm_kratos.config.cases.ReleaseSection`.

    Parameters
    ----------
    terrain : Terrain
    section : ReleaseSection
    thickness_function : callable, optional
        API alternative to ``section.expression``: ``h(x, y)`` [m] on arrays.
    """
    kind = section.kind
    if thickness_function is not None or section.expression:
        kind = "expression"
    elif section.path is None:
        raise InputError("a release needs a file (path) or an expression", field="release.path")
    else:
        kind = _kind_of(Path(section.path), kind)
    if kind == "expression":
        zone = _from_expression(terrain, section, thickness_function)
    elif kind == "polygons":
        zone = _from_polygons(terrain, section)
    else:
        zone = _from_raster(terrain, section, kind)
    if section.interpolate:
        zone.exact = None  # bilinear from the nodal values, as for a raster; the exact volume is still reported
    if not terrain.valid.all():
        off = zone.polygon.intersection(_invalid_region(terrain))
        if off.area > 1e-9 * zone.polygon.area:
            raise InputError(f"{off.area:.1f} m² of the release zone lies on nodata pixels of the DTM (outside the "
                             f"domain)", file=section.path, field="release.path",
                             fix="move the release onto valid terrain, or fill the DTM with terrain.nodata = 'nearest'")
    if zone.polygon.is_empty or zone.polygon.area <= 0 or not zone.inside.any():
        raise InputError(f"the release zone is empty ({zone.source})", file=section.path, field="release",
                         fix="check the mask / thickness values (Ψ is where they are > 0) or the polygons")
    return zone


def _invalid_region(terrain):
    import shapely
    from rasterio.features import shapes
    bad = (~terrain.valid)[::-1].astype(np.uint8)
    return shapely.union_all([shapely.geometry.shape(g) for g, v in shapes(bad, mask=bad.astype(bool),
                                                                           transform=terrain.transform) if v])


def _slope_normal_to_vertical(terrain, x, y, d):
    """h = d / cos θ at points (θ from the terrain gradient, bilinear)."""
    gx = terrain.interpolate(terrain.dzdx, x, y)
    gy = terrain.interpolate(terrain.dzdy, x, y)
    return d * np.sqrt(1.0 + gx * gx + gy * gy)


def _node_xy(terrain):
    X, Y = np.meshgrid(terrain.x, terrain.y)
    return X, Y


def _nodes_in(polygon, terrain):
    """Nodes (pixel centres) of the DTM grid inside the polygon (centre test), shape (ny, nx)."""
    from rasterio.features import rasterize
    m = rasterize([(polygon, 1)], out_shape=terrain.shape, transform=terrain.transform, fill=0, dtype="uint8")
    return m[::-1].astype(bool)


def _from_polygons(terrain, section):
    import shapely
    path = Path(section.path)
    feats, crs = read_features(path, crs=section.crs, field="release.path")
    polys = [(i, f) for i, f in enumerate(feats) if f.geometry.geom_type in ("Polygon", "MultiPolygon")]
    if not polys:
        kinds = sorted({f.geometry.geom_type for f in feats}) or ["no features"]
        raise InputError(f"no polygons in the file (found {', '.join(kinds)})", file=path, field="release.path",
                         fix="give a polygon layer, or a raster with release.kind = mask/thickness")
    if crs is None:
        crs = terrain.crs
    if not _same_crs(crs, terrain.crs):
        if not section.reproject:
            raise InputError(f"CRS mismatch: the release is in {crs.to_string()}, the DTM in {terrain.crs.to_string()}",
                             file=path, field="crs",
                             fix="reproject the release with release.reproject = true (--reproject), or give both in one CRS")
    geoms, values = [], []
    for i, f in polys:
        g = f.geometry if _same_crs(crs, terrain.crs) else to_crs(f.geometry, crs, terrain.crs)
        if not g.is_valid:
            g = shapely.make_valid(g)
        if section.thickness is not None:
            t = section.thickness
        else:
            attr = section.thickness_attribute
            if attr not in f.attributes:
                raise InputError(f"feature {i} has no thickness attribute '{attr}' (attributes: "
                                 f"{', '.join(f.attributes) or 'none'})", file=path, field=attr,
                                 fix="set release.thickness (--thickness) or release.thickness_attribute")
            try:
                t = float(f.attributes[attr])
            except (TypeError, ValueError):
                raise InputError(f"feature {i}: thickness '{f.attributes[attr]}' is not a number", file=path,
                                 field=attr) from None
            if not math.isfinite(t) or t <= 0:
                raise InputError(f"feature {i}: thickness {t} m must be positive and finite", file=path, field=attr,
                                 fix="correct the attribute, or set release.thickness")
        geoms.append(g)
        values.append(t)
    union = shapely.union_all(geoms)
    union = _check_inside(union, terrain, section.clip, path)
    direction = resolve_direction(section)
    # disjoint pieces, the thicker polygon winning where polygons overlap
    pieces, taken = [], None
    for g, t in sorted(zip(geoms, values), key=lambda gt: -gt[1]):
        piece = g.intersection(union)
        if taken is not None:
            piece = piece.difference(taken)
        taken = piece if taken is None else shapely.union_all([taken, piece])
        if not piece.is_empty and piece.area > 0:
            pieces.append((piece, t))
    X, Y = _node_xy(terrain)
    inside = _nodes_in(union, terrain)
    h = np.zeros(terrain.shape)
    for piece, t in reversed(pieces):          # thinnest first: the thicker one wins at shared nodes
        h[_nodes_in(piece, terrain)] = t
    if len(set(values)) == 1:
        h[inside] = values[0]
    vertical = _PolygonThickness(pieces)
    if direction == "slope_normal":
        h = _slope_normal_to_vertical(terrain, X.ravel(), Y.ravel(), h.ravel()).reshape(terrain.shape)
        exact = _SlopeNormal(terrain, vertical)
        # 1 / cos θ of the bilinear DTM has kinks at every cell line: the rule at half a cell, no refinement
        exact_volume = sum(integrate_polygon(_SlopeNormal(terrain, _Constant(t)), piece,
                                             h=0.5 * min(terrain.dx, terrain.dy)) for piece, t in pieces)
        how = "∫ d / cos θ dA over the polygons (quadrature; slope-normal thickness d)"
    else:
        exact = vertical
        exact_volume = sum(piece.area * t for piece, t in pieces)
        how = "polygon area × thickness"
    h = _extend(h, inside, terrain.dx, terrain.dy) if inside.any() else h
    src = f"{values[0]:g} m" if len(set(values)) == 1 else f"{min(values):g}..{max(values):g} m"
    origin = "release.thickness" if section.thickness is not None else f"attribute '{section.thickness_attribute}'"
    desc = f"{len(geoms)} polygon(s) from {path.name}, thickness {src} ({direction}, from {origin})"
    return ReleaseZone(union, h, inside, terrain.x0, terrain.y0, terrain.dx, terrain.dy, exact, exact_volume, desc,
                       exact_source=how, direction=direction)


def resolve_direction(section) -> str:
    """The direction of a release's thickness: ``release.direction``, or for ``auto`` slope-normal when the
    thickness comes from a polygon attribute (AvaFrame's convention for release thickness), else vertical."""
    if section.direction != "auto":
        return section.direction
    polygons = section.path is not None and _kind_of(Path(section.path), section.kind) == "polygons"
    if polygons and section.thickness is None and not section.expression:
        return "slope_normal"
    return "vertical"


class _PolygonThickness:
    """Piecewise-constant vertical thickness of disjoint polygons (picklable); points on no polygon (on an
    edge, to round-off) take the thickness of the nearest one."""

    def __init__(self, pieces):
        self.pieces = [(p, float(t)) for p, t in pieces]

    def __call__(self, x, y):
        import shapely
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        if len({t for _, t in self.pieces}) == 1:
            return np.full(np.shape(x), self.pieces[0][1])
        out = np.full(np.shape(x), np.nan)
        for piece, t in self.pieces:
            out[shapely.contains_xy(piece, x, y) & np.isnan(out)] = t
        miss = np.isnan(out)
        if miss.any():
            pts = shapely.points(x[miss], y[miss])
            d = np.stack([shapely.distance(piece, pts) for piece, _ in self.pieces])
            out[miss] = np.array([t for _, t in self.pieces])[np.argmin(d, axis=0)]
        return out


class _SlopeNormal:
    """Vertical thickness ``d(x, y) / cos θ`` of a slope-normal thickness ``d`` (picklable)."""

    def __init__(self, terrain, d):
        self.terrain = terrain
        self.d = d

    def __call__(self, x, y):
        return _slope_normal_to_vertical(self.terrain, np.asarray(x, float), np.asarray(y, float), self.d(x, y))


class _Constant:
    """A constant thickness as a picklable callable."""

    def __init__(self, value):
        self.value = float(value)

    def __call__(self, x, y):
        return np.full(np.shape(x), self.value)


def _from_raster(terrain, section, kind):
    from rasterio.features import shapes
    import shapely
    path = Path(section.path)
    with _open_raster(path, "release.path") as src:
        _check_orientation(src.transform, path)
        crs = src.crs if src.crs is not None else (parse_crs(section.crs, field="release.crs", file=path)
                                                   if section.crs else terrain.crs)
        if not _same_crs(crs, terrain.crs):
            raise InputError(f"CRS mismatch: the release raster is in {crs.to_string()}, the DTM in "
                             f"{terrain.crs.to_string()}", file=path, field="crs",
                             fix="warp the release raster onto the DTM's CRS: gdalwarp -t_srs <DTM CRS> IN OUT")
        band = src.read(1, masked=True)
        flagged = np.ma.getmaskarray(band)
        data = np.asarray(band.data, dtype=np.float64)
        t = src.transform
    dx, dy = t.a, -t.e
    rows, cols = data.shape
    data = data[::-1]                     # y-ascending, as the terrain
    flagged = flagged[::-1]
    x0, y0 = t.c + 0.5 * dx, t.f - (rows - 0.5) * dy
    if kind == "mask":
        if section.thickness is None:
            raise InputError("a mask release needs a constant thickness", file=path, field="release.thickness",
                             fix="set release.thickness = 1.0 (--thickness 1.0), or use release.kind = thickness")
        inside = ~flagged & np.isfinite(data) & (data != 0)
        h = np.where(inside, section.thickness, 0.0)
    elif kind == "surface":
        Xn, Yn = np.meshgrid(x0 + dx * np.arange(cols), y0 + dy * np.arange(rows))
        zb = terrain.interpolate(terrain.z, Xn.ravel(), Yn.ravel()).reshape(data.shape)
        h = np.where(flagged, 0.0, data - zb)
        h = np.where(np.isfinite(h) & (h < 0), 0.0, h)     # surface below the ground: no release there
        inside = ~flagged & ~(h == 0)
    elif kind == "thickness":
        h = np.where(flagged, 0.0, data)
        inside = ~flagged & (h != 0)
    else:
        raise InputError(f"unknown release kind '{kind}'", file=path, field="release.kind")
    _check_values(h, inside, x0=x0, y0=y0, dx=dx, dy=dy, file=path, field="release thickness")
    direction = resolve_direction(section)
    if direction == "slope_normal":
        Xn, Yn = np.meshgrid(x0 + dx * np.arange(cols), y0 + dy * np.arange(rows))
        h = _slope_normal_to_vertical(terrain, Xn.ravel(), Yn.ravel(), h.ravel()).reshape(h.shape)
    if not inside.any():
        raise InputError("the release zone is empty: no pixel has a thickness > 0", file=path, field="release",
                         fix="check the raster values and its nodata value")
    # ∂Ψ: outline of the pixel region, holes kept
    mask_raster = inside[::-1].astype(np.uint8)
    geoms = [shapely.geometry.shape(g) for g, v in shapes(mask_raster, mask=mask_raster.astype(bool), transform=t) if v]
    polygon = shapely.union_all(geoms)
    polygon = _check_inside(polygon, terrain, section.clip, path)
    if polygon is not None and not np.isclose(polygon.area, inside.sum() * dx * dy) and not section.clip:
        raise AssertionError("pixel outline area differs from the pixel count")
    if section.clip:
        # keep the nodes whose pixels are still (partly) in Ψ
        Xn, Yn = np.meshgrid(x0 + dx * np.arange(cols), y0 + dy * np.arange(rows))
        inside &= shapely.contains_xy(polygon, Xn, Yn)
    h = _extend(h, inside, dx, dy)
    desc = (f"{kind} raster {path.name} ({cols}x{rows} px of {dx:g} m, {int(inside.sum())} px in the release, "
            f"{direction})")
    return ReleaseZone(polygon, h, inside, x0, y0, dx, dy, None, None, desc, direction=direction)


def _from_expression(terrain, section, func):
    import shapely
    from ..expr import Expression
    if func is None:
        func = Expression(section.expression, ("x", "y"), key="release.expression")
        desc = f"h(x, y) = {section.expression}"
    else:
        desc = f"h(x, y) = {getattr(func, '__name__', 'callable')}"
    if section.path is not None:
        feats, crs = read_features(section.path, crs=section.crs, field="release.path")
        polys = [f.geometry for f in feats if f.geometry.geom_type in ("Polygon", "MultiPolygon")]
        if not polys:
            raise InputError("no polygons in the file", file=section.path, field="release.path")
        if crs is not None and not _same_crs(crs, terrain.crs):
            if not section.reproject:
                raise InputError(f"CRS mismatch: the release is in {crs.to_string()}, the DTM in "
                                 f"{terrain.crs.to_string()}", file=section.path, field="crs",
                                 fix="reproject it with release.reproject = true")
            polys = [to_crs(p, crs, terrain.crs) for p in polys]
        polygon = _check_inside(shapely.union_all(polys), terrain, section.clip, section.path)
        inside = _nodes_in(polygon, terrain)
    else:
        polygon = shapely.box(*terrain.footprint)
        inside = np.ones(terrain.shape, bool)
    X, Y = _node_xy(terrain)
    h = np.asarray(func(x=X, y=Y) if isinstance(func, Expression) else func(X, Y), dtype=float) * np.ones(terrain.shape)
    _check_values(h, inside, x0=terrain.x0, y0=terrain.y0, dx=terrain.dx, dy=terrain.dy,
                  file=section.path, field="release.expression")
    point_func = (lambda x, y: func(x=x, y=y)) if isinstance(func, Expression) else func
    direction = resolve_direction(section)
    if direction == "slope_normal":
        h = _slope_normal_to_vertical(terrain, X.ravel(), Y.ravel(), h.ravel()).reshape(terrain.shape)
        base = point_func
        point_func = lambda x, y: _slope_normal_to_vertical(terrain, x, y, base(x, y))  # noqa: E731
    exact_volume = integrate_polygon_converged(point_func, polygon, h_min=0.5 * min(terrain.dx, terrain.dy))
    h = _extend(h, inside, terrain.dx, terrain.dy)
    return ReleaseZone(polygon, h, inside, terrain.x0, terrain.y0, terrain.dx, terrain.dy, point_func,
                       exact_volume, desc + f" ({direction})", exact_source="∫ h dA of the expression (quadrature)",
                       direction=direction)


# --- quadrature ---------------------------------------------------------------------------------
# Dunavant's degree-5 rule on the reference triangle: barycentric points and weights (sum 1).
_A1, _B1 = 0.059715871789770, 0.470142064105115
_A2, _B2 = 0.797426985353087, 0.101286507323456
_DUNAVANT5 = np.array([
    [1 / 3, 1 / 3, 1 / 3, 0.225000000000000],
    [_A1, _B1, _B1, 0.132394152788506], [_B1, _A1, _B1, 0.132394152788506], [_B1, _B1, _A1, 0.132394152788506],
    [_A2, _B2, _B2, 0.125939180544827], [_B2, _A2, _B2, 0.125939180544827], [_B2, _B2, _A2, 0.125939180544827],
])


def integrate_polygon_converged(f, polygon, h_min: float, *, rtol: float = 1e-12, levels: int = 5) -> float:
    """∫_polygon f(x, y) dA by :func:`integrate_polygon`, refined until it has converged.

    The rule is applied with edges ≤ ``h = 2^(levels-1) h_min``, then with ``h`` halved, until two
    successive values agree to ``rtol`` (relative; the finer one is returned: for a smooth ``f`` its
    error is about 1/63 of their difference) or ``h`` reaches ``h_min`` (the finest value is returned,
    as :func:`integrate_polygon` at ``h_min`` gives it). A smooth expression converges at a few cells
    (the Gaussian bump of cases/gaussian_bump at 4 cells: 7·10⁻¹⁵ from the closed form, at 1/30 of the
    cost of the finest level); a function with kinks (a slope from a bilinear DTM) refines to ``h_min``.
    """
    import shapely
    tris = shapely.get_parts(shapely.constrained_delaunay_triangles(polygon))
    prev = None
    for k in range(levels - 1, -1, -1):          # h = 2^k h_min, down to h_min itself
        value = _integrate_triangles(f, tris, float(h_min) * 2 ** k)
        if prev is not None and abs(value - prev) <= rtol * abs(value):
            break
        prev = value
    return value


def integrate_polygon(f, polygon, h: float) -> float:
    """∫_polygon f(x, y) dA by a degree-5 triangle rule on a triangulation refined to edges ≤ ``h``.

    The polygon is split by a constrained Delaunay triangulation; each triangle into ``k²`` similar
    sub-triangles. For a smooth ``f`` the error is O(h⁶) per unit area.
    """
    import shapely
    return _integrate_triangles(f, shapely.get_parts(shapely.constrained_delaunay_triangles(polygon)), h)


def _integrate_triangles(f, tris, h: float) -> float:
    total = 0.0
    xs, ws, held = [], [], 0

    def flush():
        nonlocal total, xs, ws, held
        if held:
            x = np.concatenate(xs)
            total += float(np.dot(np.concatenate(ws), f(x[:, 0], x[:, 1])))
        xs, ws, held = [], [], 0
    for tri in tris:
        p = np.asarray(tri.exterior.coords)[:3]
        edge = max(np.hypot(*(p[1] - p[0])), np.hypot(*(p[2] - p[1])), np.hypot(*(p[0] - p[2])))
        k = max(1, math.ceil(edge / h))
        # sub-triangles of a k-subdivision: "up" (i, j) and "down" ones, in barycentric lattice units
        i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
        up = (i + j) <= k - 1
        dn = (i + j) <= k - 2
        iu, ju = i[up], j[up]
        idn, jdn = i[dn], j[dn]
        corners = [np.stack([iu, ju], -1), np.stack([iu + 1, ju], -1), np.stack([iu, ju + 1], -1)]
        corners_dn = [np.stack([idn + 1, jdn], -1), np.stack([idn, jdn + 1], -1), np.stack([idn + 1, jdn + 1], -1)]
        v0, e1, e2 = p[0], (p[1] - p[0]) / k, (p[2] - p[0]) / k
        area = 0.5 * abs(e1[0] * e2[1] - e1[1] * e2[0])
        L = _DUNAVANT5[:, :3, None, None]
        for cs in (corners, corners_dn):
            a, b, c = (v0 + q[:, :1] * e1 + q[:, 1:2] * e2 for q in cs)
            # every rule point of every sub-triangle at once, rule point by rule point (the order of the
            # sums below); the points of every triangle are evaluated together (one call of f per 10^6 points)
            xs.append((L[:, 0] * a + L[:, 1] * b + L[:, 2] * c).reshape(-1, 2))
            ws.append(np.repeat(_DUNAVANT5[:, 3] * area, len(a)))
            held += len(_DUNAVANT5) * len(a)
        if held >= 1 << 20:
            flush()
    flush()
    return total
