"""Exact solutions of the CBF-QP where a closed form exists.

The filter's QP at one state is, with rows ``A u + c >= 0`` (one per barrier),

    min (u - k)^T P (u - k)   s.t.  A u + c >= 0,  lb <= u <= ub,

optionally with an l1 penalty ``rho_i sigma_i`` on slacks ``sigma_i >= 0`` relaxing each row to
``A_i u + c_i + sigma_i >= 0``.

- ``closed_form`` (seed paper eq. 15, after [Xu 2015]): one row, no bounds, any number of inputs.
  With ``a = A_0``, ``r = -(a k + c)``: ``u = k`` if ``r <= 0``, else
  ``u = k + r P^-1 a^T / (a P^-1 a^T)``. With a slack, the multiplier
  ``lambda = 2 r / (a P^-1 a^T)`` is capped at ``rho`` and the rest of ``r`` goes to the slack.
- ``interval``: one input, any number of rows and bounds. Each row is a half-line
  (``u >= -c_i/a_i`` for ``a_i > 0``, ``u <= -c_i/a_i`` for ``a_i < 0``); the minimiser is ``k``
  clipped to their intersection. The intersection is empty exactly when the QP is infeasible.

When the rows admit no input (an empty intersection, or a row with ``a_i = 0`` and
``c_i < 0``), the *least-violating* input is returned instead: the minimiser, within the input
bounds, of the sum of squared violations measured as distances in the input coordinates scaled by
``D = sqrt(diag P)`` (``max(0, -(A_i u + c_i)) / ||A_i D^-1||``; the scaling keeps the input
bounds a box), ties broken toward the QP's preferred input. The QP backends use the same
definition (:mod:`cbfkit.qp`), so every solver agrees on it.

Eq. 15 as printed, ``k - a b^T / (b b^T)`` with ``b = Lg P^-1/2``, holds for ``P = I``; for a
general weight the correction carries a leading ``P^-1/2``: ``u = k + r P^-1 a^T / (a P^-1 a^T)``
with ``r = -a(x)`` of the paper (the form used here).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "closed_form",
    "interval",
    "interval_least_violating",
    "interval_slack",
    "interval_source",
]

INF = math.inf


def interval(
    k: float, a: Sequence[float], c: Sequence[float], lb: float, ub: float
) -> tuple[float, int, int] | None:
    """Minimise ``(u - k)^2`` over ``a_i u + c_i >= 0`` and ``lb <= u <= ub`` (floats).

    Args:
        k: Nominal input.
        a: Row coefficients ``Lg_psi``, one per barrier.
        c: Row offsets (``Lf_psi + alpha + Le_psi w``), one per barrier.
        lb: Lower input bound (``-inf`` for none).
        ub: Upper input bound (``inf`` for none).

    Returns:
        ``(u, lo, hi)`` with the indices of the rows that bind from below and above (``-1``
        none, ``-2`` the input bound), or None when the rows and bounds admit no input.
    """
    lo, hi, i_lo, i_hi = lb, ub, -2 if lb > -INF else -1, -2 if ub < INF else -1
    for i in range(len(a)):
        ai = a[i]
        if ai > 0.0:
            ti = -c[i] / ai
            if ti > lo:
                lo, i_lo = ti, i
        elif ai < 0.0:
            ti = -c[i] / ai
            if ti < hi:
                hi, i_hi = ti, i
        elif c[i] < 0.0:
            return None
    if lo > hi:
        return None
    if k < lo:
        return lo, i_lo, -1
    if k > hi:
        return hi, -1, i_hi
    return k, -1, -1


def interval_source(
    k: str,
    a: Sequence[str],
    c: Sequence[str],
    lb: float,
    ub: float,
    guard: Sequence[str],
    extra: Sequence[str] = (),
) -> list[str]:
    """Straight-line Python source of :func:`interval` (no loop, no call), for code generation.

    Args:
        k: Expression (source text) of the nominal input.
        a: Expressions of the rows' coefficients.
        c: Expressions of the rows' offsets.
        lb: Lower input bound (``-inf`` for none).
        ub: Upper input bound (``inf`` for none).
        guard: Names whose values must be finite (e.g. the state entries).
        extra: Expressions also returned (e.g. the barrier values).

    Returns:
        Lines ending in ``return u`` (``return (u, k, *extra)`` with ``extra``), or
        ``return None`` when the rows admit no input or a value is not finite (the caller then
        takes the general path, which reports why). Infinite bounds are written ``_INF``, a name
        the generated code's namespace provides (:mod:`cbfkit.codegen`).
    """

    def lit(v: float) -> str:
        return repr(v) if math.isfinite(v) else ("_INF" if v > 0 else "-_INF")

    def ret(u: str) -> str:
        return (
            f"return ({u}, _k, {''.join(f'_e{i}, ' for i in range(len(extra)))})"
            if extra
            else f"return {u}"
        )

    names = [*guard]
    lines = [f"_k = {k}"]
    a_names: list[str] = []
    c_names: list[str] = []
    for i, (ai, ci) in enumerate(zip(a, c, strict=True)):
        # a plain name is used as it is; an expression is evaluated once into a local
        for expr, local, out in ((ai, f"_a{i}", a_names), (ci, f"_r{i}", c_names)):
            if expr.isidentifier():
                out.append(expr)
            else:
                lines.append(f"{local} = {expr}")
                out.append(local)
    names += [*a_names, *c_names]
    for i, e in enumerate(extra):
        lines.append(f"_e{i} = {e}")
        names.append(f"_e{i}")
    # one test for NaN/inf anywhere: a finite sum minus itself is 0
    lines += [f"_s = _k + {' + '.join(names)}", "if _s - _s != 0.0:", "    return None"]
    lines += [f"_lo = {lit(lb)}", f"_hi = {lit(ub)}"]
    for ai, ci in zip(a_names, c_names, strict=True):
        lines += [
            f"if {ai} > 0.0:",
            f"    _t = -{ci} / {ai}",
            "    if _t > _lo:",
            "        _lo = _t",
            f"elif {ai} < 0.0:",
            f"    _t = -{ci} / {ai}",
            "    if _t < _hi:",
            "        _hi = _t",
            f"elif {ci} < 0.0:",
            "    return None",
        ]
    lines += [
        "if _lo > _hi:",
        "    return None",
        "if _k < _lo:",
        f"    {ret('_lo')}",
        "if _k > _hi:",
        f"    {ret('_hi')}",
        ret("_k"),
    ]
    return lines


def _best_of(candidates: list[float], cost, lb: float, ub: float) -> float:
    """The candidate (clipped to the bounds) with the least cost; ties go to the first."""
    best, best_cost = 0.0, INF
    for u in candidates:
        u = min(max(u, lb), ub)
        cu = cost(u)
        if cu < best_cost:
            best, best_cost = u, cu
    return best


def _segments(thresholds: list[float], lb: float, ub: float) -> list[tuple[float, float]]:
    """The intervals between consecutive breakpoints, clipped to ``[lb, ub]``."""
    pts = sorted({min(max(t, lb), ub) for t in thresholds} | {lb, ub})
    return list(itertools.pairwise(pts)) or [(lb, ub)]


def interval_least_violating(
    k: float, a: Sequence[float], c: Sequence[float], lb: float, ub: float
) -> float:
    """The least-violating input of an infeasible one-input QP (module docstring).

    Rows with ``a_i = 0`` cannot be influenced and are left out; among the minimisers of the
    total squared violation, the one nearest ``k`` is returned.
    """
    rows = [(ai, -ci / ai) for ai, ci in zip(a, c, strict=True) if ai != 0.0]
    if not rows:
        return min(max(k, lb), ub)

    def violation(u: float) -> float:
        return sum((u - t) ** 2 for ai, t in rows if (ai > 0 and u < t) or (ai < 0 and u > t))

    cands = [k, lb, ub, *(t for _, t in rows)]
    for left, right in _segments(
        [t for _, t in rows], lb if lb > -INF else -1e300, ub if ub < INF else 1e300
    ):
        mid = 0.5 * (left + right)
        viol = [t for ai, t in rows if (ai > 0 and mid < t) or (ai < 0 and mid > t)]
        if viol:
            cands.append(min(max(sum(viol) / len(viol), left), right))
    best = min(violation(min(max(u, lb), ub)) for u in cands)
    # every minimiser of the convex violation; keep the one nearest k (ties relative to the
    # least violation itself: a tiny contradiction must not let a worse endpoint pass)
    tol = 1e-9 * best
    near = [min(max(u, lb), ub) for u in cands if violation(min(max(u, lb), ub)) <= best + tol]
    lo_m, hi_m = min(near), max(near)
    return min(max(k, lo_m), hi_m)


def interval_slack(
    k: float,
    a: Sequence[float],
    c: Sequence[float],
    lb: float,
    ub: float,
    p: float,
    rho: Sequence[float],
) -> float:
    """Minimise ``p (u - k)^2 + sum_i rho_i max(0, -(a_i u + c_i))`` over ``[lb, ub]``.

    The objective is convex and piecewise quadratic in one variable: its minimiser is a
    breakpoint ``-c_i/a_i``, a bound, or the stationary point of one segment.
    ``rho_i = inf`` makes row i hard (it must be feasible, checked by the caller).
    """
    soft = [(ai, ci, ri) for ai, ci, ri in zip(a, c, rho, strict=True) if ri < INF]
    hard = [(ai, ci) for ai, ci, ri in zip(a, c, rho, strict=True) if ri == INF]
    hard_sol = interval(k, [h[0] for h in hard], [h[1] for h in hard], lb, ub)
    if hard_sol is None:
        raise ValueError("hard rows infeasible")  # the caller checks this first
    # the hard rows and bounds reduce to an interval [lo, hi]
    lo, hi = lb, ub
    for ai, ci in hard:
        if ai > 0:
            lo = max(lo, -ci / ai)
        elif ai < 0:
            hi = min(hi, -ci / ai)

    def cost(u: float) -> float:
        return p * (u - k) ** 2 + sum(ri * max(0.0, -(ai * u + ci)) for ai, ci, ri in soft)

    brk = [-ci / ai for ai, ci, _ in soft if ai != 0.0]
    cands = [k, lo, hi, *brk]
    big = 1e300
    for left, right in _segments(brk, lo if lo > -INF else -big, hi if hi < INF else big):
        mid = 0.5 * (left + right)
        pull = sum(ri * ai for ai, ci, ri in soft if ai * mid + ci < 0.0)
        s = k + pull / (2.0 * p)
        if left < s < right:
            # a stationary point inside its segment is the minimiser (the cost is convex),
            # whatever the costs say: from k = -1e12 the costs (1e21) of u = 0 and of the
            # breakpoint 1.5 differ by 2e-3, below their rounding
            return s
        cands.append(min(max(s, left), right))
    return _best_of(cands, cost, lo, hi)


def closed_form(
    k: np.ndarray, a: np.ndarray, c: float, p_inv: np.ndarray, rho: float = INF
) -> tuple[np.ndarray, float] | None:
    """Paper eq. 15: the exact solution for one row and no input bounds.

    Args:
        k: Nominal input, shape (m,).
        a: The row ``Lg_psi``, shape (m,).
        c: The row offset.
        p_inv: ``P^-1``, shape (m, m).
        rho: l1 slack penalty (``inf``: no slack).

    Returns:
        ``(u, sigma)`` (``sigma`` the slack used), or None when the row cannot be satisfied
        (``a = 0`` and ``c < 0``, without slack).
    """
    r = -(float(a @ k) + c)
    if r <= 0.0:
        return k.copy(), 0.0
    pa = p_inv @ a
    apa = float(a @ pa)
    if apa <= 0.0:
        if rho < INF:
            return k.copy(), r
        return None
    lam = 2.0 * r / apa
    if lam <= rho:
        u = k + (r / apa) * pa
        # the step from a huge nominal rounds at |k| eps: the row (active at the optimum) has
        # a residual at u far smaller than the step, which gives the rest of the projection
        # (the row is linear: once or twice suffices)
        for _ in range(2):
            r2 = -(float(a @ u) + c)
            if r2 == 0.0:
                break
            u = u + (r2 / apa) * pa
        # a step that rounds to the wrong side of the row once more is doubled: where the row's
        # terms vanish at u* (c = 0, u* = 0) its rounding is all of its terms (500 u >= 0 from
        # k = -3 came back u = -5e-48, the row violated by 100 % of them)
        r2 = -(float(a @ u) + c)
        if r2 > 0.0:
            u = u + (2.0 * r2 / apa) * pa
        return u, 0.0
    u = k + (rho / 2.0) * pa
    # the slack the row needs at this u (r - rho apa / 2 in exact arithmetic): from a huge
    # nominal that difference of two 2e19 terms kept 4e3 of rounding, and the row at u came
    # out short of its slack by 447 (1.5e-5 of its terms)
    return u, max(0.0, -(float(a @ u) + c))
