"""Vector (SIMD) stencil loops of the quadratic P2G and G2P, written as numba intrinsics in LLVM IR.

Why: the scalar quadratic P2G adds seven accumulators into each of its 3 x 3 nodes, 63 loads, 63 stores
and ~90 multiply-adds per particle; LLVM's vectorisers do not combine them (the seven sums have different
forms, and with ``nsz`` the zero terms that would make them alike fold away). With the grid's fields
padded to :data:`~.layout.GRID_STRIDE` = 8 doubles per node (one 64-byte line), a node's update is one 8-lane
vector: ``g += w A + gwx B + gwy C + ws D`` with ``A = (m, m vx, m vy, 0, ...)``,
``B = (0, 0, 0, -A sxx, -A sxy, 0, ...)``, ``C = (0, 0, 0, -A sxy, -A syy, 0, ...)`` and
``D = (0, 0, 0, 0, 0, V, A, 0)``: 9 vector loads, stores and four multiply-adds each instead. G2P's sums
over the nodes' ``(vx, vy, dvx, dvy)`` are one 4-lane vector per node likewise (with the gradient terms
as a second one). In process at ~1.4·10⁴ columns on an avaAlr state: P2G 29.7 → 21.7 ns per column,
G2P 49.5 → 46.3 (benchmarks/RESULTS.md, "SIMD stencils").

The intrinsics take the arrays' data pointers and flat offsets, so they accept only C-ordered float64
arrays, P2G's grid writeable (a typing error otherwise, never a wrong address), and the kernels that call
them check the last axis's length. Fast-math flags are the kernels' own (:data:`FLAGS`, as ``mpm_compiled.FASTMATH``:
no ``nnan``/``ninf``, so that the accounting's finiteness tests stay). The additions are made in the scalar
kernels' order, node after node, so that a sum differs from theirs only by the rounding of the
multiply-adds' contraction.

This module imports numba, llvmlite and ``layout`` only (the kernels' rule: nothing of the package).
"""
from __future__ import annotations

from llvmlite import ir
from numba.core import types
from numba.core.extending import intrinsic

from .layout import GRID_STRIDE

#: the kernels' fast-math flags on every vector instruction (``mpm_compiled.FASTMATH``)
FLAGS = ("nsz", "arcp", "contract", "afn", "reassoc")

_F64 = ir.DoubleType()
_I32 = ir.IntType(32)
_V8 = ir.VectorType(_F64, 8)
_V4 = ir.VectorType(_F64, 4)


def _c_array(t, ndim):
    return isinstance(t, types.Array) and t.layout == "C" and t.ndim == ndim and t.dtype == types.float64


def _splat(builder, vt, x):
    v = builder.insert_element(ir.Constant(vt, ir.Undefined), x, ir.Constant(_I32, 0))
    return builder.shuffle_vector(v, v, ir.Constant(ir.VectorType(_I32, vt.count), [0] * vt.count))


def _vector(builder, tup):
    """The LLVM 8-vector of a numba tuple of 8 doubles."""
    v = ir.Constant(_V8, [0.0] * 8)
    for q in range(8):
        v = builder.insert_element(v, builder.extract_value(tup, q), ir.Constant(_I32, q))
    return v


def _float_tuple(t, n):
    return isinstance(t, types.BaseTuple) and len(t) == n and all(e == types.float64 for e in t)


@intrinsic
def p2g_stencil(typingctx, grid, k, row, wy, wx, gy, gx, sy, sx, A, B, C, D):
    """Add one particle's quadratic P2G into the 3 x 3 nodes from flat offset ``k`` of ``grid``.

    For node ``(a, b)`` (``a`` the row): ``grid.flat[k + a row + 8 b + q] += wy[a] wx[b] A[q]
    + wy[a] gx[b] B[q] + gy[a] wx[b] C[q] + sy[a] sx[b] D[q]`` for ``q = 0 … 7``.

    Parameters
    ----------
    grid : ndarray, shape (ny, nx, 8), float64, C order
        The accumulators (:data:`GRID_STRIDE` per node).
    k, row : uint64
        Flat offset of the stencil's first node, and of one row (``8 nx``).
    wy, wx, gy, gx, sy, sx : tuple of 3 float
        Weights, their derivatives [1/m] and the spread (volume and area) weights along y and x.
    A, B, C, D : tuple of 8 float
        The per-lane coefficients of ``w``, ``gwx``, ``gwy`` and ``ws``.
    """
    if not (_c_array(grid, 3) and grid.mutable and all(_float_tuple(t, 3) for t in (wy, wx, gy, gx, sy, sx))
            and all(_float_tuple(t, 8) for t in (A, B, C, D))):
        return None
    sig = types.none(grid, k, row, wy, wx, gy, gx, sy, sx, A, B, C, D)

    def codegen(context, builder, signature, args):
        g, k_v, row_v, wy_v, wx_v, gy_v, gx_v, sy_v, sx_v, a_v, b_v, c_v, d_v = args
        data = context.make_array(signature.args[0])(context, builder, g).data
        va, vb, vc, vd = (_vector(builder, t) for t in (a_v, b_v, c_v, d_v))
        for a in range(3):
            wya, gya, sya = (builder.extract_value(t, a) for t in (wy_v, gy_v, sy_v))
            base = builder.add(k_v, builder.mul(row_v, ir.Constant(k_v.type, a)))
            for b in range(3):
                wxb, gxb, sxb = (builder.extract_value(t, b) for t in (wx_v, gx_v, sx_v))
                w = builder.fmul(wya, wxb, flags=FLAGS)
                gwx = builder.fmul(wya, gxb, flags=FLAGS)
                gwy = builder.fmul(gya, wxb, flags=FLAGS)
                ws = builder.fmul(sya, sxb, flags=FLAGS)
                t = builder.fmul(_splat(builder, _V8, w), va, flags=FLAGS)
                t = builder.fadd(t, builder.fmul(_splat(builder, _V8, gwx), vb, flags=FLAGS), flags=FLAGS)
                t = builder.fadd(t, builder.fmul(_splat(builder, _V8, gwy), vc, flags=FLAGS), flags=FLAGS)
                t = builder.fadd(t, builder.fmul(_splat(builder, _V8, ws), vd, flags=FLAGS), flags=FLAGS)
                off = builder.add(base, ir.Constant(k_v.type, GRID_STRIDE * b))
                ptr = builder.bitcast(builder.gep(data, [off]), _V8.as_pointer())
                builder.store(builder.fadd(builder.load(ptr, align=8), t, flags=FLAGS), ptr, align=8)
        return context.get_dummy_value()
    return sig, codegen


@intrinsic
def g2p_stencil(typingctx, nodes, k, row, nf, wy, wx, gy, gx, with_h):
    """One particle's sums over the 3 x 3 nodes from flat offset ``k`` of ``nodes`` (quadratic G2P).

    Parameters
    ----------
    nodes : ndarray, shape (ny, nx, nf), float64, C order, ``nf >= 4`` (``>= 5`` with ``with_h``)
        Nodal ``vx, vy, dvx, dvy[, h]`` (``mpm.NODE_FIELDS``).
    k, row, nf : uint64
        Flat offset of the stencil's first node, of one row (``nf nx``) and of one node.
    wy, wx, gy, gx : tuple of 3 float
        Weights and their derivatives [1/m] along y and x.
    with_h : uint8
        Nonzero: also the thickness sum (field 4).

    Returns
    -------
    tuple of 9 float
        ``Σ w vx, Σ w vy, Σ w dvx, Σ w dvy, Σ gwx vx, Σ gwx vy, Σ gwy vx, Σ gwy vy, Σ w h`` (the last 0
        without ``with_h``), with ``w = wy wx``, ``gwx = wy gx``, ``gwy = gy wx``.
    """
    if not (_c_array(nodes, 3) and all(_float_tuple(t, 3) for t in (wy, wx, gy, gx))):
        return None
    ret = types.UniTuple(types.float64, 9)
    sig = ret(nodes, k, row, nf, wy, wx, gy, gx, with_h)

    def codegen(context, builder, signature, args):
        n_v, k_v, row_v, nf_v, wy_v, wx_v, gy_v, gx_v, h_v = args
        data = context.make_array(signature.args[0])(context, builder, n_v).data
        accw = ir.Constant(_V4, [0.0] * 4)
        accg = ir.Constant(_V4, [0.0] * 4)
        pair = ir.Constant(ir.VectorType(_I32, 4), [0, 1, 0, 1])
        spread = ir.Constant(ir.VectorType(_I32, 4), [0, 0, 1, 1])
        terms = []
        for a in range(3):
            wya, gya = builder.extract_value(wy_v, a), builder.extract_value(gy_v, a)
            base = builder.add(k_v, builder.mul(row_v, ir.Constant(k_v.type, a)))
            for b in range(3):
                wxb, gxb = builder.extract_value(wx_v, b), builder.extract_value(gx_v, b)
                w = builder.fmul(wya, wxb, flags=FLAGS)
                g2 = builder.insert_element(ir.Constant(_V4, ir.Undefined),
                                            builder.fmul(wya, gxb, flags=FLAGS), ir.Constant(_I32, 0))
                g2 = builder.insert_element(g2, builder.fmul(gya, wxb, flags=FLAGS), ir.Constant(_I32, 1))
                g4 = builder.shuffle_vector(g2, g2, spread)            # (gwx, gwx, gwy, gwy)
                p = builder.gep(data, [builder.add(base, builder.mul(nf_v, ir.Constant(k_v.type, b)))])
                v = builder.load(builder.bitcast(p, _V4.as_pointer()), align=8)
                accw = builder.fadd(accw, builder.fmul(_splat(builder, _V4, w), v, flags=FLAGS), flags=FLAGS)
                vv = builder.shuffle_vector(v, v, pair)                # (vx, vy, vx, vy)
                accg = builder.fadd(accg, builder.fmul(g4, vv, flags=FLAGS), flags=FLAGS)
                terms.append((w, p))
        zero = ir.Constant(_F64, 0.0)
        with builder.if_else(builder.icmp_unsigned("!=", h_v, ir.Constant(h_v.type, 0))) as (then, other):
            with then:
                hg = zero
                for w, p in terms:
                    hv = builder.load(builder.gep(p, [ir.Constant(ir.IntType(64), 4)]), align=8)
                    hg = builder.fadd(hg, builder.fmul(w, hv, flags=FLAGS), flags=FLAGS)
                from_then = builder.basic_block
            with other:
                from_other = builder.basic_block
        h = builder.phi(_F64)
        h.add_incoming(hg, from_then)
        h.add_incoming(zero, from_other)
        vals = [builder.extract_element(accw, ir.Constant(_I32, q)) for q in range(4)]
        vals += [builder.extract_element(accg, ir.Constant(_I32, q)) for q in range(4)]
        return context.make_tuple(builder, ret, vals + [h])
    return sig, codegen
