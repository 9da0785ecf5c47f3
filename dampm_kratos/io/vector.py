"""Vector inputs: polygons and lines from ESRI Shapefiles (pyshp) or GeoJSON, with attributes and CRS.

Shapefiles carry their CRS in a ``.prj`` beside them (WKT); GeoJSON is WGS 84 unless it names a ``crs``
member (the 2008 GeoJSON form, still written by QGIS and GDAL for projected data).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from ..errors import InputError

VECTOR_SUFFIXES = (".shp", ".geojson", ".json")


@dataclasses.dataclass
class Feature:
    """One vector feature.

    Attributes
    ----------
    geometry : shapely geometry
        In map coordinates of ``crs``; z values (if any) are kept in ``z``.
    attributes : dict
    z : ndarray or None
        Vertex elevations of a 3D line (Shapefile PolyLineZ), else None.
    """

    geometry: object
    attributes: dict
    z: np.ndarray | None = None


def read_features(path, *, crs=None, field=None):
    """Read every feature of a vector file.

    Parameters
    ----------
    path : path
        ``.shp`` (with ``.shx``, ``.dbf`` and ideally ``.prj``), ``.geojson`` or ``.json``.
    crs : str or CRS, optional
        CRS to assume when the file names none.
    field : str, optional
        The case key that gave the path (``release.path``...), named in errors.

    Returns
    -------
    features : list of Feature
    crs : rasterio.crs.CRS or None
    """
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", file=path, field=field, fix="check the path")
    suffix = path.suffix.lower()
    if suffix == ".shp":
        feats, file_crs = _read_shapefile(path, field)
    elif suffix in (".geojson", ".json"):
        feats, file_crs = _read_geojson(path, field)
    else:
        raise InputError(f"unknown vector format '{suffix}'", file=path, field=field,
                         fix="give an ESRI Shapefile (.shp) or GeoJSON (.geojson)")
    if file_crs is None and crs is not None:
        from .terrain import parse_crs
        file_crs = crs if hasattr(crs, "to_wkt") else parse_crs(crs, field="crs", file=path)
    return feats, file_crs


def _read_shapefile(path, field=None):
    import shapefile  # pyshp
    import shapely
    from rasterio.crs import CRS

    try:
        reader = shapefile.Reader(str(path))
    except Exception as exc:  # pyshp raises its own ShapefileException and OSError
        raise InputError(f"cannot read the Shapefile ({exc})", file=path, field=field,
                         fix="a Shapefile needs its .shp, .shx and .dbf files side by side") from None
    crs = None
    prj = path.with_suffix(".prj")
    if prj.exists():
        try:
            crs = CRS.from_wkt(prj.read_text())
        except Exception:
            raise InputError("the .prj file holds no CRS that PROJ can read", file=prj,
                             fix="re-export the file with its CRS, or delete the .prj and pass --crs") from None
    names = [f[0] for f in reader.fields[1:]]
    feats = []
    with reader:
        for rec in reader.iterShapeRecords():
            geo = rec.shape.__geo_interface__
            if not geo or geo.get("type") is None:
                continue
            geom = shapely.geometry.shape(geo)
            z = np.asarray(rec.shape.z, float) if getattr(rec.shape, "z", None) else None
            feats.append(Feature(shapely.force_2d(geom), dict(zip(names, rec.record)), z))
    return feats, crs


def _read_geojson(path, field=None):
    import shapely
    from rasterio.crs import CRS

    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"not valid GeoJSON ({exc})", file=path, field=field,
                         fix="give a GeoJSON FeatureCollection of polygons") from None
    crs = CRS.from_epsg(4326)
    member = data.get("crs") if isinstance(data, dict) else None
    if member:
        name = (member.get("properties") or {}).get("name")
        try:
            crs = CRS.from_user_input(name)
        except Exception:
            raise InputError(f"cannot read the GeoJSON crs {name!r}", file=path, field="crs",
                             fix="write it as {\"type\": \"name\", \"properties\": {\"name\": \"EPSG:31287\"}}") from None
    if data.get("type") == "FeatureCollection":
        items = data.get("features", [])
    elif data.get("type") == "Feature":
        items = [data]
    else:
        items = [{"type": "Feature", "geometry": data, "properties": {}}]
    feats = []
    for i, f in enumerate(items):
        g = f.get("geometry")
        if not g:
            continue
        try:
            geom = shapely.geometry.shape(g)
        except Exception as exc:
            raise InputError(f"feature {i} has an invalid geometry ({exc})", file=path, field=f"features[{i}]") from None
        coords = np.asarray(shapely.get_coordinates(geom, include_z=True))
        z = coords[:, 2] if coords.shape[1] == 3 and np.isfinite(coords[:, 2]).all() else None
        feats.append(Feature(shapely.force_2d(geom), dict(f.get("properties") or {}), z))
    return feats, crs


def to_crs(geom, src_crs, dst_crs):
    """Reproject a shapely geometry between CRSs."""
    import shapely
    from rasterio.warp import transform_geom
    return shapely.geometry.shape(transform_geom(src_crs, dst_crs, shapely.geometry.mapping(geom)))


def write_geojson(path, geometries, *, crs=None, properties=None):
    """Write shapely geometries as a GeoJSON FeatureCollection (atomically), naming a projected CRS."""
    import shapely
    from .atomic import write_text
    props = properties or [{} for _ in geometries]
    out = {"type": "FeatureCollection",
           "features": [{"type": "Feature", "properties": p, "geometry": shapely.geometry.mapping(g)}
                        for g, p in zip(geometries, props)]}
    if crs is not None:
        epsg = crs.to_epsg() if hasattr(crs, "to_epsg") else None
        out["crs"] = {"type": "name", "properties": {"name": f"EPSG:{epsg}" if epsg else crs.to_wkt()}}
    write_text(path, json.dumps(out))
