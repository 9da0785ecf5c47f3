"""A small, safe expression language for analytic fields in case files.

Case files may give a thickness or velocity field as a formula of the map coordinates, for example
``thickness = "1 + 2*exp(-((x-50)**2 + (y-50)**2)/150)"``. The formula is parsed with :mod:`ast` and
only the constructs listed here are accepted; nothing is ever passed to ``eval``.

Accepted
--------
numbers; the variables given by the caller (``x``, ``y`` [m], and for terrain-aware fields ``z`` [m],
``slope`` [rad]); constants ``pi`` and ``e``; ``+ - * / ** %``, unary ``-``/``+``; comparisons
``< <= > >= == !=`` and ``&``, ``|`` between them; functions ``sin cos tan arcsin arccos arctan arctan2
sinh cosh tanh exp log log10 sqrt abs minimum maximum where clip hypot floor ceil``.
"""
from __future__ import annotations

import ast
import operator

import numpy as np

from .errors import InputError

_BINOPS = {
    ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
    ast.Pow: operator.pow, ast.Mod: operator.mod, ast.BitAnd: operator.and_, ast.BitOr: operator.or_,
}
_UNARY = {ast.USub: operator.neg, ast.UAdd: operator.pos}
_COMPARE = {
    ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt, ast.GtE: operator.ge,
    ast.Eq: operator.eq, ast.NotEq: operator.ne,
}
_FUNCS = {name: getattr(np, name) for name in (
    "sin", "cos", "tan", "arcsin", "arccos", "arctan", "arctan2", "sinh", "cosh", "tanh", "exp", "log",
    "log10", "sqrt", "abs", "minimum", "maximum", "where", "clip", "hypot", "floor", "ceil")}
_CONSTS = {"pi": np.pi, "e": np.e}


class Expression:
    """A parsed formula, callable on arrays.

    Parameters
    ----------
    source : str
        The formula.
    variables : sequence of str
        Names the formula may use; they are passed as keyword arguments when it is evaluated.
    key, file : optional
        Where the formula came from, for error messages.

    Examples
    --------
    >>> f = Expression("1 + 2*exp(-((x-50)**2 + (y-50)**2)/150)", ("x", "y"))
    >>> float(f(x=50.0, y=50.0))
    3.0
    """

    def __init__(self, source: str, variables=("x", "y"), *, key: str | None = None, file=None):
        self.source = source
        self.variables = tuple(variables)
        self._where = dict(file=file, field=key)
        try:
            tree = ast.parse(source, mode="eval")
        except SyntaxError as exc:
            raise InputError(f"cannot parse the formula {source!r}: {exc.msg}", **self._where,
                             fix="check brackets and operators; powers are written '**'") from None
        self._tree = tree.body
        self._check(self._tree)

    def _bad(self, what: str):
        allowed = ", ".join(self.variables + tuple(_CONSTS))
        raise InputError(f"{what} is not allowed in the formula {self.source!r}", **self._where,
                         fix=f"use numbers, the names {allowed}, arithmetic, comparisons and the functions "
                             f"{', '.join(sorted(_FUNCS))}")

    def _check(self, node):
        if isinstance(node, ast.Constant):
            if not isinstance(node.value, (int, float)) or isinstance(node.value, bool):
                self._bad(f"the constant {node.value!r}")
        elif isinstance(node, ast.Name):
            if node.id not in self.variables and node.id not in _CONSTS:
                self._bad(f"the name {node.id!r}")
        elif isinstance(node, ast.BinOp):
            if type(node.op) not in _BINOPS:
                self._bad(f"the operator {type(node.op).__name__}")
            self._check(node.left)
            self._check(node.right)
        elif isinstance(node, ast.UnaryOp):
            if type(node.op) not in _UNARY:
                self._bad(f"the operator {type(node.op).__name__}")
            self._check(node.operand)
        elif isinstance(node, ast.Compare):
            for op in node.ops:
                if type(op) not in _COMPARE:
                    self._bad(f"the comparison {type(op).__name__}")
            self._check(node.left)
            for c in node.comparators:
                self._check(c)
        elif isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in _FUNCS:
                self._bad(f"the call {ast.unparse(node.func)}()")
            if node.keywords:
                self._bad("a keyword argument")
            for a in node.args:
                self._check(a)
        else:
            self._bad(f"the construct {type(node).__name__!r}")

    def _eval(self, node, env):
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.Name):
            return env[node.id] if node.id in env else _CONSTS[node.id]
        if isinstance(node, ast.BinOp):
            return _BINOPS[type(node.op)](self._eval(node.left, env), self._eval(node.right, env))
        if isinstance(node, ast.UnaryOp):
            return _UNARY[type(node.op)](self._eval(node.operand, env))
        if isinstance(node, ast.Compare):
            left = self._eval(node.left, env)
            result = None
            for op, comp in zip(node.ops, node.comparators):
                right = self._eval(comp, env)
                part = _COMPARE[type(op)](left, right)
                result = part if result is None else np.logical_and(result, part)
                left = right
            return result
        if isinstance(node, ast.Call):
            return _FUNCS[node.func.id](*(self._eval(a, env) for a in node.args))
        raise AssertionError("unchecked node")  # pragma: no cover - _check rejects these

    def __call__(self, **values) -> np.ndarray:
        missing = [v for v in self.variables if v not in values]
        if missing:
            raise TypeError(f"missing values for {missing}")
        with np.errstate(all="ignore"):
            out = self._eval(self._tree, values)
        shape = np.broadcast(*[np.asarray(values[v]) for v in self.variables]).shape
        return np.broadcast_to(np.asarray(out, dtype=float), shape)

    def __repr__(self):
        return f"Expression({self.source!r})"
