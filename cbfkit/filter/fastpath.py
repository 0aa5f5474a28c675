"""The fused one-input path: the rows and the interval clip as one generated function.

Why it exists: for one input, the whole step (evaluate the rows, intersect their half-lines
with the bounds, clip the nominal) is a few dozen float operations, and any array, call or
result object would cost more than the arithmetic. So ``flt(x)`` and the simulation step of a
one-input filter with ``solver="interval"`` (symbolic nominal, no slack) run one generated
function on plain floats (:func:`cbfkit.qp.exact.interval_source` written out after the rows).
It returns ``u`` (or ``(u, k, *psi)``), or None whenever the general path must decide (an empty
intersection, a non-finite value): the general path then reports exactly what happened. It is
the only special case of the per-step path.

Two variants: :func:`clip_function` for a filter whose rows depend on the state alone, and
:func:`observed_function` for the step a loop with an observer takes, which also receives this
step's disturbance ``w`` (``disturbance="known"``: the estimator's ``w_hat``) and a row margin
``mu`` at run time. Row i is then ``A_i u + ((c_i + Le_i w) - mu_i) >= 0``, the same operations
in the same order as the general path (``c + Le @ w - margin``).
"""

from __future__ import annotations

import math
from typing import Any

import sympy as sp

from .. import codegen
from ..qp import exact
from .rows import CompiledRows

__all__ = ["ObservedStep", "clip_function", "no_clip", "observed_function", "observed_step"]


def no_clip(xs: Any, consts: Any) -> None:
    """The fast path of a filter without one: always defer to the general path."""
    return None


def clip_function(
    rows: CompiledRows, lb: float, ub: float, cse: bool, with_psi: bool = False
) -> Any:
    """The fused function ``fn(x, fn.prepare(p)) -> u | (u, k, *psi) | None``.

    The arithmetic is that of the full rows function (the same common subexpressions).

    Args:
        rows: The filter's compiled rows (symbolic nominal, no run-time w).
        lb: Lower input bound (``-inf`` for none).
        ub: Upper input bound (``inf`` for none).
        cse: Share common subexpressions.
        with_psi: Also return ``k`` and the psi values (the simulation step).
    """
    nb, k0 = rows.nb, rows.k0
    psi = list(range(rows.sl_psi.start, rows.sl_psi.stop)) if with_psi else []

    def tail(outs: list[str], names: list[list[str]]) -> list[str]:
        k, c, a, extra = outs[0], outs[1 : 1 + nb], outs[1 + nb : 1 + 2 * nb], outs[1 + 2 * nb :]
        return exact.interval_source(k, a, c, lb, ub, names[0], extra)

    keep = [0, *range(k0, k0 + 2 * nb), *psi]
    name = "cbf_clip_psi" if with_psi else "cbf_clip"
    return codegen.compile_scalar(
        rows.exprs, rows.groups, name=name, cse=cse, constant=1, tail=tail, keep=keep
    )


def observed_function(
    rows: CompiledRows, disturbances: Any, lb: float, ub: float, cse: bool
) -> Any:
    """``fn(x, w, mu, fn.prepare(p)) -> (u, k, *psi) | None``: a step with run-time w and margin.

    Args:
        rows: The filter's compiled rows (symbolic nominal); ``w`` is used when the rows take it
            at run time (``rows.qe > 0``), else it is ignored (pass ``()``).
        disturbances: The system's disturbance symbols (the names of ``w``).
        lb: Lower input bound (``-inf`` for none).
        ub: Upper input bound (``inf`` for none).
        cse: Share common subexpressions.
    """
    nb, k0, qe = rows.nb, rows.k0, rows.qe
    ws = list(disturbances)[:qe]
    mus = [sp.Dummy(f"mu{i}") for i in range(nb)]
    le = list(range(rows.sl_Le.start, rows.sl_Le.stop))
    psi = list(range(rows.sl_psi.start, rows.sl_psi.stop))

    def tail(outs: list[str], names: list[list[str]]) -> list[str]:
        k, c, a = outs[0], outs[1 : 1 + nb], outs[1 + nb : 1 + 2 * nb]
        les, extra = outs[1 + 2 * nb : 1 + 2 * nb + nb * qe], outs[1 + 2 * nb + nb * qe :]
        w, mu = names[1], names[2]
        rows_c = []
        for i in range(nb):
            dot = " + ".join(f"({les[i * qe + j]}) * {w[j]}" for j in range(qe))
            ci = f"({c[i]})" if not qe else f"(({c[i]}) + ({dot}))"
            rows_c.append(f"{ci} - {mu[i]}")
        return exact.interval_source(k, a, rows_c, lb, ub, names[0], extra)

    keep = [0, *range(k0, k0 + 2 * nb), *le, *psi]
    groups = [rows.groups[0], ws, mus, rows.groups[1]]
    return codegen.compile_scalar(
        rows.exprs, groups, name="cbf_clip_observed", cse=cse, constant=3, tail=tail, keep=keep
    )


class ObservedStep:
    """A filter's fused step for a loop with an observer: ``step(x_hat, w, mu)``.

    Returns ``(u, k, psi, status code)`` (``u``, ``k`` floats, ``psi`` a tuple, the code of
    NOMINAL or FILTERED) or None when the general path must decide. ``w`` (the disturbance the
    filter is given, a sequence of q floats, or ``()`` when it takes none) and ``mu`` (nb floats,
    finite and >= 0: the caller checks) are this step's. A change of the filter's parameters
    (``update_params``) is picked up at the next call.
    """

    def __init__(self, flt: Any) -> None:
        rows = flt._rows
        self._rows = rows
        lb, ub = float(flt.u_min[0]), float(flt.u_max[0])
        self._fn = observed_function(rows, flt.system.disturbances, lb, ub, flt._cse)
        self._p: Any = None
        self._consts: Any = None
        self.known = rows.qe > 0
        self.nb = rows.nb

    def __call__(self, x: Any, w: Any, mu: Any) -> tuple[Any, ...] | None:
        rows = self._rows
        if rows.p is not self._p:  # new parameter values (update_params)
            self._consts = self._fn.prepare(rows.p)
            self._p = rows.p
        try:
            r = self._fn(x, w, mu, self._consts)
        except (ZeroDivisionError, OverflowError, ValueError):
            return None
        if r is None:
            return None
        u, k = r[0], r[1]
        return u, k, r[2:], 0 if u == k else 1


def observed_step(flt: Any) -> ObservedStep | None:
    """The fused observed step of a :class:`~cbfkit.SafetyFilter`, or None when it has none.

    It applies to a one-input filter with ``solver="interval"``, a symbolic nominal law, no
    slack, no CLF, and a disturbance model that is None, ``"known"``, a bound or a symbolic
    estimate (a callable estimate is evaluated by the general path). Built once per filter.
    """
    cached = flt.__dict__.get("_observed_step", False)
    if cached is not False:
        return cached
    ok = (
        flt._float_path
        and not flt._solver.soft
        and flt._k_symbolic
        and not flt.clfs
        and (not flt._w_runtime or flt.disturbance == "known")
        and math.isfinite(sum(flt._rows.flat.tolist()))
    )
    step = ObservedStep(flt) if ok else None
    flt.__dict__["_observed_step"] = step
    return step
