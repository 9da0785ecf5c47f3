"""Small synthetic inputs of the KRATOS tests (files written at test time into a folder)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dampm_kratos.io.particle_files import write_h5
from dampm_kratos.io.terrain import write_geotiff
from dampm_kratos.kratos.synthetic import block_case

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def write_inputs(folder, *, slope_deg=0.0, wall=True, **kw):
    """points.h5, dtm.tif and wall.geojson of :func:`block_case` in ``folder``; returns their paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    parts, terrain, barrier = block_case(slope_deg=slope_deg, **kw)
    pts = write_h5(folder / "points.h5", parts, attrs={"crs": terrain.crs})
    dtm = folder / "dtm.tif"
    write_geotiff(dtm, terrain, terrain.z, description="elevation")
    wall_path = folder / "wall.geojson"
    if wall:
        line = barrier.parts[0].geometry
        doc = {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "EPSG:32632"}},
               "features": [{"type": "Feature", "properties": {"height": barrier.parts[0].height,
                                                                "thickness": barrier.parts[0].thickness},
                             "geometry": {"type": "LineString", "coordinates": [list(c) for c in line.coords]}}]}
        wall_path.write_text(json.dumps(doc))
    return pts, dtm, wall_path, parts, terrain, barrier


def geojson(path, geometries, props=None, epsg=32632):
    import shapely
    props = props or [{} for _ in geometries]
    doc = {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": f"EPSG:{epsg}"}},
           "features": [{"type": "Feature", "properties": p, "geometry": shapely.geometry.mapping(g)}
                        for g, p in zip(geometries, props)]}
    Path(path).write_text(json.dumps(doc))
    return Path(path)


def totals(mass, pos, vel):
    m = np.asarray(mass)
    return {"mass": float(m.sum()), "momentum": (m @ vel), "centroid": (m @ pos) / m.sum()}
