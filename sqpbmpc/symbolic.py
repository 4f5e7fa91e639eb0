r"""One-source symbolic models: SymPy expressions in, exact derivatives and compiled kernels out.

A model is written once, as SymPy expressions in named state and parameter
symbols:

>>> import sympy as sp
>>> from sqpbmpc import symbolic
>>> x, y, h, v, w = sp.symbols("x y h v w")
>>> arc = symbolic.behavior([x, y, h], [v, w], [v * sp.cos(h), v * sp.sin(h), w], name="arc")
>>> arc
SymbolicBehavior(name='arc', n_state=3, n_params=2)
>>> arc.jac_params([0.0, 0.0, 0.0], [2.0, 0.5])
array([[1., 0.],
       [0., 0.],
       [0., 1.]])

and everything else is generated from the same expressions:

- the derivatives :math:`\partial f/\partial x`, :math:`\partial f/\partial\theta`,
  :math:`\partial L/\partial x`, :math:`\partial L/\partial\theta`,
  :math:`\partial\Psi/\partial x` (and the switch cost's two gradients), by
  :func:`sympy.diff`;
- plain NumPy functions of them, the objects' callables: a
  :class:`SymbolicBehavior` *is* a :class:`~sqpbmpc.Behavior`, a
  :class:`SymbolicRunningCost` a :class:`~sqpbmpc.RunningCost`, and so on, with
  every derivative supplied (``jac_x_supplied`` is true), so that
  :class:`~sqpbmpc.SwitchedProblem` and :func:`~sqpbmpc.check_derivatives` take
  them unchanged;
- the in-place kernels of :mod:`sqpbmpc.compiled` for all intervals of a
  problem at once (:func:`compiled_model`), compiled with :func:`numba.njit`;
- a path constraint's values and Jacobians at all nodes and rows of a plan,
  as loops compiled with :func:`numba.njit` (:func:`path_constraint`).

Code generation
---------------
Each generated function is the common-subexpression elimination
(:func:`sympy.cse`) of all of its outputs together (the vector field and the
running cost of an interval share :math:`\cos x_3`, its four derivative blocks
share far more), printed line by line by a :class:`sympy.printing.numpy.NumPyPrinter`,
which is what :func:`sympy.lambdify` with ``cse=True`` does, but as the text of
a module of our own so that it can be compiled by numba and kept on disk. The
compiled functions write only the entries that are not identically zero: the
kernels hand their output arrays over zero-filled.

Symbols are renamed to canonical ones (``_x0, _x1, ...`` for the state, ``_p0, ...``
for the parameters) declared real, so that :math:`\frac{d}{dx}|x| = \operatorname{sign} x`
and two models that differ only in their symbols' names are one model.

Absolute time
-------------
Dynamics and running and terminal costs may hold the absolute time
:data:`t` (a reference to track, ``(y - sp.sin(symbolic.t))**2``): the
kernels evaluate every RK4 stage at its own time, and the adjoint sweep
differentiates through those times, which move with the switch times
(:mod:`sqpbmpc.adjoint`), so the gradient stays exact. The plain functions
take it as a last argument, ``t=0.0`` by default (``dynamics(x, theta, t)``,
``fun(x, theta, env, t)``; ``jac_t`` and ``grad_t`` are the time
derivatives), and such objects say ``time_dependent``; a terminal cost is
evaluated at the end of the horizon :math:`t_0 + \Delta`.

Environment data
----------------
A running or terminal cost may depend on the environment :math:`O(t_0)`, an
``(m, d)`` float array whose rows are, e.g., the points of a sensor scan,
through terms summed over its rows, :func:`env_sum`:

.. math::

    \texttt{env\_sum}((o_1, \dots, o_d), g) = \sum_{k=1}^{m} g(x, \theta, o = O_{k,:}),

as in the navigation problem's obstacle cost
:math:`\rho_3 \sum_k e^{-\rho_4 |p - o_k|^2}`. Its derivatives are the sums of
the derivatives of :math:`g`; the compiled kernels run one loop over the rows
for all the sums of a function, the plain functions vectorize over them.

The disk cache
--------------
Deriving, generating and above all compiling takes seconds (numba compiles a
model's simulation and adjoint kernels with its functions inlined); a second
process does not pay it again. Every generated module (the plain functions of
each part, the kernels of each compiled model and of each compiled path
constraint) is written to
:func:`cache_dir` (``$SQPBMPC_CACHE_DIR`` when set, else the user cache folder)
under a name derived from a SHA-256 key of the canonical expressions
(:func:`sympy.srepr`, with the symbols' order), the versions of sqpbmpc, SymPy,
numba, NumPy and Python, and the sources of the kernels it inlines; it is
executed from there, so that numba's own ``cache=True`` keeps the machine code
next to it. Entries are written through a temporary file and
:func:`os.replace`, so concurrent processes never see half an entry; each
stores its key and the checksum of its text, and an entry that does not match
(stale or corrupt), or whose numba files cannot be read back, is rebuilt, never
trusted. Without a writable cache folder the modules are made in memory.
:func:`cache_info` says what this process built, loaded or rebuilt.

What is supported
-----------------
Arithmetic and powers, ``exp``, ``log``, the trigonometric, inverse
trigonometric and hyperbolic functions, ``atan2``, ``Abs``, ``sign``, ``Min``,
``Max``, ``Heaviside`` and ``Piecewise`` (with relational conditions joined by
``&``, ``|``, ``~``), numbers and the constants ``pi`` and ``E``. The
derivatives of the functions that are not smooth are taken where they are
(``DiracDelta`` terms are dropped). Anything else (a free symbol that is
neither a state nor a parameter symbol, an undefined function, complex numbers
or functions, sums, integrals, ...) is a :class:`~sqpbmpc.ProblemDefinitionError`
that names it, raised when the object is made.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import sys
import types
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import platformdirs
import sympy as sp
from sympy.core.function import AppliedUndef
from sympy.printing.numpy import NumPyPrinter

from ._atomic import atomic_write_text
from ._validation import check_callable, finite_float
from .compiled import CompiledModel
from .constraints import PathConstraint, TerminalConstraint
from .exceptions import InvalidArgumentError, ProblemDefinitionError
from .problem import Behavior, RunningCost, SwitchCost, TerminalCost

__all__ = [
    "t",
    "env_sum",
    "EnvSum",
    "behavior",
    "running_cost",
    "terminal_cost",
    "switch_cost",
    "SymbolicBehavior",
    "SymbolicRunningCost",
    "SymbolicTerminalCost",
    "SymbolicSwitchCost",
    "terminal_constraint",
    "path_constraint",
    "SymbolicTerminalConstraint",
    "SymbolicPathConstraint",
    "compiled_model",
    "model_for",
    "cache_dir",
    "cache_info",
]

#: The absolute time :math:`t` (a real SymPy symbol).
t = sp.Symbol("t", real=True)

#: Version of the generated code's layout; part of every cache key.
_CODEGEN_VERSION = 5


def _canonical(prefix: str, count: int) -> list[sp.Symbol]:
    return [sp.Symbol(f"_{prefix}{k}", real=True) for k in range(count)]


_T = sp.Symbol("_t", real=True)

#: Functions the generated code knows how to print and differentiate.
_SMOOTH = (sp.exp, sp.log, sp.sin, sp.cos, sp.tan, sp.asin, sp.acos, sp.atan, sp.atan2, sp.sinh, sp.cosh,
           sp.tanh, sp.asinh, sp.acosh, sp.atanh)
_NONSMOOTH = (sp.Abs, sp.sign, sp.Min, sp.Max, sp.Heaviside, sp.Piecewise)
_ALLOWED_FUNCTIONS = frozenset(_SMOOTH + _NONSMOOTH)
_COMPLEX_FUNCTIONS = (sp.re, sp.im, sp.arg, sp.conjugate)


# --------------------------------------------------------------------------- environment sums
class EnvSum(sp.Expr):
    r"""A term summed over the rows of the environment array: :math:`\sum_k g(O_{k,:})`.

    Made by :func:`env_sum`; ``args`` are the summand :math:`g`, written in the
    canonical row symbols ``_o0 .. _o{d-1}``, and the row width ``d``. It
    differentiates termwise and cannot be nested.
    """

    is_commutative = True
    is_real = True

    def __new__(cls, inner, width):
        """The sum of ``inner`` (in the canonical row symbols) over rows of width ``width``; 0 for ``inner = 0``."""
        inner = sp.sympify(inner)
        width = sp.Integer(width)
        if inner.has(EnvSum):
            raise ProblemDefinitionError("env_sum terms cannot be nested")
        if inner == 0:
            return sp.S.Zero
        return super().__new__(cls, inner, width)

    @property
    def inner(self) -> sp.Expr:
        """The summand, in the canonical row symbols."""
        return self.args[0]

    @property
    def width(self) -> int:
        """The number of columns of a row."""
        return int(self.args[1])

    @property
    def row_symbols(self) -> list[sp.Symbol]:
        """The canonical row symbols ``_o0 .. _o{d-1}`` bound by the sum."""
        return _canonical("o", self.width)

    @property
    def free_symbols(self) -> set:
        """The summand's free symbols but the row symbols, which the sum binds."""
        return self.inner.free_symbols - set(self.row_symbols)

    def _eval_derivative(self, s):
        return EnvSum(sp.diff(self.inner, s), self.width)

    def _sympystr(self, printer) -> str:
        return f"env_sum({printer._print(self.inner)})"


def env_sum(row: Sequence[sp.Symbol] | sp.Symbol, expr) -> sp.Expr:
    r"""The sum of ``expr`` over the rows of the environment array.

    Parameters
    ----------
    row : sequence of d SymPy symbols, or one symbol
        Names for the columns of one row :math:`O_{k,:}` of the ``(m, d)``
        environment array; they are bound inside the sum only.
    expr : SymPy expression
        The summand :math:`g(x, \theta, o)`, in the state, parameter and row
        symbols (and :data:`t`).

    Returns
    -------
    SymPy expression
        :math:`\sum_{k=1}^m g(x, \theta, O_{k,:})` (zero for an empty array),
        for use in :func:`running_cost` and :func:`terminal_cost`.

    Raises
    ------
    ProblemDefinitionError
        If ``row`` is not a sequence of distinct symbols, or the sums are nested.

    Examples
    --------
    The navigation problem's obstacle term over scan points :math:`o_k`:

    >>> import sympy as sp
    >>> x, y, ox, oy = sp.symbols("x y ox oy")
    >>> env_sum((ox, oy), 50 * sp.exp(-4 * ((x - ox) ** 2 + (y - oy) ** 2)))
    env_sum(50*exp(-4*(-_o0 + x)**2 - 4*(-_o1 + y)**2))
    """
    if isinstance(row, sp.Symbol):
        row = (row,)
    row = tuple(row)
    if not row or not all(isinstance(s, sp.Symbol) for s in row) or len(set(row)) != len(row):
        raise ProblemDefinitionError(f"env_sum needs a sequence of distinct symbols for a row, got {row!r}")
    inner = _sympify(expr, "env_sum")
    return EnvSum(inner.xreplace(dict(zip(row, _canonical("o", len(row))))), len(row))


# --------------------------------------------------------------------------- definitions
def _sympify(expr, what: str) -> sp.Expr:
    try:
        return sp.sympify(expr, strict=True)
    except (sp.SympifyError, TypeError) as exc:
        raise ProblemDefinitionError(f"{what}: {expr!r} is not a SymPy expression") from exc


def _symbols(seq, what: str) -> tuple[sp.Symbol, ...]:
    if isinstance(seq, sp.Symbol):
        seq = (seq,)
    try:
        out = tuple(seq)
    except TypeError as exc:
        raise ProblemDefinitionError(f"{what} must be a sequence of SymPy symbols") from exc
    for s in out:
        if not isinstance(s, sp.Symbol):
            raise ProblemDefinitionError(f"{what} must hold SymPy symbols, got {s!r}")
        if s == t:
            raise ProblemDefinitionError(f"{what} cannot hold the time symbol t")
    if len(set(out)) != len(out):
        raise ProblemDefinitionError(f"{what} holds a symbol twice: {out}")
    return out


def _names(syms) -> str:
    return ", ".join(sorted(str(s) for s in syms))


def _check_supported(expr: sp.Expr, what: str) -> None:
    """Raise a ProblemDefinitionError naming the first part of ``expr`` that code generation cannot handle."""
    for node in sp.preorder_traversal(expr):
        if isinstance(node, AppliedUndef):
            raise ProblemDefinitionError(f"{what}: the undefined function {node} is not supported")
        if isinstance(node, _COMPLEX_FUNCTIONS):
            raise ProblemDefinitionError(f"{what}: {node} is not a real function; models are real-valued")
        if node is sp.I or (isinstance(node, sp.Number) and not node.is_extended_real):
            raise ProblemDefinitionError(f"{what}: the complex number {node} is not supported")
        if node in (sp.nan, sp.zoo):
            raise ProblemDefinitionError(f"{what}: {node} is not supported")
        if isinstance(node, sp.Function) and type(node) not in _ALLOWED_FUNCTIONS:
            raise ProblemDefinitionError(
                f"{what}: the function {type(node).__name__} (in {node}) is not supported; supported are "
                f"{_names(f.__name__ for f in _ALLOWED_FUNCTIONS)}"
            )
        if isinstance(node, (sp.Derivative, sp.Integral, sp.Sum, sp.Product, sp.Subs, sp.MatrixBase,
                             sp.Order, sp.Indexed, sp.IndexedBase)):
            raise ProblemDefinitionError(f"{what}: {type(node).__name__} ({node}) is not supported")


class _Spec:
    """The canonical form of one symbolic part: expressions in ``_x``, ``_p`` (``_q``), ``_t``; its key.

    ``kind`` is ``"behavior"``, ``"running"``, ``"terminal"``, ``"switch"``,
    ``"terminal_constraint"`` or ``"path"``; ``exprs`` the canonical
    expressions (the vector field, one cost, the constraint's components);
    a path constraint's row symbols become ``_o``; the derivatives are
    computed on first use (:meth:`derivatives`).
    """

    __slots__ = ("kind", "n", "p", "exprs", "width", "timed", "key", "_derivs")

    def __init__(self, kind: str, state, params, exprs, what: str, prev_params=(), row=()):
        state = _symbols(state, f"{what}: state")
        params = _symbols(params, f"{what}: params")
        prev = _symbols(prev_params, f"{what}: prev_params")
        row = _symbols(row, f"{what}: row")
        both = (set(state) & set(params)) | (set(state) & set(prev)) | (set(params) & set(prev))
        if both:
            raise ProblemDefinitionError(f"{what}: {_names(both)} cannot be both state and parameter symbols")
        both = set(row) & (set(state) | set(params))
        if both:
            raise ProblemDefinitionError(f"{what}: {_names(both)} cannot be both row and state or parameter symbols")
        X = _canonical("x", len(state))
        P = _canonical("p", len(params))
        Q = _canonical("q", len(prev))
        R = _canonical("o", len(row))
        mapping = {**dict(zip(state, X)), **dict(zip(params, P)), **dict(zip(prev, Q)), **dict(zip(row, R)), t: _T}
        allowed = set(X) | set(P) | set(Q) | set(R) | {_T}
        canon = []
        for e in exprs:
            e = _sympify(e, what)
            if isinstance(e, sp.logic.boolalg.Boolean) and not isinstance(e, sp.Expr):
                raise ProblemDefinitionError(f"{what}: {e} is a condition, not a number")
            ce = e.xreplace(mapping)
            stray = ce.free_symbols - allowed
            if stray:
                hint = ("; the time is sqpbmpc.symbolic.t" if any(str(s) == "t" for s in stray) else "")
                rows = f"row ({_names(row)})" if row else "the row of an env_sum"
                raise ProblemDefinitionError(
                    f"{what}: the symbol(s) {_names(stray)} are neither state ({_names(state) or 'none'}), "
                    f"parameters ({_names(tuple(params) + tuple(prev)) or 'none'}), t nor {rows}{hint}"
                )
            _check_supported(e, what)
            canon.append(ce)
        sums = [s for e in canon for s in e.atoms(EnvSum)]
        if sums and kind not in ("running", "terminal"):
            raise ProblemDefinitionError(
                f"{what}: environment data (env_sum) can only enter running and terminal costs"
                + ("; a path constraint reads the environment through its row symbols" if kind == "path" else "")
            )
        widths = {s.width for s in sums}
        if len(widths) > 1:
            raise ProblemDefinitionError(f"{what}: env_sum rows of different widths {sorted(widths)}; the "
                                         "environment is one array")
        timed = any(e.has(_T) for e in canon)
        if timed and kind in ("switch", "terminal_constraint", "path"):
            raise ProblemDefinitionError(f"{what}: a {'switch cost' if kind == 'switch' else 'constraint'} "
                                         "cannot depend on the time t")
        self.kind = kind
        self.n = len(state)
        self.p = len(params)
        self.exprs = tuple(canon)
        self.width = widths.pop() if widths else len(row)
        self.timed = timed
        self.key = _digest(kind, self.n, self.p, len(prev), *(sp.srepr(e) for e in canon),
                           *((len(row),) if row else ()))
        self._derivs: dict[str, sp.Matrix] | None = None

    def derivatives(self) -> dict[str, sp.Matrix]:
        """The expressions and their derivatives as matrices, by name (computed once)."""
        if self._derivs is None:
            X, P, Q = _canonical("x", self.n), _canonical("p", self.p), _canonical("q", self.p)
            e = sp.Matrix(self.exprs)
            d = {"value": e}
            if self.kind in ("behavior", "running"):
                d["dx"] = _diff(e, X)
                d["dp"] = _diff(e, P)
                d["dt"] = _diff(e, [_T])
            elif self.kind in ("terminal", "terminal_constraint"):
                d["dx"] = _diff(e, X)
            elif self.kind == "path":
                d["dx"] = _diff(e, X)
                d["dp"] = _diff(e, P)
            else:
                d["dp"] = _diff(e, P)
                d["dq"] = _diff(e, Q)
            self._derivs = d
        return self._derivs


def _drop_delta(expr: sp.Expr) -> sp.Expr:
    return expr.replace(lambda a: isinstance(a, sp.DiracDelta), lambda a: sp.S.Zero)


def _diff(e: sp.Matrix, syms) -> sp.Matrix:
    """The Jacobian of a column ``e`` with respect to ``syms``, derivatives of steps (DiracDelta) dropped."""
    J = sp.Matrix(e.shape[0], len(syms), lambda i, j: _drop_delta(sp.diff(e[i], syms[j])))
    for entry in J:
        if entry.has(sp.Derivative, sp.Subs):
            raise ProblemDefinitionError(f"could not differentiate to a closed form: {entry}")
    return J


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for part in (_CODEGEN_VERSION,) + parts:
        h.update(str(part).encode())
        h.update(b"\0")
    return h.hexdigest()


# --------------------------------------------------------------------------- printing
class _Printer(NumPyPrinter):
    """NumPy printing for the generated functions; ``scalar`` for numba (conditional expressions, no arrays)."""

    def __init__(self, scalar: bool):
        super().__init__({"fully_qualified_modules": True, "strict": True})
        self.scalar = scalar

    def _print_Float(self, expr):
        return repr(float(expr))

    def _print_Pow(self, expr, rational=False):
        base, ex = expr.args
        if ex.is_Integer and ex < 0:
            return f"(1.0/({self._print(base ** (-ex))}))"
        return super()._print_Pow(expr, rational=rational)

    def _print_Min(self, expr):
        return self._fold("minimum", "min", expr.args)

    def _print_Max(self, expr):
        return self._fold("maximum", "max", expr.args)

    def _fold(self, ufunc, builtin, args):
        out = self._print(args[0])
        for a in args[1:]:
            out = f"{builtin}({out}, {self._print(a)})" if self.scalar else f"numpy.{ufunc}({out}, {self._print(a)})"
        return out

    def _print_Abs(self, expr):
        return f"abs({self._print(expr.args[0])})" if self.scalar else f"numpy.abs({self._print(expr.args[0])})"

    def _print_Heaviside(self, expr):
        a = self._print(expr.args[0])
        h0 = self._print(expr.args[1]) if len(expr.args) > 1 else "0.5"
        if self.scalar:
            return f"(1.0 if {a} > 0 else ({h0} if {a} == 0 else 0.0))"
        return f"numpy.heaviside({a}, {h0})"

    def _print_Piecewise(self, expr):
        out = "numpy.nan"
        for e, c in reversed(expr.args):
            if c == sp.true:
                out = self._print(e)
            elif self.scalar:
                out = f"(({self._print(e)}) if ({self._print(c)}) else ({out}))"
            else:
                out = f"numpy.where({self._print(c)}, {self._print(e)}, {out})"
        return out

    def _print_Relational(self, expr):
        ops = {"==": "==", "!=": "!=", "<": "<", "<=": "<=", ">": ">", ">=": ">="}
        return f"({self._print(expr.lhs)} {ops[expr.rel_op]} {self._print(expr.rhs)})"

    def _print_And(self, expr):
        if self.scalar:
            return "(" + " and ".join(self._print(a) for a in expr.args) + ")"
        return "numpy.logical_and.reduce((" + ", ".join(self._print(a) for a in expr.args) + "))"

    def _print_Or(self, expr):
        if self.scalar:
            return "(" + " or ".join(self._print(a) for a in expr.args) + ")"
        return "numpy.logical_or.reduce((" + ", ".join(self._print(a) for a in expr.args) + "))"

    def _print_Not(self, expr):
        a = self._print(expr.args[0])
        return f"(not {a})" if self.scalar else f"numpy.logical_not({a})"

    def _print_BooleanTrue(self, expr):
        return "True"

    def _print_BooleanFalse(self, expr):
        return "False"

    def _print_EnvSum(self, expr):  # replaced by accumulators before printing
        raise ProblemDefinitionError("internal error: an env_sum reached the printer")


_SCALAR = _Printer(scalar=True)
_ARRAY = _Printer(scalar=False)


def _body(outputs, ret, scalar: bool, env: str = "env", store: str | None = None) -> list[str]:
    """The lines of a generated function body (indented by 4).

    ``outputs`` are ``(target, expr)`` pairs written as ``target = expr`` where
    ``expr`` is not identically zero; ``ret`` an expression returned as a float
    (or ``None``), or with ``store`` assigned to it instead. All expressions are CSE'd together; the env sums become
    accumulators, computed first in one loop over the rows (``scalar``) or
    vectorized over them. Everything but the summands is a scalar, printed as
    such in both cases (a ``Piecewise`` evaluates only the branch it takes).
    """
    pr = _SCALAR if scalar else _ARRAY
    exprs = [e for _, e in outputs] + ([ret] if ret is not None else [])
    sums = sorted({s for e in exprs for s in e.atoms(EnvSum)}, key=sp.default_sort_key)
    acc = {s: sp.Symbol(f"_a{k}", real=True) for k, s in enumerate(sums)}
    exprs = [e.xreplace(acc) for e in exprs]
    used = set().union(*(e.free_symbols for e in exprs), *(s.free_symbols for s in sums))
    lines = []
    for sym in sorted(used - set(acc.values()), key=lambda s: s.name):
        name = sym.name
        if name == "_t":
            lines.append("_t = t")
        else:
            arr = {"_x": "x", "_p": "th", "_q": "thp"}[name[:2]]
            lines.append(f"{name} = {arr}[{int(name[2:])}]")
    if sums:
        width = sums[0].width
        rep, red = sp.cse([s.inner for s in sums], symbols=sp.numbered_symbols("_r"))
        if scalar:
            lines += [f"{a} = 0.0" for a in acc.values()]
            lines.append(f"for _k in range({env}.shape[0]):")
            ind = "    "
            lines += [f"{ind}_o{j} = {env}[_k, {j}]" for j in range(width)]
            lines += [f"{ind}{s} = {pr.doprint(e)}" for s, e in rep]
            lines += [f"{ind}{a} += {pr.doprint(e)}" for a, e in zip(acc.values(), red)]
        else:
            lines += [f"_o{j} = {env}[:, {j}]" for j in range(width)]
            lines += [f"{s} = {pr.doprint(e)}" for s, e in rep]
            lines += [f"{a} = numpy.sum(numpy.broadcast_to({pr.doprint(e)}, {env}.shape[:1]))"
                      for a, e in zip(acc.values(), red)]
    rep, red = sp.cse(exprs, symbols=sp.numbered_symbols("_s"))
    lines += [f"{s} = {_SCALAR.doprint(e)}" for s, e in rep]
    for (target, _), e in zip(outputs, red):
        if e != 0:
            lines.append(f"{target} = {_SCALAR.doprint(e)}")
    if ret is not None:
        value = _SCALAR.doprint(red[-1])
        lines.append(f"{store} = {value}" if store else f"return float({value})")
    return ["    " + line for line in lines]


def _entries(name: str, M: sp.Matrix, vector: bool):
    """``(target, expr)`` pairs of a matrix written into the array ``name``."""
    if vector:
        return [(f"{name}[{i}]", e) for i, e in enumerate(M)]
    return [(f"{name}[{i}, {j}]", M[i, j]) for i in range(M.shape[0]) for j in range(M.shape[1])]


def _plain_function(fname: str, args: str, prologue: list[str], shape, outputs, ret=None) -> list[str]:
    """A plain NumPy function returning a new array of ``shape`` (or the float ``ret``).

    Its arithmetic runs under ``numpy.errstate(all="ignore")``, as the compiled
    kernels run with ``error_model="numpy"``: a value computed but not taken
    (the other branch of a ``Piecewise``) warns of nothing, and a non-finite
    result is found by the simulation, which reports it.
    """
    lines = [f"def {fname}({args}):"] + ["    " + p for p in prologue]
    lines.append("    with numpy.errstate(all='ignore'):")
    if shape is not None:
        lines.append(f"        out = numpy.zeros({shape!r})")
        lines += ["    " + b for b in _body(outputs, None, scalar=False)]
        lines.append("        return out")
    else:
        lines += ["    " + b for b in _body([], ret, scalar=False)]
    return lines + [""]


def _plain_rows_function(fname: str, args: str, prologue: list[str], ret) -> list[str]:
    """A plain NumPy function returning the float ``ret`` of every row ``x`` of ``X``, as one array.

    The body is :func:`_plain_function`'s, run once per row under one
    ``numpy.errstate``: row ``b`` gets exactly the number that the one-point
    function gives for ``X[b]`` (the same scalar operations in the same order).
    """
    lines = [f"def {fname}({args}):"] + ["    " + p for p in prologue]
    lines += ["    out = numpy.empty(X.shape[0])", "    with numpy.errstate(all='ignore'):",
              "        for _b in range(X.shape[0]):", "            x = X[_b]"]
    lines += ["        " + b for b in _body([], ret, scalar=False, store="out[_b]")]
    return lines + ["    return out", ""]


def _path_parts(outputs):
    """The CSE of a path constraint's outputs: the reads of the symbols used, the replacements, the outputs.

    ``outputs`` are ``(index, expr)`` pairs, ``index`` the trailing index of
    the entry (``""`` or ``", j"``). Returns ``(reads, rep, out)``: ``reads``
    the ``(symbol name, kind, column)`` of each state (``"_x"``), parameter
    (``"_p"``) and row (``"_o"``) symbol used, ``rep`` the ``(symbol, expr)``
    replacements and ``out`` the ``(index, expr)`` outputs that are not
    identically zero.
    """
    rep, red = sp.cse([e for _, e in outputs], symbols=sp.numbered_symbols("_s"))
    used = set().union(*(e.free_symbols for e in red), *(e.free_symbols for _, e in rep))
    reads = [(s.name, s.name[:2], int(s.name[2:])) for s in sorted(used - {s for s, _ in rep}, key=lambda s: s.name)]
    return reads, rep, [(index, e) for (index, _), e in zip(outputs, red) if e != 0]


def _path_function(fname: str, tail: str, outputs) -> list[str]:
    """A function of ``(X, Th, O)`` evaluating a path constraint's outputs at K nodes and S rows at once.

    ``X`` is ``(K, n)``, ``Th`` ``(K, p)`` (the parameters of each node's
    interval) and ``O`` ``(S, d)`` (the rows); node ``k`` and row ``r`` give
    entry ``[k, r]`` of the result, of shape ``(K, S) + tail``. The state and
    parameter symbols are columns ``(K, 1)``, the row symbols ``(S,)``, and
    every expression (CSE'd together) is printed for arrays, so it broadcasts
    to ``(K, S)``.
    """
    reads, rep, out = _path_parts(outputs)
    lines = [f"def {fname}(X, Th, O):", "    with numpy.errstate(all='ignore'):",
             f"        out = numpy.zeros((X.shape[0], O.shape[0]{tail}))"]
    lines += [f"        {name} = " + {"_x": f"X[:, {j}, None]", "_p": f"Th[:, {j}, None]", "_o": f"O[:, {j}]"}[kind]
              for name, kind, j in reads]
    lines += [f"        {s} = {_ARRAY.doprint(e)}" for s, e in rep]
    lines += [f"        out[:, :{index}] = {_ARRAY.doprint(e)}" for index, e in out]
    return lines + ["        return out", ""]


def _path_kernel(fname: str, tail: str, outputs) -> list[str]:
    """The compiled flavour of :func:`_path_function`: a numba loop over the nodes and, inside, the rows.

    The same CSE'd expressions, printed for scalars, in the same order of
    operations, without the temporary arrays of every subexpression: the same
    numbers for finite inputs where the arithmetic is +, -, *, / and squares,
    equal to rounding otherwise (numba multiplies out an integer power that
    NumPy rounds once, ``x**3``; elementary functions may differ in the last
    bit between libm and NumPy's vector loops).
    """
    reads, rep, out = _path_parts(outputs)
    lines = ["@_jit", f"def {fname}(X, Th, O):", f"    out = numpy.zeros((X.shape[0], O.shape[0]{tail}))"]
    if not out:
        return lines + ["    return out", ""]
    lines.append("    for _k in range(X.shape[0]):")
    lines += [f"        {name} = {'X' if kind == '_x' else 'Th'}[_k, {j}]" for name, kind, j in reads if kind != "_o"]
    lines.append("        for _r in range(O.shape[0]):")
    lines += [f"            {name} = O[_r, {j}]" for name, kind, j in reads if kind == "_o"]
    lines += [f"            {s} = {_SCALAR.doprint(e)}" for s, e in rep]
    lines += [f"            out[_k, _r{index}] = {_SCALAR.doprint(e)}" for index, e in out]
    return lines + ["    return out", ""]


def _path_outputs(spec: _Spec):
    """``(name, tail, outputs)`` of a path constraint's three functions: the value and both Jacobians."""
    d = spec.derivatives()
    return (("value", "", [("", d["value"][0])]),
            ("dx", f", {spec.n}", [(f", {j}", e) for j, e in enumerate(d["dx"])]),
            ("dp", f", {spec.p}", [(f", {j}", e) for j, e in enumerate(d["dp"])]))


def _path_kernel_source(spec: _Spec, cache: bool) -> str:
    """The module text of a path constraint's compiled functions (see :func:`_path_kernel`)."""
    lines = [f"# sqpbmpc symbolic {spec.kind}, compiled functions", "import numba", "import numpy", "",
             f"_jit = numba.njit(cache={cache}, nogil=True, error_model='numpy')", ""]
    for fname, tail, outputs in _path_outputs(spec):
        lines += _path_kernel(fname, tail, outputs)
    return "\n".join(lines)


def _plain_source(spec: _Spec) -> str:
    """The module text of a part's plain NumPy functions (see :func:`_plain_module`)."""
    d = spec.derivatives()
    n, p = spec.n, spec.p
    head = [f"# sqpbmpc symbolic {spec.kind}, plain functions", "import numpy",
            "from sqpbmpc.symbolic import _vec, _mat, _rows", ""]
    xs = [f"x = _vec(x, {n}, 'x')"]
    ths = [f"th = _vec(th, {p}, 'theta')"]
    envs = [f"env = _rows(env, {spec.width})"] if spec.width else []
    L = []
    if spec.kind == "behavior":
        L += _plain_function("value", "x, th, t=0.0", xs + ths, (n,), _entries("out", d["value"], True))
        L += _plain_function("dx", "x, th, t=0.0", xs + ths, (n, n), _entries("out", d["dx"], False))
        L += _plain_function("dp", "x, th, t=0.0", xs + ths, (n, p), _entries("out", d["dp"], False))
        L += _plain_function("dt", "x, th, t=0.0", xs + ths, (n,), _entries("out", d["dt"], True))
    elif spec.kind == "running":
        args = "x, th, env=None, t=0.0"
        L += _plain_function("value", args, xs + ths + envs, None, [], d["value"][0])
        L += _plain_function("dx", args, xs + ths + envs, (n,), _entries("out", d["dx"], True))
        L += _plain_function("dp", args, xs + ths + envs, (p,), _entries("out", d["dp"], True))
        L += _plain_function("dt", args, xs + ths + envs, None, [], d["dt"][0])
    elif spec.kind == "terminal":
        L += _plain_function("value", "x, env=None, t=0.0", xs + envs, None, [], d["value"][0])
        L += _plain_function("dx", "x, env=None, t=0.0", xs + envs, (n,), _entries("out", d["dx"], True))
        L += _plain_rows_function("value_rows", "X, env=None, t=0.0", [f"X = _mat(X, {n}, 'X')"] + envs,
                                  d["value"][0])
    elif spec.kind == "terminal_constraint":
        m = len(spec.exprs)
        L += _plain_function("value", "x, env=None", xs, (m,), _entries("out", d["value"], True))
        L += _plain_function("dx", "x, env=None", xs, (m, n), _entries("out", d["dx"], False))
    elif spec.kind == "path":
        for fname, tail, outputs in _path_outputs(spec):
            L += _path_function(fname, tail, outputs)
    else:
        thp = [f"thp = _vec(thp, {p}, 'theta_prev')"]
        L += _plain_function("value", "th, thp", ths + thp, None, [], d["value"][0])
        L += _plain_function("dp", "th, thp", ths + thp, (p,), _entries("out", d["dp"], True))
        L += _plain_function("dq", "th, thp", ths + thp, (p,), _entries("out", d["dq"], True))
    return "\n".join(head + L)


def _vec(a, size: int, what: str) -> np.ndarray:
    """``a`` as a float vector of length ``size`` (used by the generated plain functions)."""
    out = np.asarray(a, dtype=float)
    if out.shape != (size,):
        raise InvalidArgumentError(f"{what} has shape {out.shape}; the symbolic model expects ({size},)")
    return out


def _mat(a, size: int, what: str) -> np.ndarray:
    """``a`` as a float array of rows of length ``size`` (used by the generated plain functions)."""
    out = np.asarray(a, dtype=float)
    if out.ndim != 2 or out.shape[1] != size:
        raise InvalidArgumentError(f"{what} has shape {out.shape}; the symbolic model expects (B, {size})")
    return out


def _rows(env, width: int) -> np.ndarray:
    """The environment as an ``(m, width)`` float array (``None`` is no rows)."""
    if env is None:
        return np.zeros((0, width))
    try:
        out = np.asarray(env, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"env must be an (m, {width}) array of numbers") from exc
    if out.size == 0:
        return np.zeros((0, width))
    if out.ndim != 2 or out.shape[1] != width:
        raise InvalidArgumentError(f"env has shape {out.shape}; the symbolic cost sums over rows of width {width}")
    return out


# --------------------------------------------------------------------------- the disk cache
_MODULES: dict[str, types.ModuleType] = {}
_STATUS = {"built": 0, "loaded": 0, "rebuilt": 0, "memory": 0}


def cache_dir() -> Path:
    """The folder of the on-disk cache: ``$SQPBMPC_CACHE_DIR`` when set, else the user cache folder.

    The user cache folder is :func:`platformdirs.user_cache_dir` of ``"sqpbmpc"``
    (``$XDG_CACHE_HOME/sqpbmpc`` or ``~/.cache/sqpbmpc`` on Linux,
    ``~/Library/Caches/sqpbmpc`` on macOS, ``%LOCALAPPDATA%\\sqpbmpc\\Cache`` on Windows).
    Generated modules are kept in its ``symbolic`` subfolder, numba's machine code next to them.
    """
    env = os.environ.get("SQPBMPC_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    return Path(platformdirs.user_cache_dir("sqpbmpc", appauthor=False))


def cache_info() -> dict[str, int]:
    """How this process got its generated modules so far: counts of ``built``, ``loaded``, ``rebuilt``, ``memory``.

    ``built``: generated and written to the cache; ``loaded``: read from it
    (its key and checksum verified); ``rebuilt``: an entry was there but stale
    or corrupt, and was generated anew; ``memory``: generated without a
    writable cache folder (nothing kept).
    """
    return dict(_STATUS)


def _environment_key() -> str:
    """What generated code depends on besides the expressions: versions, and the kernels' sources.

    numba's cache does not notice a change in a function that a cached one
    inlines (the simulation and adjoint kernels), so their source files are
    part of the key.
    """
    global _ENV_KEY
    if _ENV_KEY is None:
        import numba

        from . import __version__

        here = Path(__file__).resolve().parent
        sources = [(here / f).read_bytes() for f in ("simulate.py", "adjoint.py", "compiled.py", "jit.py")]
        _ENV_KEY = _digest(__version__, sp.__version__, numba.__version__, np.__version__, sys.version,
                           *(hashlib.sha256(b).hexdigest() for b in sources))
    return _ENV_KEY


_ENV_KEY: str | None = None
_HEADER = "# sqpbmpc generated module: do not edit (a changed file is rebuilt)"


def _read_verified(path: Path, key: str) -> str | None:
    """The body of a cache entry if its stored key is ``key`` and its checksum holds, else ``None``."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return None
    head, sep, body = text.partition("\n# end of header\n")
    lines = head.split("\n")
    if not sep or len(lines) != 3 or lines[0] != _HEADER:
        return None
    if lines[1] != f"# key: {key}" or lines[2] != f"# sha256: {hashlib.sha256(body.encode()).hexdigest()}":
        return None
    return body


def _write_atomic(path: Path, key: str, body: str) -> None:
    """Write a cache entry with its key and checksum, atomically (safe for concurrent writers)."""
    text = f"{_HEADER}\n# key: {key}\n# sha256: {hashlib.sha256(body.encode()).hexdigest()}\n# end of header\n{body}"
    atomic_write_text(path, text)


def _cache_folder() -> Path | None:
    folder = cache_dir() / "symbolic"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return folder if os.access(folder, os.W_OK) else None


def _check_numba_files(folder: Path, name: str, trust: bool) -> None:
    """Remove numba's cache files of module ``name`` unless they all read back (``trust``) as numba reads them.

    numba raises on a truncated or garbled index or data file instead of
    recompiling; such files (and all of a rebuilt module's) are removed, so
    that numba compiles the functions anew and writes them again.
    """
    files = sorted(folder.glob(f"{name}.*.nb[ic]")) if folder.is_dir() else []
    if trust:
        try:
            for f in files:
                with open(f, "rb") as fh:
                    if f.suffix == ".nbi":
                        pickle.load(fh)
                    pickle.loads(fh.read())
            return
        except Exception:  # any unreadable file: numba would fail on it
            pass
    for f in files:
        with contextlib.suppress(OSError):
            f.unlink()


def _load(key: str, kind: str, make_source) -> types.ModuleType:
    """The generated module of ``key``: from this process's memo, the disk cache, or ``make_source(cache)``.

    The module is the text ``make_source(cache=True)`` written to the cache
    folder and executed from there (its functions' code then lives in a real
    file, which numba's ``cache=True`` needs to keep their machine code next
    to it). An entry whose stored key or checksum does not match is rebuilt.
    Without a writable cache folder the module is made in memory, with numba's
    cache off.
    """
    key = _digest(key, _environment_key())
    mod = _MODULES.get(key)
    if mod is not None:
        return mod
    name = f"sqpbmpc_generated_{kind}_{key[:32]}"
    folder = _cache_folder()
    if folder is None:
        filename, body, status = f"<{name}>", make_source(cache=False), "memory"
    else:
        path = folder / f"{name}.py"
        filename = str(path)
        verified = _read_verified(path, key)
        status = "loaded"
        if verified is None:
            status = "rebuilt" if path.exists() else "built"
            verified = make_source(cache=True)
            try:
                _write_atomic(path, key, verified)
            except OSError:  # a full or read-only disk: this process only
                filename, status, verified = f"<{name}>", "memory", make_source(cache=False)
        body = verified
    mod = types.ModuleType(name)
    mod.__file__ = filename
    vars(mod)["__sqpbmpc_cache__"] = status  # how it was obtained (see cache_info)
    sys.modules[name] = mod  # numba's cache finds a function's module by its name
    # The body starts on the file's fifth line: keep the line numbers of tracebacks and of numba's cache.
    exec(compile("\n" * 4 + body, filename, "exec"), mod.__dict__)
    if folder is not None and status != "memory":  # after the module exists: numba's data files name it
        _check_numba_files(folder / "__pycache__", name, trust=status == "loaded")
    _MODULES[key] = mod
    _STATUS[status] += 1
    return mod


class _Plain:
    """A part's plain functions, generated on first use; ``compiled``: a path constraint's numba functions.

    A function looked up once is kept as an attribute of the instance, so that later calls find it
    without this class's ``__getattr__``.
    """

    def __init__(self, spec: _Spec, compiled: bool = False):
        self.spec = spec
        self.compiled = compiled
        self._mod = None

    def __getattr__(self, item):
        if item.startswith("_"):
            raise AttributeError(item)
        mod = self._mod
        if mod is None:
            spec = self.spec
            if self.compiled:
                mod = _load(_digest(spec.key, "compiled"), f"{spec.kind}_compiled",
                            lambda cache: _path_kernel_source(spec, cache))
            else:
                mod = _load(spec.key, spec.kind, lambda cache: _plain_source(spec))
            self._mod = mod
        fn = getattr(mod, item)
        setattr(self, item, fn)
        return fn


# --------------------------------------------------------------------------- the objects
class SymbolicBehavior(Behavior):
    r"""A :class:`~sqpbmpc.Behavior` defined by SymPy expressions (see :func:`behavior`).

    Its dynamics and both Jacobians are generated NumPy functions of the
    expressions and their exact derivatives; all derivatives count as supplied.
    """

    __slots__ = ("_spec", "_plain", "_state", "_params", "_exprs")

    def __init__(self, state, params, dynamics, name: str | None = None):
        try:
            exprs = list(dynamics)
        except TypeError as exc:
            raise ProblemDefinitionError("dynamics must be a sequence of expressions, one per state") from exc
        label = f"behavior {name!r}" if name else "behavior"
        spec = _Spec("behavior", state, params, exprs, label)
        if len(exprs) != spec.n:
            raise ProblemDefinitionError(f"{label}: {len(exprs)} dynamics expressions for {spec.n} states")
        self._spec = spec
        self._plain = _Plain(spec)
        self._state = _symbols(state, "state")
        self._params = _symbols(params, "params")
        self._exprs = tuple(sp.sympify(e) for e in exprs)
        super().__init__(self._f, spec.p, jac_x=self._fx, jac_params=self._fp, name=name or "symbolic behavior",
                         state_dim=spec.n)

    def _f(self, x, theta):
        return self._plain.value(x, theta)

    def _fx(self, x, theta):
        return self._plain.dx(x, theta)

    def _fp(self, x, theta):
        return self._plain.dp(x, theta)

    def dynamics(self, x, theta, t: float = 0.0) -> np.ndarray:
        """:math:`f(x, \\theta, t)` (``t`` matters only if :attr:`time_dependent`)."""
        return self._plain.value(x, theta, t)

    def jac_x(self, x, theta, t: float = 0.0) -> np.ndarray:
        """:math:`\\partial f/\\partial x`, exact."""
        return self._plain.dx(x, theta, t)

    def jac_params(self, x, theta, t: float = 0.0) -> np.ndarray:
        """:math:`\\partial f/\\partial \\theta`, exact."""
        return self._plain.dp(x, theta, t)

    def jac_t(self, x, theta, t: float = 0.0) -> np.ndarray:
        """:math:`\\partial f/\\partial t`, exact (zero for a behavior without time)."""
        return self._plain.dt(x, theta, t)

    @property
    def time_dependent(self) -> bool:
        """Whether the dynamics hold the time :data:`t` (then the kernels pass each stage's time)."""
        return self._spec.timed

    @property
    def n_state(self) -> int:
        """The state dimension :math:`n`."""
        return self._spec.n

    @property
    def state(self) -> tuple:
        """The state symbols, in order."""
        return self._state

    @property
    def params(self) -> tuple:
        """The parameter symbols, in order."""
        return self._params

    @property
    def expressions(self) -> tuple:
        """The dynamics as given."""
        return self._exprs

    def __repr__(self) -> str:
        return f"SymbolicBehavior(name={self.name!r}, n_state={self._spec.n}, n_params={self._spec.p})"


class SymbolicRunningCost(RunningCost):
    r"""A :class:`~sqpbmpc.RunningCost` :math:`L(x, \theta, O)` from a SymPy expression (see :func:`running_cost`)."""

    __slots__ = ("_spec", "_plain", "_expr", "_state", "_params")

    def __init__(self, state, params, expr):
        spec = _Spec("running", state, params, [expr], "running cost")
        self._spec = spec
        self._plain = _Plain(spec)
        self._expr = sp.sympify(expr)
        self._state = _symbols(state, "state")
        self._params = _symbols(params, "params")
        super().__init__(self._L, self._Lx, self._Lp)

    def _L(self, x, theta, env=None, t=0.0):
        return self._plain.value(x, theta, env, t)

    def _Lx(self, x, theta, env=None, t=0.0):
        return self._plain.dx(x, theta, env, t)

    def _Lp(self, x, theta, env=None, t=0.0):
        return self._plain.dp(x, theta, env, t)

    def grad_x(self, x, theta, env=None, t: float = 0.0) -> np.ndarray:
        """:math:`\\partial L/\\partial x`, exact (``fun(x, theta, env, t)`` is the cost itself)."""
        return self._plain.dx(x, theta, env, t)

    def grad_params(self, x, theta, env=None, t: float = 0.0) -> np.ndarray:
        """:math:`\\partial L/\\partial \\theta`, exact."""
        return self._plain.dp(x, theta, env, t)

    def grad_t(self, x, theta, env=None, t: float = 0.0) -> float:
        """:math:`\\partial L/\\partial t`, exact (zero for a cost without time)."""
        return self._plain.dt(x, theta, env, t)

    @property
    def time_dependent(self) -> bool:
        """Whether the cost holds the time :data:`t`."""
        return self._spec.timed

    @property
    def expression(self) -> sp.Expr:
        """The cost as given."""
        return self._expr

    @property
    def state(self) -> tuple:
        """The state symbols, in order."""
        return self._state

    @property
    def params(self) -> tuple:
        """The parameter symbols, in order."""
        return self._params

    @property
    def env_width(self) -> int:
        """The width ``d`` of the environment rows it sums over (0: it does not read the environment)."""
        return self._spec.width

    def __repr__(self) -> str:
        return f"SymbolicRunningCost({self._expr})"


class SymbolicTerminalCost(TerminalCost):
    r"""A :class:`~sqpbmpc.TerminalCost` :math:`\Psi(x, O)` from a SymPy expression (see :func:`terminal_cost`)."""

    __slots__ = ("_spec", "_plain", "_expr", "_state")

    def __init__(self, state, expr):
        spec = _Spec("terminal", state, (), [expr], "terminal cost")
        self._spec = spec
        self._plain = _Plain(spec)
        self._expr = sp.sympify(expr)
        self._state = _symbols(state, "state")
        super().__init__(self._psi, self._psix)

    def _psi(self, x, env=None, t=0.0):
        return self._plain.value(x, env, t)

    def _psix(self, x, env=None, t=0.0):
        return self._plain.dx(x, env, t)

    def grad_x(self, x, env=None, t: float = 0.0) -> np.ndarray:
        """:math:`\\partial \\Psi/\\partial x`, exact (at the end of the horizon ``t`` when it holds the time)."""
        return self._plain.dx(x, env, t)

    def values(self, X, env=None, t: float = 0.0) -> np.ndarray:
        """:math:`\\Psi` at every row of ``X``, in one call: row ``b`` exactly as ``fun(X[b], env, t)``."""
        return self._plain.value_rows(X, env, t)

    @property
    def time_dependent(self) -> bool:
        """Whether the cost holds the time :data:`t` (then it is evaluated at :math:`t_0 + \\Delta`)."""
        return self._spec.timed

    @property
    def expression(self) -> sp.Expr:
        """The cost as given."""
        return self._expr

    @property
    def state(self) -> tuple:
        """The state symbols, in order."""
        return self._state

    @property
    def env_width(self) -> int:
        """The width ``d`` of the environment rows it sums over (0: it does not read the environment)."""
        return self._spec.width

    def __repr__(self) -> str:
        return f"SymbolicTerminalCost({self._expr})"


class SymbolicSwitchCost(SwitchCost):
    r"""A :class:`~sqpbmpc.SwitchCost` :math:`\Phi(\theta_i, \theta_{i-1})` from a SymPy expression.

    See :func:`switch_cost`.
    """

    __slots__ = ("_spec", "_plain", "_expr")

    def __init__(self, params, prev_params, expr):
        params = _symbols(params, "switch cost: params")
        prev_params = _symbols(prev_params, "switch cost: prev_params")
        if len(params) != len(prev_params):
            raise ProblemDefinitionError(
                f"switch cost: {len(params)} parameter symbols but {len(prev_params)} previous ones"
            )
        spec = _Spec("switch", (), params, [expr], "switch cost", prev_params=prev_params)
        self._spec = spec
        self._plain = _Plain(spec)
        self._expr = sp.sympify(expr)
        super().__init__(self._phi, self._phi_grad)

    def _phi(self, theta, theta_prev):
        return self._plain.value(theta, theta_prev)

    def _phi_grad(self, theta, theta_prev):
        return self._plain.dp(theta, theta_prev), self._plain.dq(theta, theta_prev)

    def __repr__(self) -> str:
        return f"SymbolicSwitchCost({self._expr})"


class SymbolicTerminalConstraint(TerminalConstraint):
    r"""A :class:`~sqpbmpc.TerminalConstraint` :math:`g(x(t_0 + \Delta)) \le 0` from SymPy expressions.

    See :func:`terminal_constraint`. ``fun`` and ``grad`` are the generated
    NumPy functions of the expressions and of their exact Jacobian.
    """

    _spec: _Spec
    _plain: _Plain
    _state: tuple
    _exprs: tuple

    def __init__(self, state, exprs, name: str = "terminal"):
        what = f"terminal constraint {name!r}"
        if isinstance(exprs, (sp.Basic, int, float)):
            exprs = [exprs]
        try:
            exprs = list(exprs)
        except TypeError as exc:
            raise ProblemDefinitionError(f"{what}: give an expression or a sequence of them") from exc
        if not exprs:
            raise ProblemDefinitionError(f"{what}: no expression")
        spec = _Spec("terminal_constraint", state, (), exprs, what)
        plain = _Plain(spec)
        super().__init__(plain.value, plain.dx, name)
        for k, v in (("_spec", spec), ("_plain", plain), ("_state", _symbols(state, "state")),
                     ("_exprs", tuple(sp.sympify(e) for e in exprs))):
            object.__setattr__(self, k, v)

    def values(self, x, env=None) -> np.ndarray:
        """The constraint values :math:`g(x)`, shape ``(m,)``."""
        return self._plain.value(x, env)

    def jacobian(self, x, env=None) -> np.ndarray:
        r"""The exact Jacobian :math:`\partial g/\partial x`, shape ``(m, n)``."""
        return self._plain.dx(x, env)

    @property
    def state(self) -> tuple:
        """The state symbols, in order."""
        return self._state

    @property
    def expressions(self) -> tuple:
        """The components :math:`g_j` as given."""
        return self._exprs

    def __repr__(self) -> str:
        return f"SymbolicTerminalConstraint({self.name!r}, {list(self._exprs)})"


class SymbolicPathConstraint(PathConstraint):
    r"""A vectorized :class:`~sqpbmpc.PathConstraint` from one SymPy expression per environment row.

    See :func:`path_constraint`. At a grid node with state :math:`x` and its
    interval's parameters :math:`\theta` the values are
    :math:`c(x, \theta, R_r)` for every row :math:`R_r` of the rows
    prepared from the environment (one value if the expression reads no
    row; the value ``empty`` if there are no rows), computed for all nodes of
    a plan at once by generated functions, as are the exact Jacobians: loops
    compiled by numba (``compiled``, the default where numba is installed) or
    NumPy expressions broadcast over nodes and rows (the same expressions).
    The rows are prepared once per environment (the last one is kept).
    """

    _spec: _Spec
    _plain: _Plain
    _state: tuple
    _params: tuple
    _row: tuple
    _expr: sp.Expr
    _prepare: Callable | None
    _max_rows: Callable | None
    _empty: float | None
    _last: list

    def __init__(self, state, params, expr, row=(), rows=None, max_rows=None, empty: float | None = None,
                 rho: float = 50.0, name: str = "path", compiled: bool | None = None):
        from .jit import use_compiled

        what = f"path constraint {name!r}"
        row = _symbols(row, f"{what}: row")
        spec = _Spec("path", state, params, [expr], what, row=row)
        if row and empty is None:
            raise ProblemDefinitionError(f"{what}: give the value `empty` of a node when there are no rows")
        if not row and rows is not None:
            raise ProblemDefinitionError(f"{what}: rows are prepared for row symbols; the expression has none")
        check_callable(rows, f"{what}: rows", ProblemDefinitionError, optional=True)
        check_callable(max_rows, f"{what}: max_rows", ProblemDefinitionError, optional=True)
        plain = _Plain(spec, compiled=use_compiled(compiled))
        attrs = dict(_spec=spec, _plain=plain, _state=_symbols(state, "state"), _params=_symbols(params, "params"),
                     _row=row, _expr=sp.sympify(expr), _prepare=rows, _max_rows=max_rows,
                     _empty=None if empty is None else finite_float(empty, f"{what}: empty", ProblemDefinitionError),
                     _last=[])
        for k, v in attrs.items():
            object.__setattr__(self, k, v)
        super().__init__(self._c, self._cx, self._cp, rho=rho, name=name, vectorized=True)

    def rows(self, env) -> np.ndarray:
        """The rows the expression is evaluated at: ``rows(env)``, or ``env`` itself, as ``(S, d)`` floats.

        ``(1, 0)`` for an expression that reads no row. Prepared once per
        environment (by value: an array changed in place is prepared anew).

        Raises
        ------
        InvalidArgumentError
            If the rows are not an ``(S, d)`` array of numbers.
        """
        d = self._spec.width
        if not d:
            return np.zeros((1, 0))
        key = None if env is None else (type(env), np.shape(env), np.asarray(env, dtype=float).tobytes())
        last = self._last
        if last and last[0] == key:
            return last[1]
        R = np.ascontiguousarray(_rows(env if self._prepare is None else self._prepare(env), d))
        last[:] = [key, R]
        return R

    def max_rows(self, env_rows: int) -> int:
        """The most rows :meth:`rows` gives for an environment of at most ``env_rows`` rows.

        ``env_rows`` itself without a ``rows`` function, 1 for an expression
        that reads no row.

        Raises
        ------
        InvalidArgumentError
            For prepared rows without a ``max_rows`` function.
        """
        if not self._spec.width:
            return 1
        if self._prepare is None:
            return int(env_rows)
        if self._max_rows is None:
            raise InvalidArgumentError(f"path constraint {self.name!r}: its rows are prepared from the "
                                       "environment; give max_rows to bound how many")
        return int(self._max_rows(int(env_rows)))

    def _nodes(self, fn, X, Th, env, width: int | None = None):
        """``fn(X, Th, rows)`` at every node and row; without rows one row: ``empty``, or zeros of ``width``."""
        R = self.rows(env)
        if R.shape[0]:
            return fn(np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(Th, dtype=float), R)
        return np.full((X.shape[0], 1), self._empty) if width is None else np.zeros((X.shape[0], 1, width))

    def _c(self, X, Th, env):
        return self._nodes(self._plain.value, X, Th, env)

    def _cx(self, X, Th, env):
        return self._nodes(self._plain.dx, X, Th, env, X.shape[1])

    def _cp(self, X, Th, env):
        return self._nodes(self._plain.dp, X, Th, env, Th.shape[1])

    @property
    def state(self) -> tuple:
        """The state symbols, in order."""
        return self._state

    @property
    def params(self) -> tuple:
        """The parameter symbols, in order."""
        return self._params

    @property
    def row(self) -> tuple:
        """The row symbols (empty: the expression reads no environment)."""
        return self._row

    @property
    def compiled(self) -> bool:
        """Whether the values and Jacobians are numba-compiled loops (else NumPy expressions)."""
        return self._plain.compiled

    @property
    def expression(self) -> sp.Expr:
        """The constraint :math:`c` as given."""
        return self._expr

    @property
    def empty(self) -> float | None:
        """The value at a node when there are no rows."""
        return self._empty

    def __repr__(self) -> str:
        return f"SymbolicPathConstraint({self.name!r}, {self._expr}, rho={self.rho:g})"


def behavior(state, params, dynamics, name: str | None = None) -> SymbolicBehavior:
    r"""A behavior :math:`\dot x = f(x, \theta)` from SymPy expressions.

    Parameters
    ----------
    state : sequence of SymPy symbols
        The state :math:`x`, in the order of the state vector.
    params : sequence of SymPy symbols
        The behavior's parameters :math:`\theta`, in order (may be empty).
    dynamics : sequence of SymPy expressions
        :math:`f_1, \dots, f_n`, one per state, in the state and parameter symbols.
    name : str, optional
        A label for reports.

    Returns
    -------
    SymbolicBehavior
        A :class:`~sqpbmpc.Behavior` with exact Jacobians.

    Raises
    ------
    ProblemDefinitionError
        If an expression holds another free symbol, an unsupported function
        (see the module docs) or environment data, or the counts disagree.
    """
    return SymbolicBehavior(state, params, dynamics, name=name)


def running_cost(state, params, expr) -> SymbolicRunningCost:
    r"""A running cost :math:`L(x, \theta, O)` from a SymPy expression.

    Parameters
    ----------
    state : sequence of SymPy symbols
        The state, as for :func:`behavior`.
    params : sequence of SymPy symbols
        The parameters of the behavior it goes with (their number must match).
    expr : SymPy expression
        :math:`L`, which may hold :func:`env_sum` terms over the environment's rows.

    Returns
    -------
    SymbolicRunningCost
        A :class:`~sqpbmpc.RunningCost` with exact gradients.
    """
    return SymbolicRunningCost(state, params, expr)


def terminal_cost(state, expr) -> SymbolicTerminalCost:
    r"""A terminal cost :math:`\Psi(x, O)` from a SymPy expression (which may hold :func:`env_sum` terms)."""
    return SymbolicTerminalCost(state, expr)


def switch_cost(params, prev_params, expr) -> SymbolicSwitchCost:
    r"""A switch cost :math:`\Phi(\theta_i, \theta_{i-1})` from a SymPy expression.

    ``params`` name :math:`\theta_i` and ``prev_params`` :math:`\theta_{i-1}`
    (the same number of them); e.g. ``switch_cost([v, w], [v0, w0], (v - v0)**2)``.
    """
    return SymbolicSwitchCost(params, prev_params, expr)


def terminal_constraint(state, exprs, name: str = "terminal") -> SymbolicTerminalConstraint:
    r"""A terminal constraint :math:`g(x(t_0 + \Delta)) \le 0` (componentwise) from SymPy expressions.

    Parameters
    ----------
    state : sequence of SymPy symbols
        The state, as for :func:`behavior`.
    exprs : SymPy expression or sequence of them
        The components :math:`g_1, \dots, g_m` in the state symbols (no
        time, no environment).
    name : str
        Label.

    Returns
    -------
    SymbolicTerminalConstraint
        A :class:`~sqpbmpc.TerminalConstraint` with its exact Jacobian.

    Raises
    ------
    ProblemDefinitionError
        If an expression holds another symbol (the time included), an
        unsupported function or an ``env_sum``, or there is none.

    Examples
    --------
    >>> import sympy as sp
    >>> x, y, h = sp.symbols("x y h")
    >>> g = terminal_constraint([x, y, h], [(x - 1) ** 2 + y**2 - 0.25], name="end near (1, 0)")
    >>> g.values([1.0, 0.5, 0.0]), g.jacobian([2.0, 0.5, 0.0])
    (array([0.]), array([[2., 1., 0.]]))
    """
    return SymbolicTerminalConstraint(state, exprs, name)


def path_constraint(state, params, expr, row=(), rows=None, max_rows=None, empty: float | None = None,
                    rho: float = 50.0, name: str = "path", compiled: bool | None = None) -> SymbolicPathConstraint:
    r"""A path constraint :math:`c(x(t_k), \theta_{i(k)}, R_r) \le 0` at every node and row, from SymPy.

    The values at a grid node are :math:`c` at the node's state and its
    interval's parameters for every row :math:`R_r` of an ``(S, d)`` array
    of rows prepared from the environment :math:`O` (``rows(O)``; :math:`O`
    itself by default); all are aggregated by the KS function
    (:mod:`sqpbmpc.constraints`). Written once, the expression gives the
    functions of the SQP over all nodes at once (compiled loops, or NumPy
    expressions) and, translated node by node, the CasADi constraint of the
    IPOPT baseline
    (:mod:`sqpbmpc.experiments.casadi_baseline`).

    Parameters
    ----------
    state, params : sequences of SymPy symbols
        The state and the parameters of an interval's behavior.
    expr : SymPy expression
        :math:`c(x, \theta, o)`, in the state, parameter and row symbols.
    row : sequence of d SymPy symbols, optional
        Names for the columns of one row; none: one value per node.
    rows : callable, optional
        ``rows(env) -> (S, d) array``, the rows prepared from the
        environment (the same function feeds both solvers).
    max_rows : callable, optional
        ``max_rows(m) -> int``, the most rows ``rows`` gives for an
        environment of at most ``m`` rows (needed by fixed-size
        transcriptions such as the CasADi baseline).
    empty : float
        The value at a node when there are no rows (required with ``row``).
    rho : float
        The KS sharpness :math:`\rho`.
    name : str
        Label.
    compiled : bool or None
        Evaluate by loops over the nodes and rows compiled with numba
        (cached on disk with the generated modules) instead of NumPy
        expressions over ``(K, S)`` arrays: the same expressions in the same
        order of operations (equal to rounding, bitwise without powers above
        2 or elementary functions), 8-9x faster on a navigation plan's 60
        nodes and 18 segments. ``None``: if numba is installed.

    Returns
    -------
    SymbolicPathConstraint
        A vectorized :class:`~sqpbmpc.PathConstraint` with exact Jacobians.

    Raises
    ------
    ProblemDefinitionError
        If the expression holds another symbol (the time included) or an
        unsupported function, ``empty`` is missing or not finite, ``rows``
        or ``max_rows`` is not callable, or ``compiled`` is ``True`` without
        numba installed.

    Examples
    --------
    Stay at least 0.5 from every point of the environment:

    >>> import numpy as np, sympy as sp
    >>> x, y, h, v, w, ox, oy = sp.symbols("x y h v w o_x o_y")
    >>> c = path_constraint([x, y, h], [v, w], 0.25 - (x - ox) ** 2 - (y - oy) ** 2, row=(ox, oy),
    ...                     empty=-1.0, rho=100.0, name="keep away")
    >>> c.values(np.zeros(3), np.ones(2), np.array([[1.0, 0.0], [0.0, 0.5]]))
    array([-0.75,  0.  ])
    """
    return SymbolicPathConstraint(state, params, expr, row, rows, max_rows, empty, rho, name, compiled)


# --------------------------------------------------------------------------- compiled model
def _kernel_source(pairs, cases, cache: bool) -> str:
    """The module text of a compiled model.

    One rhs/jac pair per distinct (behavior, cost), the dispatchers ``rhs`` and
    ``jac`` on the interval index, and the model's entry points ``forward`` and
    ``adjoint``: the kernels of :mod:`sqpbmpc.simulate` and
    :mod:`sqpbmpc.adjoint` with ``rhs``/``jac`` inlined, as
    :meth:`CompiledModel._entry_points <sqpbmpc.CompiledModel>` makes them,
    but in this file, so that numba's cache keeps them too.
    """
    timed = any(b.timed or r.timed for b, r in pairs)
    lines = ["# sqpbmpc symbolic compiled model", "import numba", "import numpy",
             "from sqpbmpc.compiled import _kernels", "",
             f"_jit = numba.njit(cache={cache}, nogil=True, error_model='numpy')",
             f"_inline = numba.njit(cache={cache}, nogil=True, error_model='numpy', inline='always')",
             f"_CASE = {tuple(cases)!r}",
             "_fwd, _adj, _batch = _kernels()", ""]
    for c, (b, r) in enumerate(pairs):
        db, dr = b.derivatives(), r.derivatives()
        lines += ["@_inline", f"def _rhs_{c}(t, x, th, env, f):"]
        lines += _body(_entries("f", db["value"], True), dr["value"][0], scalar=True)
        lines += ["", "@_inline", f"def _jac_{c}(t, x, th, env, fx, fp, lx, lp, ft):"]
        outs = (_entries("fx", db["dx"], False) + _entries("fp", db["dp"], False)
                + _entries("lx", dr["dx"], True) + _entries("lp", dr["dp"], True) + _entries("ft", db["dt"], True))
        lines += _body(outs, dr["dt"][0], scalar=True) + [""]
    for fname, args in (("rhs", "t, x, th, env, f"), ("jac", "t, x, th, env, fx, fp, lx, lp, ft")):
        lines += ["@_inline", f"def {fname}(i, {args}):"]
        if len(pairs) == 1:
            lines.append(f"    return _{fname}_0({args})")
        else:
            lines.append("    c = _CASE[i]")
            for c in range(len(pairs) - 1):
                lines += [f"    if c == {c}:", f"        return _{fname}_{c}({args})"]
            lines.append(f"    return _{fname}_{len(pairs) - 1}({args})")
        lines.append("")
    lines += ["@_jit", "def forward(x0, dur, K, th, off, env, t_start):",
              "    return _fwd(x0, dur, K, th, off, env, rhs, t_start)", "",
              "@_jit", "def adjoint(stages, kf, kl, dur, K, th, off, env, lam_end, cost_weight, node_src, t_start):",
              "    return _adj(stages, kf, kl, dur, K, th, off, env, jac, lam_end, cost_weight, node_src, t_start, "
              f"{timed})", "",
              "@_jit", "def forward_batch(x0, durs, K, ths, off, env, t_starts):",
              "    return _batch(x0, durs, K, ths, off, env, rhs, t_starts, _fwd)", ""]
    return "\n".join(lines)


class _SymbolicModel(CompiledModel):
    """A generated :class:`~sqpbmpc.CompiledModel` whose entry points come from its module (cached by numba)."""

    __slots__ = ("_module",)

    def __init__(self, module, empty_env, name):
        super().__init__(module.rhs, module.jac, empty_env=empty_env, name=name, in_place=True, time=True)
        self._module = module

    def _entry_points(self):
        return self._module.forward, self._module.adjoint, self._module.forward_batch


_COMPILED: dict[tuple[str, str], CompiledModel] = {}


def compiled_model(behaviors: Sequence[SymbolicBehavior], running_costs, name: str | None = None) -> CompiledModel:
    r"""The compiled in-place model (:mod:`sqpbmpc.compiled`) of a string of symbolic behaviors and costs.

    The generated ``rhs(i, t, x, theta_i, env, f) -> L_i`` and
    ``jac(i, t, x, theta_i, env, fx, fp, lx, lp, ft) -> dL_i/dt`` (the timed
    in-place form of :mod:`sqpbmpc.compiled`) dispatch on the interval index
    ``i`` to the functions of interval ``i``'s behavior and running cost (one
    pair of functions per distinct pair, CSE'd together). The model's
    simulation and adjoint entry points are generated with them, and all are
    cached on disk (see the module docs); the adjoint differentiates through
    the stages' times only if some part holds :data:`t`.

    Parameters
    ----------
    behaviors : sequence of SymbolicBehavior
        One per interval, as given to :class:`~sqpbmpc.SwitchedProblem`.
    running_costs : SymbolicRunningCost, or a sequence of one per interval
        The running cost of every interval.
    name : str, optional
        The model's label (default: the behaviors' names).

    Returns
    -------
    CompiledModel
        In place, with ``empty_env`` an ``(0, d)`` array for costs that sum
        over environment rows of width ``d`` (``(0, 2)`` when none does). One
        model per distinct string is built per process.

    Raises
    ------
    ProblemDefinitionError
        If a part is not symbolic, the state dimensions differ, a cost has
        another number of parameters than its interval's behavior, or the costs
        sum over rows of different widths.

    Examples
    --------
    >>> import sympy as sp
    >>> x, v = sp.symbols("x v")
    >>> go = behavior([x], [v], [v], name="go")
    >>> model = compiled_model([go, go], running_cost([x], [v], x ** 2 + v ** 2))
    >>> model.rhs_values(1, [2.0], [3.0], model.empty_env)
    (array([3.]), 13.0)
    >>> model.time
    True
    """
    behaviors = tuple(behaviors)
    if isinstance(running_costs, RunningCost):
        running_costs = (running_costs,) * len(behaviors)
    running_costs = tuple(running_costs)
    if not behaviors or len(running_costs) != len(behaviors):
        raise ProblemDefinitionError(
            f"compiled_model needs one running cost per behavior, got {len(running_costs)} for {len(behaviors)}"
        )
    for i, (b, c) in enumerate(zip(behaviors, running_costs)):
        if not isinstance(b, SymbolicBehavior):
            raise ProblemDefinitionError(f"behaviors[{i}] is a {type(b).__name__}, not a SymbolicBehavior")
        if not isinstance(c, SymbolicRunningCost):
            raise ProblemDefinitionError(f"running_costs[{i}] is a {type(c).__name__}, not a SymbolicRunningCost")
        if b._spec.n != behaviors[0]._spec.n or c._spec.n != b._spec.n:
            raise ProblemDefinitionError(
                f"interval {i}: state dimensions differ (behavior {b._spec.n}, cost {c._spec.n}, "
                f"interval 0 {behaviors[0]._spec.n})"
            )
        if c._spec.p != b._spec.p:
            raise ProblemDefinitionError(
                f"interval {i}: the running cost has {c._spec.p} parameters, the behavior {b.name!r} {b._spec.p}"
            )
    widths = {c._spec.width for c in running_costs} - {0}
    if len(widths) > 1:
        raise ProblemDefinitionError(f"the running costs sum over environment rows of widths {sorted(widths)}")
    width = widths.pop() if widths else 0
    pairs: list[tuple[_Spec, _Spec]] = []
    cases: list[int] = []
    index: dict[tuple[str, str], int] = {}
    for b, c in zip(behaviors, running_costs):
        k = (b._spec.key, c._spec.key)
        if k not in index:
            index[k] = len(pairs)
            pairs.append((b._spec, c._spec))
        cases.append(index[k])
    key = _digest("model", *(k for pair in index for k in pair), *cases, width)
    label = name or " / ".join(dict.fromkeys(b.name for b in behaviors))
    model = _COMPILED.get((key, label))
    if model is None:  # the generated module (and its machine code) is shared by every label
        mod = _load(key, "model", lambda cache: _kernel_source(pairs, cases, cache))
        model = _SymbolicModel(mod, np.zeros((0, width or 2)), label)
        _COMPILED[key, label] = model
    return model


def model_for(behaviors, running_costs, name: str | None = None) -> CompiledModel | None:
    """:func:`compiled_model` of a problem's parts if they are all symbolic and numba is installed, else ``None``.

    ``running_costs`` is one cost or one per interval, as
    :class:`~sqpbmpc.SwitchedProblem` takes them.
    """
    from .jit import numba_available

    behaviors = tuple(behaviors)
    costs = (running_costs,) * len(behaviors) if isinstance(running_costs, RunningCost) else tuple(running_costs)
    if not numba_available() or not all(isinstance(b, SymbolicBehavior) for b in behaviors):
        return None
    if not all(isinstance(c, SymbolicRunningCost) for c in costs):
        return None
    return compiled_model(behaviors, costs, name=name)


SymbolicBehavior.model_builder = staticmethod(model_for)
