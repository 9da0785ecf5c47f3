"""Figures a person would rather look at than read: the particles over the hillshaded terrain with ∂Ψ, and
the peak maps of a run.

Drawn with numpy alone (:mod:`dampm_kratos.io.png`): importing a plotting library would cost more than
the sampling of the particles or a short run. Every figure is saved atomically as PNG.
"""
from __future__ import annotations

import numpy as np



def particles_figure(path, terrain, parts, polygon=None, *, title="", margin=0.15):
    """The particles' preview map (paper, Figures 4, 7, 9): hillshade of Ω, ∂Ψ, and every particle binned onto
    the image's pixels and coloured by its thickness (mean per pixel), with the colour range; drawn with numpy
    alone (:mod:`dampm_kratos.io.png`), so it costs less than the sampling of the particles it shows. Written
    atomically; returns ``path``."""
    from .io.png import write_png_bytes
    return write_png_bytes(path, particles_figure_bytes(terrain, parts, polygon, title=title, margin=margin))


def particles_figure_bytes(terrain, parts, polygon=None, *, title="", margin=0.15) -> bytes:
    """:func:`particles_figure`'s PNG file as bytes (drawn and encoded, not written)."""
    from .io.png import particles_preview, toolkit_png
    pos = parts["position"]
    n = len(parts)
    fx0, fy0, fx1, fy1 = terrain.footprint
    if n:
        # column by column: pos.min(axis=0) of an (n, 2) array takes ~20 times as long
        bx0, by0, bx1, by1 = (float(pos[:, 0].min()), float(pos[:, 1].min()), float(pos[:, 0].max()),
                              float(pos[:, 1].max()))
        w = max(bx1 - bx0, by1 - by0, 1e-9)
        ext = (max(fx0, bx0 - margin * w), max(fy0, by0 - margin * w), min(fx1, bx1 + margin * w),
               min(fy1, by1 + margin * w))
    else:
        ext = terrain.footprint
    rgb, (vmin, vmax) = particles_preview(terrain, pos, parts["thickness"], polygon=polygon, extent=ext)
    desc = (f"{n} particles coloured by their vertical thickness h (mean per pixel), {vmin:.6g} to {vmax:.6g} m; "
            f"red: the release boundary; map window {[round(float(v), 3) for v in ext]} (m, the terrain's CRS)")
    return toolkit_png(rgb, {"Title": title or "dampm particles", "Description": desc})


def peak_maps(folder, terrain, products, wet, *, margin=10):
    """PNG maps of the peak fields over a hillshade (one file per field), cropped to where material went,
    drawn with numpy alone (:func:`dampm_kratos.io.png.field_map`).

    Parameters
    ----------
    folder : path
    terrain : Terrain
    products : list of PeakProduct
        The run's peak rasters (:func:`dampm_kratos.dampm.peaks.peak_products`, the table the GeoTIFFs are
        written from): each map shows its GeoTIFF's values in its unit and colour map, its label and the
        range in the PNG's description.
    wet : ndarray of bool, shape (ny, nx)
        Where material went (the maps are cropped to it and blank elsewhere).
    """
    from pathlib import Path
    from .io.png import field_map, write_png
    folder = Path(folder)
    if not wet.any():
        return []
    jj, ii = np.nonzero(wet)
    j0, j1 = max(jj.min() - margin, 0), min(jj.max() + margin, terrain.ny - 1)
    i0, i1 = max(ii.min() - margin, 0), min(ii.max() + margin, terrain.nx - 1)
    ext = (terrain.x[i0] - 0.5 * terrain.dx, terrain.y[j0] - 0.5 * terrain.dy,
           terrain.x[i1] + 0.5 * terrain.dx, terrain.y[j1] + 0.5 * terrain.dy)
    out = []
    from .io.png import map_canvas
    canvas = map_canvas(terrain, ext)            # the hillshade once for every map
    for pr in products:                          # the labels name the GeoTIFFs' units
        shown = wet & (pr.values != pr.nodata) if pr.nodata is not None else wet
        rgb, (lo, hi) = field_map(terrain, pr.values, shown, extent=ext, cmap=pr.cmap, unit=pr.unit, canvas=canvas)
        out.append(write_png(folder / f"{pr.name}.png", rgb,
                             {"Title": pr.label, "Description": f"{pr.description}: {lo:.6g} to {hi:.6g} {pr.unit} "
                                                                 f"where material went; map window {ext} (m)"}))
    return out


