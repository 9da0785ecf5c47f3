"""Constants of the compiled kernels' data layout that their callers need without loading the kernels."""
from __future__ import annotations

#: the box's nodes are grouped in tiles of 2**TILE_SHIFT x 2**TILE_SHIFT: P2G marks the tiles it deposits in
#: (``tiles[tj, ti] = 1``), the grid update and the peak fields visit only those (a spread flow's box is
#: mostly empty: on avaAlr at 10^4 columns late in the run 3 000 columns in a box of 10^5 nodes)
TILE_SHIFT = 3
#: doubles per node of the P2G grid (``mpm.new_grid``): the 7 fields of ``mpm.GRID_FIELDS`` and one pad (0),
#: one 64-byte line per node, so that the quadratic P2G adds a node's fields as one vector (kernels/simd.py)
GRID_STRIDE = 8
