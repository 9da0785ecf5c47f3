"""PNG images from numpy alone (no plotting library): the particles' preview map of ``dampm particles`` and
the peak maps of ``dampm run``.

Importing a plotting library costs more than sampling millions of particles or a short run, so the maps
the commands write by default are drawn here: the terrain's hillshade, the particles binned onto the
image's pixels and coloured by their mean thickness (or a nodal field where material went), the release
boundary in red, and a colour bar with its range and unit in a small built-in pixel font; the colour
tables are matplotlib's (:mod:`.colormaps`). The PNG carries ``Software`` (the toolkit's
marker), ``Title`` and ``Description`` text chunks. Written atomically (:func:`~dampm_kratos.io.atomic.atomic_path`).
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

from .atomic import atomic_path

#: 3 x 5 pixel glyphs (rows top to bottom) of the characters the colour-bar labels use
_GLYPHS = {
    "0": "111101101101111", "1": "010110010010111", "2": "111001111100111", "3": "111001111001111",
    "4": "101101111001001", "5": "111100111001111", "6": "111100111101111", "7": "111001001001001",
    "8": "111101111101111", "9": "111101111001111", ".": "000000000000010", "-": "000000111000000",
    "+": "000010111010000", "e": "000111111100111", "m": "000110111101101", " ": "000000000000000",
    "k": "100101110101101", "P": "110101110100100", "a": "000011101101011", "/": "001001010100100",
    "s": "000011110011110",
}


def hillshade(z, dx, dy, azimuth=315.0, altitude=45.0):
    """Hillshade in [0, 1] of a y-ascending grid (the standard ESRI formula)."""
    gy, gx = np.gradient(z, dy, dx)
    slope = np.arctan(np.hypot(gx, gy))
    aspect = np.arctan2(-gx, gy)
    az, alt = np.radians(azimuth), np.radians(altitude)
    shade = np.sin(alt) * np.cos(slope) + np.cos(alt) * np.sin(slope) * np.cos(az - aspect)
    return np.clip(shade, 0, 1)


def colours(t, cmap="viridis") -> np.ndarray:
    """RGB in [0, 1] of ``t`` in [0, 1] (any shape; a trailing axis of 3 added) from the table of ``cmap``."""
    from .colormaps import lut
    k = np.clip(np.rint(np.asarray(t, dtype=np.float64) * 255), 0, 255).astype(np.int64)
    return lut(cmap)[k] / 255.0


def viridis(t) -> np.ndarray:
    """:func:`colours` of viridis."""
    return colours(t, "viridis")


def encode_png(rgb: np.ndarray, text: dict | None = None, level: int = 1) -> bytes:
    """The bytes of an 8-bit RGB PNG of ``rgb`` (uint8, shape (h, w, 3), row 0 at the top)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = np.empty((h, 1 + 3 * w), np.uint8)
    raw[:, 0] = 0                                   # filter type None
    raw[:, 1:] = rgb.reshape(h, 3 * w)

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    out = [b"\x89PNG\r\n\x1a\n", chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))]
    for k, v in (text or {}).items():
        out.append(chunk(b"tEXt", k.encode("latin-1") + b"\x00" + str(v).encode("latin-1", "replace")))
    out.append(chunk(b"IDAT", zlib.compress(raw.tobytes(), level)))
    out.append(chunk(b"IEND", b""))
    return b"".join(out)


def toolkit_png(rgb, text: dict | None = None) -> bytes:
    """``rgb`` encoded as a PNG file with the toolkit's ``Software`` marker (the output guard's) and ``text``."""
    from .provenance import software
    return encode_png(rgb, {"Software": software(), **(text or {})})


def write_png(path, rgb, text: dict | None = None):
    """Write ``rgb`` as a PNG (atomically), with the toolkit's ``Software`` marker and ``text`` chunks."""
    return write_png_bytes(path, toolkit_png(rgb, text))


def write_png_bytes(path, data: bytes):
    """Write an encoded PNG file (:func:`encode_png`) at ``path``, atomically; returns ``path``."""
    with atomic_path(path, suffix=".png") as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return path


#: the release boundary's colour (crimson) in uint8, rounded as the float images are
_BOUNDARY = (np.array([0.86, 0.08, 0.24]) * 255 + 0.5).astype(np.uint8)


def _draw_text(img, text, x, y, scale=2, color=(0, 0, 0)):
    """Draw ``text`` (characters of :data:`_GLYPHS`) with its top-left corner at pixel (x, y)."""
    for ch in text:
        g = _GLYPHS.get(ch, _GLYPHS[" "])
        bits = np.array([b == "1" for b in g]).reshape(5, 3)
        block = np.kron(bits, np.ones((scale, scale), bool))
        h, w = block.shape
        sub = img[y:y + h, x:x + w]
        sub[block[:sub.shape[0], :sub.shape[1]]] = color
        x += (3 + 1) * scale


def map_canvas(terrain, extent=None, size=800):
    """The background of maps of one window (:func:`field_map`'s ``canvas``): drawn once for several maps."""
    return _canvas(terrain, extent, size)


def _canvas(terrain, extent, size):
    """The map's grid: pixel size, width, height, window, and its background (the hillshade at each pixel's
    centre, nearest node; light grey on flat ground) as float RGB, plus each pixel's nearest node."""
    x0, y0, x1, y1 = extent if extent is not None else terrain.footprint
    px = max(x1 - x0, y1 - y0) / size
    w, h = max(1, int(np.ceil((x1 - x0) / px))), max(1, int(np.ceil((y1 - y0) / px)))
    xc = x0 + (np.arange(w) + 0.5) * px
    yc = y1 - (np.arange(h) + 0.5) * px
    ii = np.clip(np.rint((xc - terrain.x0) / terrain.dx).astype(np.int64), 0, terrain.nx - 1)
    jj = np.clip(np.rint((yc - terrain.y0) / terrain.dy).astype(np.int64), 0, terrain.ny - 1)
    if np.ptp(terrain.z) < 1e-9:
        shade = np.full((h, w), 0.85)
    else:
        # the hillshade of the nodes the window shows and one more on each side: the central differences
        # there are those of the whole DTM
        j0, j1 = max(int(jj.min()) - 1, 0), min(int(jj.max()) + 2, terrain.ny)
        i0, i1 = max(int(ii.min()) - 1, 0), min(int(ii.max()) + 2, terrain.nx)
        hs = hillshade(terrain.z[j0:j1, i0:i1], terrain.dx, terrain.dy)
        shade = 0.35 + 0.6 * hs[(jj - j0)[:, None], (ii - i0)[None, :]]
    img = np.repeat(shade[:, :, None], 3, axis=2)
    return {"px": px, "w": w, "h": h, "x0": x0, "y1": y1, "ii": ii, "jj": jj, "img": img,
            "rgb": (img * 255 + 0.5).astype(np.uint8)}


def _bar(h, vmin, vmax, unit, cmap):
    """The colour bar (uint8 RGB, shape (h, 110, 3)) from ``vmin`` at the bottom to ``vmax`` at the top."""
    bar = np.full((h, 110, 3), 255, np.uint8)
    top, bottom = 20, h - 20
    if bottom - top > 10:
        ramp = colours(np.linspace(1, 0, bottom - top), cmap)
        bar[top:bottom, 8:28] = (ramp[:, None, :] * 255 + 0.5).astype(np.uint8)
        _draw_text(bar, f"{vmax:.4g} {unit}", 32, top)
        _draw_text(bar, f"{vmin:.4g} {unit}", 32, bottom - 10)
    return bar


def _range(values):
    vmin, vmax = (float(np.min(values)), float(np.max(values))) if np.size(values) else (0.0, 1.0)
    return vmin, vmax, (vmax - vmin if vmax > vmin else 1.0)


def particles_preview(terrain, pos, values, *, polygon=None, extent=None, size=800, cmap="viridis", unit="m"):
    """The preview image (uint8 RGB, row 0 at the north) of particles over the terrain.

    Parameters
    ----------
    terrain : Terrain
    pos : ndarray, shape (n, 2), m
    values : ndarray, shape (n,)
        Coloured by their mean per pixel (the particles' thickness).
    polygon : shapely geometry, optional
        Drawn in red (the release boundary ∂Ψ).
    extent : (xmin, ymin, xmax, ymax), optional
        The map's window (default: the terrain's footprint).
    size : int
        Pixels along the longer side of the map.

    Returns
    -------
    rgb : ndarray of uint8, shape (h, w + bar, 3)
    (vmin, vmax) : the colour range
    """
    c = _canvas(terrain, extent, size)
    px, w, h, x0, y1, img = c["px"], c["w"], c["h"], c["x0"], c["y1"], c["img"]
    count = np.zeros(w * h, np.int64)
    total = np.zeros(w * h)
    values = np.asarray(values, dtype=np.float64)
    # the pixel of each particle, by blocks through reused buffers (no fresh pages for millions of particles)
    block = min(len(pos), 1 << 18)
    ci, cj = np.empty(block), np.empty(block)
    for b0 in range(0, len(pos), block):
        b1 = min(len(pos), b0 + block)
        fi, fj = ci[:b1 - b0], cj[:b1 - b0]
        np.subtract(pos[b0:b1, 0], x0, out=fi)
        fi /= px
        np.floor(fi, out=fi)
        np.subtract(y1, pos[b0:b1, 1], out=fj)
        fj /= px
        np.floor(fj, out=fj)
        # the window is the particles' extent with a margin: a block lies wholly inside it but for rare
        # particles on a clipped edge (four reductions instead of a mask of every particle)
        inside = fi.min() >= 0 and fi.max() < w and fj.min() >= 0 and fj.max() < h
        ok = None if inside else (fi >= 0) & (fi < w) & (fj >= 0) & (fj < h)
        fj *= w
        fj += fi                     # the flat pixel index, exact in float64
        wts = values[b0:b1]
        if ok is not None:
            fj, wts = fj[ok], wts[ok]
        flat = fj.astype(np.int64)
        count += np.bincount(flat, minlength=w * h)
        total += np.bincount(flat, weights=wts, minlength=w * h)
    hit = count > 0
    vmin, vmax, span = _range(values)
    mean = np.zeros(w * h)
    mean[hit] = total[hit] / count[hit]
    # composed in uint8 (as field_map): the table's entries where particles are, the background elsewhere
    from .colormaps import lut
    k = np.clip(np.rint((mean - vmin) / span * 255), 0, 255).astype(np.int64).reshape(h, w)
    img = np.where(hit.reshape(h, w)[:, :, None], lut(cmap)[k], c["rgb"])
    if polygon is not None:
        import shapely
        for part in shapely.get_parts(polygon):
            for ring in [part.exterior, *part.interiors]:
                xy = np.asarray(ring.coords)
                seg = np.hypot(*np.diff(xy, axis=0).T)
                k = np.maximum(1, np.ceil(seg / (0.5 * px)).astype(np.int64))
                t = np.concatenate([np.linspace(0, 1, n, endpoint=False) for n in k]) if len(k) else np.zeros(0)
                a = np.repeat(xy[:-1], k, axis=0)
                b = np.repeat(xy[1:], k, axis=0)
                p = a + (b - a) * t[:, None]
                bi = np.floor((p[:, 0] - x0) / px).astype(np.int64)
                bj = np.floor((y1 - p[:, 1]) / px).astype(np.int64)
                m = (bi >= 0) & (bi < w) & (bj >= 0) & (bj < h)
                img[bj[m], bi[m]] = _BOUNDARY
    return np.concatenate([img, _bar(h, vmin, vmax, unit, cmap)], axis=1), (vmin, vmax)


def field_map(terrain, field, shown, *, extent=None, size=800, cmap="viridis", unit="", canvas=None):
    """A map (uint8 RGB, row 0 at the north) of a nodal field on the terrain grid where ``shown``
    (shape (ny, nx), bool), over the hillshade elsewhere, with its colour bar; returns it and the range."""
    from .colormaps import lut
    c = canvas if canvas is not None else _canvas(terrain, extent, size)
    jj, ii = c["jj"], c["ii"]
    vmin, vmax, span = _range(field[shown]) if shown.any() else (0.0, 1.0, 1.0)
    # the colour index and the mask on the nodes the window shows (fewer than its pixels), then each pixel's
    # nearest node's; composed in uint8: the table's entries where shown (what colours() / 255 * 255 rounds
    # back to), the background's pixels elsewhere
    j0, j1, i0, i1 = int(jj.min()), int(jj.max()) + 1, int(ii.min()), int(ii.max()) + 1
    k = np.clip(np.rint((field[j0:j1, i0:i1] - vmin) / span * 255), 0, 255).astype(np.intp)
    k = np.where(shown[j0:j1, i0:i1], k, -1)[(jj - j0)[:, None], (ii - i0)[None, :]]
    rgb = np.where((k >= 0)[:, :, None], lut(cmap)[np.maximum(k, 0)], c["rgb"])
    return np.concatenate([rgb, _bar(c["h"], vmin, vmax, unit, cmap)], axis=1), (vmin, vmax)
