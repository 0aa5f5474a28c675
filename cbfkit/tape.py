"""A generated scalar function run as a register tape by one compiled interpreter (numba).

:func:`cbfkit.codegen.compile_scalar` writes a filter's rows as straight-line Python on floats.
On the QP path of a multi-input filter that arithmetic (about a hundred float operations for a
robot among four obstacles) and the copy of its tuple into the rows' buffer are a large part of
a step. Compiling each filter's function with numba would cost a compilation per filter; instead
the generated source is translated, statement by statement, into a *tape* of register
operations, and one interpreter, compiled once for every filter and cached on disk, runs it and
writes the outputs straight into the buffer.

The tape follows the generated source's own order of operations (the Python expression tree),
so its results are those of the Python function: the same IEEE operations on the same operands
(``math`` functions are the same C library's). A source it does not know (a construct outside
the arithmetic, ``math`` calls, ``abs``/``min``/``max`` and conditional expressions that
:mod:`cbfkit.codegen` prints) is refused with :class:`TapeError`, and the caller keeps the
Python function.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["Tape", "TapeError", "run", "translate"]


class TapeError(ValueError):
    """The generated source uses a construct the tape does not run."""


# opcodes: dst = f(a, b)
_ADD, _SUB, _MUL, _DIV, _POW, _NEG, _F1, _F2, _LT, _LE, _SEL, _MIN, _MAX, _MOD = range(14)
_BINOPS = {ast.Add: _ADD, ast.Sub: _SUB, ast.Mult: _MUL, ast.Div: _DIV, ast.Pow: _POW}
_BINOPS[ast.Mod] = _MOD
#: one-argument functions, by id (the interpreter's table below is in the same order)
_F1_NAMES = (
    "sin cos tan asin acos atan sinh cosh tanh asinh acosh atanh exp log sqrt fabs "
    "log10 log2 expm1 log1p erf erfc floor ceil gamma lgamma"
).split()
_F1_ID = {name: i for i, name in enumerate(_F1_NAMES)}
_F2_NAMES = ("atan2", "hypot", "copysign", "pow")
_F2_ID = {name: i for i, name in enumerate(_F2_NAMES)}


@dataclass(frozen=True)
class Tape:
    """A translated function: its operations and registers.

    Attributes:
        ops: Operations, shape (n_ops, 4) int64: ``(opcode, dst, a, b)``.
        init: Initial register values (constants filled, the rest 0), shape (n_regs,).
        arg_regs: Register of each entry of each argument group, per group.
        out_regs: Register of each output, in the function's order.
    """

    ops: np.ndarray
    init: np.ndarray
    arg_regs: tuple[tuple[int, ...], ...]
    out_regs: tuple[int, ...]


class _Translator:
    def __init__(self) -> None:
        self.regs: dict[str, int] = {}
        self.consts: dict[float, int] = {}
        self.values: list[float] = []
        self.ops: list[tuple[int, int, int, int]] = []

    def new(self, value: float = 0.0) -> int:
        self.values.append(value)
        return len(self.values) - 1

    def const(self, value: float) -> int:
        key = float(value)
        if key not in self.consts or math.copysign(1.0, key) != math.copysign(
            1.0, self.values[self.consts[key]]
        ):
            self.consts[key] = self.new(key)
        return self.consts[key]

    def emit(self, op: int, a: int, b: int = 0) -> int:
        dst = self.new()
        self.ops.append((op, dst, a, b))
        return dst

    def expr(self, node: ast.expr) -> int:
        if isinstance(node, ast.Constant) and type(node.value) in (int, float):
            return self.const(float(node.value))  # type: ignore[arg-type]
        if isinstance(node, ast.Name):
            if node.id == "_INF":
                return self.const(math.inf)
            if node.id not in self.regs:
                raise TapeError(f"unknown name {node.id!r}")
            return self.regs[node.id]
        if isinstance(node, ast.Attribute) and _is_math(node.value):
            if node.attr in ("pi", "e", "inf", "tau"):
                return self.const(getattr(math, node.attr))
            raise TapeError(f"math.{node.attr}")
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            a = self.expr(node.left)
            b = self.expr(node.right)
            return self.emit(_BINOPS[type(node.op)], a, b)
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            return self.emit(_NEG, self.expr(node.operand))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.UAdd):
            return self.expr(node.operand)
        if isinstance(node, ast.Call) and not node.keywords:
            return self.call(node)
        if isinstance(node, ast.IfExp):
            cond = self.compare(node.test)
            a = self.expr(node.body)
            b = self.expr(node.orelse)
            # SEL: dst = a if regs[cond] != 0 else b; cond rides in the next row (a carrier)
            dst = self.emit(_SEL, a, b)
            self.ops.append((-1, dst, cond, 0))  # operand carrier, skipped by the interpreter
            return dst
        raise TapeError(f"construct {ast.dump(node)[:80]}")

    def compare(self, node: ast.expr) -> int:
        if not (isinstance(node, ast.Compare) and len(node.ops) == 1):
            raise TapeError("condition")
        a = self.expr(node.left)
        b = self.expr(node.comparators[0])
        op = node.ops[0]
        if isinstance(op, ast.Lt):
            return self.emit(_LT, a, b)
        if isinstance(op, ast.LtE):
            return self.emit(_LE, a, b)
        if isinstance(op, ast.Gt):
            return self.emit(_LT, b, a)
        if isinstance(op, ast.GtE):
            return self.emit(_LE, b, a)
        raise TapeError("comparison")

    def call(self, node: ast.Call) -> int:
        f = node.func
        args = [self.expr(a) for a in node.args]
        if isinstance(f, ast.Attribute) and _is_math(f.value):
            if f.attr in _F1_ID and len(args) == 1:
                return self.emit(_F1, args[0], _F1_ID[f.attr])
            if f.attr in _F2_ID and len(args) == 2:
                # F2 carries the function id in a following operand carrier
                dst = self.emit(_F2, args[0], args[1])
                self.ops.append((-1, dst, _F2_ID[f.attr], 0))
                return dst
            raise TapeError(f"math.{f.attr}")
        if isinstance(f, ast.Name) and f.id == "abs" and len(args) == 1:
            return self.emit(_F1, args[0], _F1_ID["fabs"])
        if isinstance(f, ast.Name) and f.id in ("min", "max") and len(args) >= 2:
            op = _MIN if f.id == "min" else _MAX
            out = args[0]
            for a in args[1:]:
                out = self.emit(op, out, a)
            return out
        raise TapeError("call")


def _is_math(node: ast.expr) -> bool:
    return isinstance(node, ast.Name) and node.id == "math"


def translate(source: str, n_args: Sequence[int] | None = None) -> Tape:
    """The tape of a function generated by :func:`cbfkit.codegen.compile_scalar`.

    Args:
        source: Its source (``fn.__cbfkit_source__``): one ``def`` whose parameters are the
            argument groups, unpacked by tuple assignments, then single assignments, then one
            ``return`` of a tuple.
        n_args: The length of each argument group, in order (checked when given).

    Raises:
        TapeError: a construct the tape does not run.
    """
    try:
        fn = ast.parse(source).body[0]
    except SyntaxError as exc:
        raise TapeError(str(exc)) from exc
    if not isinstance(fn, ast.FunctionDef):
        raise TapeError("not a function")
    params = [a.arg for a in fn.args.args]
    if n_args is not None and len(params) != len(n_args):
        raise TapeError("argument groups")
    t = _Translator()
    arg_regs: list[list[int]] = [[] for _ in params]
    for stmt in fn.body:
        if isinstance(stmt, ast.Assign) and len(stmt.targets) == 1:
            target, value = stmt.targets[0], stmt.value
            if isinstance(value, ast.Name) and value.id in params and isinstance(target, ast.Tuple):
                g = params.index(value.id)
                for elt in target.elts:
                    if not isinstance(elt, ast.Name):
                        raise TapeError("unpacking")
                    t.regs[elt.id] = r = t.new()
                    arg_regs[g].append(r)
                continue
            if isinstance(target, ast.Name):
                t.regs[target.id] = t.expr(value)
                continue
        if isinstance(stmt, ast.Return) and isinstance(stmt.value, ast.Tuple):
            outs = tuple(t.expr(e) for e in stmt.value.elts)
            if n_args is not None and [len(r) for r in arg_regs] != list(n_args):
                raise TapeError("argument group sizes")
            ops = np.array(t.ops, dtype=np.int64).reshape(-1, 4)
            return Tape(ops, np.array(t.values), tuple(tuple(r) for r in arg_regs), outs)
        raise TapeError(f"statement {ast.dump(stmt)[:80]}")
    raise TapeError("no return")


@numba.njit(cache=True, nogil=True)
def _f1(fid: int, x: float) -> float:
    if fid == 0:
        return math.sin(x)
    if fid == 1:
        return math.cos(x)
    if fid == 2:
        return math.tan(x)
    if fid == 3:
        return math.asin(x) if -1.0 <= x <= 1.0 else math.nan
    if fid == 4:
        return math.acos(x) if -1.0 <= x <= 1.0 else math.nan
    if fid == 5:
        return math.atan(x)
    if fid == 6:
        return math.sinh(x)
    if fid == 7:
        return math.cosh(x)
    if fid == 8:
        return math.tanh(x)
    if fid == 9:
        return math.asinh(x)
    if fid == 10:
        return math.acosh(x) if x >= 1.0 else math.nan
    if fid == 11:
        return math.atanh(x) if -1.0 < x < 1.0 else math.nan
    if fid == 12:
        return math.exp(x)
    if fid == 13:
        return math.log(x) if x > 0.0 else math.nan
    if fid == 14:
        return math.sqrt(x) if x >= 0.0 else math.nan
    if fid == 15:
        return abs(x)
    if fid == 16:
        return math.log10(x) if x > 0.0 else math.nan
    if fid == 17:
        return math.log2(x) if x > 0.0 else math.nan
    if fid == 18:
        return math.expm1(x)
    if fid == 19:
        return math.log1p(x) if x > -1.0 else math.nan
    if fid == 20:
        return math.erf(x)
    if fid == 21:
        return math.erfc(x)
    if fid == 22:
        return math.floor(x)
    if fid == 23:
        return math.ceil(x)
    if fid == 24:
        return math.gamma(x)
    return math.lgamma(x)


@numba.njit(cache=True, nogil=True)
def _f2(fid: int, x: float, y: float) -> float:
    if fid == 0:
        return math.atan2(x, y)
    if fid == 1:
        return math.hypot(x, y)
    if fid == 2:
        return math.copysign(x, y)
    return _pow(x, y)


@numba.njit(cache=True, nogil=True)
def _pow(x: float, y: float) -> float:
    # Python's float power: a negative base to a non-integer power is an error there (a
    # complex result), here NaN (then "not finite"), never a silent real number
    if x < 0.0 and y != math.floor(y):
        return math.nan
    if x == 0.0 and y < 0.0:
        return math.nan  # ZeroDivisionError in Python
    return x**y


@numba.njit(cache=True, nogil=True)
def run(
    ops: np.ndarray,
    regs: np.ndarray,
    x: np.ndarray,
    x_regs: np.ndarray,
    out_regs: np.ndarray,
    out_idx: np.ndarray,
    out: np.ndarray,
    check: np.ndarray,
) -> float:
    """Run a tape: ``x`` into its registers, the operations, the outputs into ``out``.

    Args:
        ops: The tape's operations (:class:`Tape`).
        regs: The registers, with the constants (and the other argument groups) filled.
        x: The varying argument group's values.
        x_regs: Their registers.
        out_regs: The registers of the outputs to write; ``out[out_idx[j]] = regs[out_regs[j]]``.
        out_idx: Where each goes in ``out``.
        out: The destination buffer.
        check: Indices (into ``out_regs``) of outputs whose minimum is returned.

    Returns:
        The minimum of the ``check`` outputs (``inf`` when there are none), or NaN when any
        written output is not finite.
    """
    for j in range(x_regs.shape[0]):
        regs[x_regs[j]] = x[j]
    n = ops.shape[0]
    i = 0
    while i < n:
        op, dst, a, b = ops[i, 0], ops[i, 1], ops[i, 2], ops[i, 3]
        if op == _ADD:
            regs[dst] = regs[a] + regs[b]
        elif op == _MUL:
            regs[dst] = regs[a] * regs[b]
        elif op == _SUB:
            regs[dst] = regs[a] - regs[b]
        elif op == _DIV:
            regs[dst] = regs[a] / regs[b] if regs[b] != 0.0 else math.nan
        elif op == _POW:
            regs[dst] = _pow(regs[a], regs[b])
        elif op == _NEG:
            regs[dst] = -regs[a]
        elif op == _F1:
            regs[dst] = _f1(b, regs[a])
        elif op == _F2:
            i += 1
            regs[dst] = _f2(ops[i, 2], regs[a], regs[b])
        elif op == _LT:
            regs[dst] = 1.0 if regs[a] < regs[b] else 0.0
        elif op == _LE:
            regs[dst] = 1.0 if regs[a] <= regs[b] else 0.0
        elif op == _SEL:
            i += 1
            regs[dst] = regs[a] if regs[ops[i, 2]] != 0.0 else regs[b]
        elif op == _MIN:
            regs[dst] = regs[b] if regs[b] < regs[a] else regs[a]
        elif op == _MAX:
            regs[dst] = regs[b] if regs[b] > regs[a] else regs[a]
        elif op == _MOD:
            y = regs[b]
            regs[dst] = regs[a] - y * math.floor(regs[a] / y) if y != 0.0 else math.nan
        i += 1
    finite = True
    for j in range(out_regs.shape[0]):
        v = regs[out_regs[j]]
        out[out_idx[j]] = v
        finite = finite and math.isfinite(v)
    if not finite:
        return math.nan
    low = math.inf
    for j in range(check.shape[0]):
        v = regs[out_regs[check[j]]]
        if v < low:
            low = v
    return low
