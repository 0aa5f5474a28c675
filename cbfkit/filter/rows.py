"""The compiled rows of a filter: one generated function of the state, one named layout.

The HOCBF row of barrier i (seed paper eq. 7, sign-flipped to ``h >= 0``) is
``Lf_psi_i + Lg_psi_i u + Le_psi_i w + alpha_r(psi_i) >= 0``: in matrix form ``A u + c >= 0``
with ``A`` (nb x m) the ``Lg_psi`` and ``c`` the rest (the disturbance folded in when it is
estimated symbolically or bounded). One function, generated once (:mod:`cbfkit.codegen`),
computes at a state every output the filter needs, in this order:

    [k (m, if the nominal is symbolic)] [c (nb)] [A (nb x m)] [Le (nb x q, if w is given at
    run time)] [psi (sum of relative degrees)] [residuals A k + c at the nominal (nb, if k is
    symbolic)]

Outputs that do not depend on the state (a constant ``Lg_psi``, a zero entry) are computed once
per parameter set and written into the preallocated flat buffer once; the generated function
returns only the state-dependent ones, and each step writes them into the buffer in one call.
``k``, ``c``, ``A`` (a (nb, m) view), ``Le``, ``psi`` and ``g`` are views of that buffer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import sympy as sp

from .. import codegen
from ..errors import DimensionError
from ..symbolic._sym import as_expr
from ..symbolic.lie import HOCBFRow
from ..symbolic.systems import ControlAffineSystem
from .disturbances import Bounded, Estimated

__all__ = ["CompiledRows"]


class CompiledRows:
    """The generated rows function of one filter and the buffer its outputs live in.

    Args:
        system: The plant (with its parameter values).
        rows: The HOCBF rows, one per barrier.
        nominal: Sympy expressions of k (m of them), or None for a callable nominal law.
        model: The disturbance model (None, ``"known"``, Estimated, Bounded).
        residuals: Also compile ``A k + c`` (for the decision without arrays).
        cse: Share common subexpressions.
        use_tape: Also translate the function into a tape (:meth:`run`), when it translates.
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        rows: Sequence[HOCBFRow],
        nominal: Sequence[sp.Expr] | None,
        model: Any,
        residuals: bool,
        cse: bool,
        *,
        use_tape: bool = True,
    ) -> None:
        m, q, nb = system.m, system.q, len(rows)
        self.m, self.nb = m, nb
        self.k_symbolic = nominal is not None
        exprs: list[sp.Expr] = list(nominal) if nominal is not None else []
        w_hat: tuple[sp.Expr, ...] = ()
        if isinstance(model, Estimated) and model.symbolic:
            w_hat = model.expressions(q)
            for e in w_hat:
                system.check_symbols(e.free_symbols, "the disturbance estimate")
        w_max = model.bounds(q) if isinstance(model, Bounded) else None
        self.w_runtime = model == "known" or (isinstance(model, Estimated) and not model.symbolic)
        self.qe = q if self.w_runtime else 0
        cs, As, Les = [], [], []
        for row in rows:
            c = row.Lf_psi + row.alpha_psi
            if w_hat:
                c += sum(row.Le_psi[j] * w_hat[j] for j in range(q))
            if w_max is not None:
                c -= sum(sp.Abs(row.Le_psi[j]) * float(w_max[j]) for j in range(q))
            cs.append(c)
            As += list(row.Lg_psi)
            if self.w_runtime:
                Les += list(row.Le_psi)
        psis = [p for row in rows for p in row.psi]
        self.has_g = residuals and self.k_symbolic
        gs = (
            [cs[i] + sum(As[i * m + j] * exprs[j] for j in range(m)) for i in range(nb)]
            if self.has_g
            else []
        )
        k0 = len(exprs)
        exprs += cs + As + Les + psis + gs
        self.exprs = exprs
        self.k0 = k0
        self.sl_k = slice(0, k0)
        self.sl_c = slice(k0, k0 + nb)
        self.sl_A = slice(k0 + nb, k0 + nb + nb * m)
        self.sl_Le = slice(self.sl_A.stop, self.sl_A.stop + nb * self.qe)
        self.sl_psi = slice(self.sl_Le.stop, self.sl_Le.stop + len(psis))
        self.sl_g = slice(self.sl_psi.stop, self.sl_psi.stop + len(gs))
        self.param_syms = tuple(system.params)
        self.groups = [system.states, self.param_syms]
        states = set(system.states)
        # state-dependent outputs, computed per step; the rest once per parameter set
        self.varying = [i for i, e in enumerate(exprs) if sp.sympify(e).free_symbols & states]
        self.constant = [i for i in range(len(exprs)) if i not in set(self.varying)]
        self.fn: Any = codegen.compile_scalar(
            exprs, self.groups, name="cbf_rows", cse=cse, constant=1, keep=self.varying
        )
        self._const_fn: Any = (
            codegen.compile_scalar(
                [exprs[i] for i in self.constant],
                [self.param_syms],
                name="cbf_rows_constant",
                cse=cse,
            )
            if self.constant
            else None
        )
        # the batch path needs the nominal and the rows only
        self.batch = codegen.compile_batch(
            exprs, self.groups, name="cbf_rows_batch", cse=cse, keep=range(k0 + nb * (1 + m))
        )
        self.flat = np.zeros(len(exprs))
        self._var_idx = np.array(self.varying, dtype=np.intp)
        self.k = self.flat[self.sl_k]
        self.c = self.flat[self.sl_c]
        self.A = self.flat[self.sl_A].reshape(nb, m)
        self.Le = self.flat[self.sl_Le].reshape(nb, self.qe)
        self.psi = self.flat[self.sl_psi]
        self.g = self.flat[self.sl_g]
        # where the residuals sit in the returned tuple (when they are all state-dependent)
        pos = {i: j for j, i in enumerate(self.varying)}
        g_idx = range(self.sl_g.start, self.sl_g.stop)
        self.g_in_vals = (
            slice(pos[g_idx[0]], pos[g_idx[-1]] + 1)
            if self.has_g
            and all(i in pos for i in g_idx)
            and [pos[i] for i in g_idx] == list(range(pos[g_idx[0]], pos[g_idx[-1]] + 1))
            else None
        )
        k_idx = range(k0)
        self.k_in_vals = [pos[i] for i in k_idx] if k0 and all(i in pos for i in k_idx) else None
        self.consts: Any = None
        self.tape: Any = None  # a cbfkit.tape.Tape
        if use_tape:
            self._tape_setup(system.n)
        self.prepare([system.params[s] for s in self.param_syms])

    def _tape_setup(self, n: int) -> None:
        """The generated function as a tape (:mod:`cbfkit.tape`), when it translates."""
        from .. import tape  # numba is imported with the first tape, not with cbfkit

        self._tape_run = tape.run
        try:
            tp = tape.translate(self.fn.__cbfkit_source__)
        except tape.TapeError:
            return
        if len(tp.arg_regs) != 2 or len(tp.arg_regs[0]) != n:
            return
        self.tape = tp
        self._x_regs = np.array(tp.arg_regs[0], dtype=np.int64)
        self._p_regs = np.array(tp.arg_regs[1], dtype=np.int64)
        self._out_regs = np.array(tp.out_regs, dtype=np.int64)
        # the outputs the nominal decision needs: all residuals, when all are state-dependent
        pos = {i: j for j, i in enumerate(self.varying)}
        g_idx = range(self.sl_g.start, self.sl_g.stop)
        check = [pos[i] for i in g_idx] if self.has_g and all(i in pos for i in g_idx) else []
        self._check = np.array(check, dtype=np.int64)
        self.tape_checks = bool(check)
        self._regs = tp.init.copy()

    def prepare(self, p: list[float]) -> None:
        """Set the parameter values: the prepared constants and the state-independent outputs."""
        self.p = p
        self.consts = self.fn.prepare(p)
        if self.tape is not None:
            self._regs[self._p_regs] = self.consts
        if self._const_fn is not None:
            self.flat[np.array(self.constant, dtype=np.intp)] = self._const_fn(p)

    def evaluate(self, xs: list[float]) -> tuple[float, ...]:
        """Evaluate at a state: fill the buffer; return the state-dependent outputs.

        Raises:
            DimensionError: an output is not finite (overflow, a singular expression).
        """
        try:
            vals = self.fn(xs, self.consts)
        except (ZeroDivisionError, OverflowError, ValueError) as exc:
            raise _nonfinite_rows(xs, f" ({type(exc).__name__}: {exc})") from exc
        if not math.isfinite(sum(vals)):
            raise _nonfinite_rows(xs, "")
        self.flat[self._var_idx] = vals
        return vals

    def run(self, x: np.ndarray, xs: list[float]) -> float:
        """:meth:`evaluate` by the tape (``self.tape`` must exist): fill the buffer.

        Args:
            x: The state as a float64 array, shape (n,).
            xs: The same state as floats (for the error message).

        Returns:
            The least residual at the nominal (``inf`` when they are not all tape outputs).

        Raises:
            DimensionError: an output is not finite (the Python function, re-run, names why).
        """
        tp = self.tape
        low = self._tape_run(
            tp.ops,  # type: ignore[union-attr]
            self._regs,
            x,
            self._x_regs,
            self._out_regs,
            self._var_idx,
            self.flat,
            self._check,
        )
        if low != low:  # not finite: the Python function raises the precise error
            vals = self.evaluate(xs)
            gv = self.g_in_vals
            return min(vals[gv]) if gv is not None and self.tape_checks else math.inf
        return low

    def finite_constants(self) -> bool:
        """Whether the state-independent outputs are finite at the current parameters."""
        return bool(np.all(np.isfinite(self.flat)))


def _nonfinite_rows(xs: list[float], where: str) -> DimensionError:
    return DimensionError(
        f"the barrier rows are not finite at x = {xs}{where} (overflow or a singular "
        f"expression at this state). Fix: check the model's domain."
    )


def nominal_exprs(nominal: Any, system: ControlAffineSystem) -> list[sp.Expr] | None:
    """The nominal law as m sympy expressions, or None for a callable ``(t, x) -> u``.

    Raises:
        DimensionError: wrong number of entries. ExpressionError: a string or object entry.
        ParameterError: nominal is None.
    """
    from ..errors import ParameterError

    if nominal is None:
        raise ParameterError(
            "nominal is None: a SafetyFilter needs the nominal law k(x). Fix: pass a sympy "
            "expression (or m of them) in the states, or a callable (t, x) -> u."
        )
    if callable(nominal) and not isinstance(nominal, sp.Basic):
        return None
    items = (
        list(nominal)
        if isinstance(nominal, (Sequence, sp.MatrixBase)) and not isinstance(nominal, str)
        else [nominal]
    )
    exprs = [as_expr(e, "the nominal law") for e in items]
    if len(exprs) != system.m:
        raise DimensionError(
            f"nominal has {len(exprs)} entries but the system has {system.m} input(s)."
        )
    for e in exprs:
        system.check_symbols(e.free_symbols, "the nominal law")
    return exprs
