"""Terrain: the DTM read once, checked, and held in one typed object.

Grid convention (the one place it is stated)
--------------------------------------------
Grid **nodes sit at pixel centres**. Arrays are indexed ``[j, i]`` with ``i`` along x (east) and ``j``
along y (**north**, i.e. rows are flipped from the raster's north-up order so that ``j = 0`` is the
southernmost row). Node ``(j, i)`` is at ``x = x0 + i*dx``, ``y = y0 + j*dy``. The footprint of the
domain is the union of the pixels, ``[x0 - dx/2, x0 + (nx - 1/2) dx] x [y0 - dy/2, y0 + (ny - 1/2) dy]``.
Cells may be rectangular (``dx != dy``).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from ..errors import InputError


@dataclasses.dataclass
class Terrain:
    """The computational domain Ω and topography Z (paper, Algorithm 1).

    Attributes
    ----------
    z : ndarray, shape (ny, nx), m
        Elevation at the nodes.
    x0, y0 : float, m
        Map coordinates of node (0, 0), the centre of the south-west pixel.
    dx, dy : float, m
        Node spacing (pixel size) along x and y.
    crs : rasterio.crs.CRS
        Projected, metric CRS.
    path : Path or None
        File the terrain was read from.
    valid : ndarray of bool, shape (ny, nx)
        Nodes that hold data; with ``nodata = 'outside'`` the others are outside Ω (their elevation is
        filled from the nearest valid node so that interpolation stays defined) and the solver books
        material that reaches them as outflow.
    dzdx, dzdy : ndarray, shape (ny, nx)
        Gradient ∇Z by central differences (one-sided at the edges).
    """

    z: np.ndarray
    x0: float
    y0: float
    dx: float
    dy: float
    crs: object
    path: Path | None = None
    valid: np.ndarray | None = dataclasses.field(default=None, repr=False)
    dzdx: np.ndarray = dataclasses.field(init=False, repr=False)
    dzdy: np.ndarray = dataclasses.field(init=False, repr=False)

    def __post_init__(self):
        self.z = np.ascontiguousarray(self.z, dtype=np.float64)
        if self.z.ndim != 2 or min(self.z.shape) < 2:
            raise InputError(f"terrain must be a 2D grid of at least 2x2 nodes, got shape {self.z.shape}",
                             file=self.path)
        if self.valid is None:
            self.valid = np.ones(self.z.shape, bool)
        self.dzdy, self.dzdx = np.gradient(self.z, self.dy, self.dx)

    @property
    def shape(self):
        return self.z.shape

    @property
    def nx(self):
        return self.z.shape[1]

    @property
    def ny(self):
        return self.z.shape[0]

    @property
    def slope(self) -> np.ndarray:
        """Slope angle atan|∇Z| [rad], shape (ny, nx)."""
        return np.arctan(np.hypot(self.dzdx, self.dzdy))

    @property
    def x(self) -> np.ndarray:
        return self.x0 + self.dx * np.arange(self.nx)

    @property
    def y(self) -> np.ndarray:
        return self.y0 + self.dy * np.arange(self.ny)

    @property
    def footprint(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the pixels' union [m]."""
        return (self.x0 - 0.5 * self.dx, self.y0 - 0.5 * self.dy,
                self.x0 + (self.nx - 0.5) * self.dx, self.y0 + (self.ny - 0.5) * self.dy)

    @property
    def transform(self):
        """North-up affine transform of the grid as a raster (rasterio convention)."""
        from affine import Affine
        xmin, _, _, ymax = self.footprint
        return Affine(self.dx, 0.0, xmin, 0.0, -self.dy, ymax)

    @property
    def pixel_area(self) -> float:
        return self.dx * self.dy

    def interpolate(self, field: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of a nodal field at points (the solver's linear basis)."""
        from ..kernels.interp import bilinear
        return bilinear(field, x, y, x0=self.x0, y0=self.y0, dx=self.dx, dy=self.dy)

    @classmethod
    def from_function(cls, f, *, nx: int, ny: int, dx: float = 1.0, dy: float | None = None,
                      x0: float | None = None, y0: float | None = None, crs="EPSG:32632"):
        """Terrain from an analytic elevation ``f(x, y)``; by default the footprint starts at (0, 0)."""
        from rasterio.crs import CRS
        dy = dx if dy is None else dy
        x0 = 0.5 * dx if x0 is None else x0
        y0 = 0.5 * dy if y0 is None else y0
        X, Y = np.meshgrid(x0 + dx * np.arange(nx), y0 + dy * np.arange(ny))
        return cls(np.asarray(f(X, Y), dtype=float) * np.ones_like(X), x0, y0, dx, dy, CRS.from_user_input(crs))


def _open_raster(path, field=None):
    import rasterio
    from rasterio.errors import RasterioIOError
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", file=path, field=field, fix="check the path")
    try:
        return rasterio.open(path)
    except RasterioIOError as exc:
        raise InputError(f"not a raster that GDAL can read ({exc})", file=path, field=field,
                         fix="give a GeoTIFF (.tif) or an ESRI ASCII grid (.asc)") from None


def raster_crs(path, *, field=None):
    """The CRS a raster declares, or None (an ESRI ASCII grid without .prj); ``field`` names the key in errors."""
    with _open_raster(path, field) as src:
        return src.crs


def parse_crs(text, *, field, file=None):
    """A CRS from user text ('EPSG:31287', WKT, PROJ string), with a clear error."""
    from rasterio.crs import CRS
    from rasterio.errors import CRSError
    try:
        return CRS.from_user_input(text)
    except CRSError as exc:
        raise InputError(f"cannot read the CRS {text!r} ({exc})", file=file, field=field,
                         fix="write it as 'EPSG:<code>'") from None


def read_raster_band(path, *, field: str):
    """Read band 1 of a raster with its nodata mask, north-up checked.

    Returns
    -------
    data : ndarray, shape (rows, cols), float64 (north-up order, as in the file)
    valid : ndarray of bool, same shape
    src_meta : dict with ``transform``, ``crs``, ``dtype``
    """
    with _open_raster(path) as src:
        _check_orientation(src.transform, path)
        data = src.read(1, masked=True)
        valid = ~np.ma.getmaskarray(data)
        arr = np.asarray(data.filled(np.nan), dtype=np.float64)
        valid &= np.isfinite(arr)
        return arr, valid, dict(transform=src.transform, crs=src.crs, dtype=src.dtypes[0])


def _check_orientation(t, path):
    if t.b != 0.0 or t.d != 0.0:
        raise InputError(f"the raster is rotated or sheared (transform terms b={t.b}, d={t.d})", file=path,
                         field="transform", fix="warp it to a north-up grid first: gdalwarp -of GTiff IN OUT")
    if t.e >= 0.0 or t.a <= 0.0:
        raise InputError(f"the raster is not north-up (pixel size x={t.a}, y={t.e}; y must be negative)", file=path,
                         field="transform", fix="flip it to north-up: gdalwarp -of GTiff IN OUT")


def read_terrain(path, *, crs=None, bbox=None, window=None, nodata: str = "error", reproject=None,
                 elevation_range=None, nodata_value=None) -> Terrain:
    """Read a DTM (GeoTIFF or ESRI ASCII grid) into a checked :class:`Terrain`.

    Parameters
    ----------
    path : path
        The raster.
    crs : str or CRS, optional
        CRS to use when the raster has none (an ESRI ASCII grid without ``.prj``).
    bbox : (xmin, ymin, xmax, ymax), optional, m
        Crop to the pixels that intersect this box (map coordinates).
    window : (col_off, row_off, width, height), optional
        Crop to a pixel window (raster row order, row 0 at the top).
    nodata : {'error', 'nearest', 'outside'}
        What to do with nodata nodes inside the domain: refuse them, fill them from the nearest valid
        node, or fill them and mark them outside Ω (``Terrain.valid``).
    reproject : str, optional
        Metric CRS to reproject to ('EPSG:xxxx', or 'utm' for the UTM zone of the raster's centre).
        Required for a geographic (degree) DTM.
    elevation_range : (min, max), optional, m
        Plausible elevations (default :data:`ELEVATION_RANGE`; in feet where the CRS's unit is the
        foot): a value outside, such as an undeclared nodata value (-3.4e38, -9999), is refused.
    nodata_value : float, optional
        A nodata value the raster does not declare: nodes holding it (to float32 precision) are nodata.
    """
    import rasterio
    from rasterio.windows import from_bounds

    path = Path(path)
    with _open_raster(path, "terrain.path") as src:
        src_crs = src.crs
        if src_crs is None:
            if crs is None:
                raise InputError("the raster has no CRS", file=path, field="crs",
                                 fix="give one with --crs EPSG:<code> (terrain.crs), or a release file with a .prj")
            src_crs = parse_crs(crs, field="terrain.crs") if not hasattr(crs, "to_wkt") else crs
        if src.count < 1:
            raise InputError("the raster has no band", file=path)
        _check_orientation(src.transform, path)
        if src_crs.is_geographic and not reproject:
            raise InputError(f"the DTM is in a geographic CRS ({src_crs.to_string()}, degrees); the solver needs metres",
                             file=path, field="crs",
                             fix="reproject it: set terrain.reproject = 'utm' (or 'EPSG:<metric code>') with "
                                 "terrain.nodata = 'outside' for the corners the reprojected grid leaves empty, "
                                 "or run gdalwarp -t_srs EPSG:<code> IN OUT")
        if reproject:
            arr, valid, transform, dst_crs = _reproject(src, src_crs, reproject, path)
        else:
            arr = src.read(1, masked=True)
            valid = ~np.ma.getmaskarray(arr)
            arr = np.asarray(arr.filled(np.nan), dtype=np.float64)
            transform, dst_crs = src.transform, src_crs
    rows, cols = arr.shape
    if window is not None:
        c0, r0, w, h = (int(v) for v in window)
        if c0 + w > cols or r0 + h > rows:
            raise InputError(f"window {list(window)} reaches beyond the raster ({cols} x {rows} pixels)", file=path,
                             field="terrain.window", fix=f"keep col_off + width <= {cols} and row_off + height <= {rows}")
    elif bbox is not None:
        win = from_bounds(*bbox, transform=transform)
        c0 = max(0, math.floor(win.col_off + 1e-9))
        r0 = max(0, math.floor(win.row_off + 1e-9))
        c1 = min(cols, math.ceil(win.col_off + win.width - 1e-9))
        r1 = min(rows, math.ceil(win.row_off + win.height - 1e-9))
        if c1 - c0 < 2 or r1 - r0 < 2:
            west, south, east, north = rasterio.transform.array_bounds(rows, cols, transform)
            raise InputError(f"bbox {list(bbox)} does not overlap the DTM by 2x2 pixels (DTM bounds "
                             f"[{west:.2f}, {south:.2f}, {east:.2f}, {north:.2f}])",
                             file=path, field="terrain.bbox", fix="give the bbox in the DTM's map coordinates")
        w, h = c1 - c0, r1 - r0
    else:
        c0, r0, w, h = 0, 0, cols, rows
    arr = arr[r0:r0 + h, c0:c0 + w]
    valid = valid[r0:r0 + h, c0:c0 + w] & np.isfinite(arr)
    if nodata_value is not None:
        valid &= ~np.isclose(arr, nodata_value, rtol=1e-7, atol=0.0)
    transform = transform @ transform.translation(c0, r0)
    _check_elevations(arr, valid, transform, dst_crs, path, elevation_range)
    if not valid.all():
        bad = np.argwhere(~valid)
        if nodata not in ("nearest", "outside"):
            rr, cc = bad[0]
            xb, yb = transform @ (cc + 0.5, rr + 0.5)
            raise InputError(f"{len(bad)} nodata nodes inside the domain (first at x={xb:.2f}, y={yb:.2f})", file=path,
                             field="nodata", fix="crop the domain (terrain.bbox / --bbox) to valid data, or treat nodata as outside "
                                    "the domain with terrain.nodata = 'outside' (--nodata outside), or fill it "
                                    "with terrain.nodata = 'nearest'")
        if not valid.any():
            raise InputError("the domain holds no valid elevation", file=path, field="nodata")
        from ..kernels.filters import nearest_valid_index
        arr = arr[nearest_valid_index(valid)]
    dx, dy = transform.a, -transform.e
    xmin, ymax = transform.c, transform.f
    z = np.ascontiguousarray(arr[::-1])
    mask = np.ascontiguousarray(valid[::-1]) if nodata == "outside" else None
    return Terrain(z, xmin + 0.5 * dx, ymax - (h - 0.5) * dy, dx, dy, dst_crs, path, mask)


#: plausible elevations of a DTM [m]: from below the Dead Sea shore to above Mount Everest, with margin
ELEVATION_RANGE = (-500.0, 9000.0)


def _check_elevations(arr, valid, transform, crs, path, elevation_range=None):
    """Refuse elevations outside the plausible range: an undeclared nodata value looks like terrain."""
    lo, hi = elevation_range if elevation_range is not None else ELEVATION_RANGE
    units = ""
    try:
        units = (crs.linear_units or "").lower()
    except Exception:
        pass
    scale = 1.0 / 0.3048 if "foot" in units or "feet" in units else 1.0
    lo, hi = lo * scale, hi * scale
    bad = valid & ((arr < lo) | (arr > hi))
    if not bad.any():
        return
    rr, cc = np.argwhere(bad)[0]
    xb, yb = transform @ (cc + 0.5, rr + 0.5)
    vals = arr[bad]
    unit = "ft" if scale != 1.0 else "m"
    uniq, counts = np.unique(vals, return_counts=True)
    value = float(uniq[counts.argmax()])
    raise InputError(f"{int(bad.sum())} nodes hold implausible elevations outside [{lo:g}, {hi:g}] {unit} (min "
                     f"{vals.min():.6g}, max {vals.max():.6g}, most often {value:.6g}; first at x={xb:.2f}, y={yb:.2f}): "
                     f"an undeclared nodata value?", file=path, field="nodata",
                     fix=f"declare it: terrain.nodata_value = {value!r} (or in the raster: gdal_edit.py -a_nodata "
                         f"{value:.9g} FILE) with terrain.nodata = 'outside' or 'nearest', or crop with terrain.bbox; "
                         f"if these elevations are real, widen terrain.elevation_range")


def _reproject(src, src_crs, target, path):
    from rasterio.crs import CRS
    from rasterio.warp import Resampling, calculate_default_transform, reproject, transform as warp_transform
    if str(target).lower() == "utm":
        cx = 0.5 * (src.bounds.left + src.bounds.right)
        cy = 0.5 * (src.bounds.bottom + src.bounds.top)
        lon, lat = warp_transform(src_crs, CRS.from_epsg(4326), [cx], [cy])
        zone = int((lon[0] + 180) // 6) + 1
        dst_crs = CRS.from_epsg((32600 if lat[0] >= 0 else 32700) + zone)
    else:
        dst_crs = parse_crs(target, field="terrain.reproject", file=path)
    if dst_crs.is_geographic:
        raise InputError(f"cannot reproject to {dst_crs.to_string()}: it is geographic too", file=path,
                         field="terrain.reproject", fix="name a projected CRS such as a UTM zone ('utm')")
    transform, width, height = calculate_default_transform(src_crs, dst_crs, src.width, src.height, *src.bounds)
    # square pixels of the same ground size as the transformed ones
    res = min(abs(transform.a), abs(transform.e))
    transform, width, height = calculate_default_transform(src_crs, dst_crs, src.width, src.height, *src.bounds,
                                                           resolution=res)
    data = src.read(1).astype(np.float64)
    nod = src.nodata
    out = np.full((height, width), np.nan)
    reproject(data, out, src_transform=src.transform, src_crs=src_crs, dst_transform=transform, dst_crs=dst_crs,
              src_nodata=nod, dst_nodata=np.nan, resampling=Resampling.bilinear)
    return out, np.isfinite(out), transform, dst_crs


def write_geotiff(path, terrain: Terrain, field: np.ndarray, *, nodata: float | None = None, description: str = "",
                  units: str = "") -> None:
    """Write a nodal field (shape (ny, nx), y-ascending) as a GeoTIFF in the terrain's CRS, atomically;
    ``units`` goes into the band's unit metadata (GDAL's unit type, e.g. 'kPa')."""
    import rasterio
    from .atomic import atomic_path
    field = np.asarray(field, dtype=np.float64)
    if field.shape != terrain.shape:
        raise ValueError(f"field shape {field.shape} != terrain shape {terrain.shape}")
    with atomic_path(path) as tmp:
        with rasterio.open(tmp, "w", driver="GTiff", width=terrain.nx, height=terrain.ny, count=1, dtype="float64",
                           crs=terrain.crs, transform=terrain.transform, nodata=nodata, compress="deflate",
                           zlevel=1) as dst:      # the fastest deflate: the rasters are mostly constant
            dst.write(field[::-1], 1)
            from .provenance import software
            dst.update_tags(TIFFTAG_SOFTWARE=software())
            if description:
                dst.set_band_description(1, description)
            if units:
                dst.set_band_unit(1, units)
                dst.update_tags(1, units=units)


def load_terrain(terrain_section, release_section=None):
    """The terrain of a case's ``[terrain]`` section, read from its file or generated from its expression; an
    ESRI grid without CRS takes the release file's (``release_section``)."""
    ts = terrain_section
    if ts.expression is not None:
        from ..expr import Expression
        zf = Expression(ts.expression, ("x", "y"), key="terrain.expression")
        xmin, ymin, xmax, ymax = ts.extent
        nx = max(2, round((xmax - xmin) / ts.cell))
        ny = max(2, round((ymax - ymin) / ts.cell))
        # the grid, its gradient and the evaluation's temporaries: about 8 arrays of 8 bytes per node
        from ..memory import available_memory
        if 64.0 * nx * ny > 0.8 * available_memory():
            from ..errors import MemoryLimitError
            raise MemoryLimitError(f"a generated terrain of {nx} x {ny} nodes needs about {64.0 * nx * ny / 2**30:.1f} "
                                   f"GiB, more than the {available_memory() / 2**30:.1f} GiB available",
                                   field="terrain.cell", fix="set a coarser terrain.cell or a smaller terrain.extent")
        return Terrain.from_function(lambda x, y: zf(x=x, y=y), nx=nx, ny=ny, dx=(xmax - xmin) / nx,
                                     dy=(ymax - ymin) / ny, x0=xmin + 0.5 * (xmax - xmin) / nx,
                                     y0=ymin + 0.5 * (ymax - ymin) / ny, crs=ts.crs or "EPSG:32632")
    crs = ts.crs
    if crs is None and release_section is not None and release_section.path is not None:
        if ts.path.exists() and raster_crs(ts.path, field="terrain.path") is None and release_section.path.exists():
            from .release import release_file_crs
            crs = release_file_crs(release_section.path)
    return read_terrain(ts.path, crs=crs, bbox=ts.bbox, window=ts.window, nodata=ts.nodata, reproject=ts.reproject,
                        elevation_range=getattr(ts, "elevation_range", None), nodata_value=getattr(ts, "nodata_value", None))


def recorded_terrain(config, dtm=None):
    """The terrain a particle file or checkpoint was made on: its recorded ``config["terrain"]`` section
    (validated again, paths as recorded), or the file ``dtm`` with the recorded CRS and nodata handling."""
    from ..config.cases import TerrainSection
    cfg = (config or {}).get("terrain")
    if dtm is not None:
        keep = {k: cfg[k] for k in ("crs", "nodata") if cfg and cfg.get(k)}
        sec = TerrainSection.from_dict({"path": str(dtm), **keep}, name="terrain")
    elif cfg:
        sec = TerrainSection.from_dict(cfg, name="terrain")
    else:
        raise InputError("the input records no terrain", field="--dtm", fix="give the DTM with --dtm DTM.tif")
    return load_terrain(sec)


def raster_summary(path) -> dict:
    """Shape, bounds, CRS, resolution, range and description of a raster (``dampm info``)."""
    import rasterio
    with rasterio.open(path) as src:
        a = src.read(1, masked=True)
        return {"shape": [src.height, src.width], "bbox": list(src.bounds),
                "crs": src.crs.to_string() if src.crs else None, "resolution": list(src.res),
                "min": float(a.min()), "max": float(a.max()), "description": src.descriptions[0]}
