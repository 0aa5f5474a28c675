"""Shared helpers of the reliability tests: filters whose QP rows are set directly, an exact
reference for the filter's QP (and its l1-slack and least-violating variants), and the checks
that decide whether a :class:`cbfkit.FilterResult` is a *silent wrong answer*.

**Rows filters.** On a system with states ``a`` (nb x m), ``z`` (nb) and ``k`` (m), the inputs
``u`` (m) acting on states ``y`` (m) (``ydot = u``, everything else constant), the barriers
``h_i = a_i . y + z_i`` (relative degree 1, ``alpha = 1``) and the nominal ``k``, the filter's
rows at ``y = 0`` are exactly ``A u + c >= 0`` with ``A = a``, ``c = z`` and nominal ``k``: any
QP is one state away, and the filters are real ``SafetyFilter`` objects (derivation, code
generation, solver layer). Filters are cached per (solver, shape, weight, bounds, slack).

**Exact reference.** :func:`qp_exact` solves ``min 0.5 z'Hz + q'z  s.t.  G z <= h`` by
enumerating active sets in float64 (rows normalised) and then *re-solving the winning active
set in exact rational arithmetic* (:class:`fractions.Fraction`, the float data taken exactly)
and checking the KKT conditions exactly: the answer is the exact optimum of the float data, not
an approximation. It needs the optimum to have an active set with a nonsingular KKT matrix, which
holds for a positive definite ``H`` and for the l1-slack problem (the slacks are pinned by their
rows or their bounds).

The filter's problem (rows ``A u + c >= 0``, bounds ``lo <= u <= hi``, weight ``P``, nominal
``k``, optional l1 penalties ``rho`` on slacks ``sigma >= 0`` relaxing the rows) maps onto it in
:func:`reference`; the least-violating input of an infeasible QP (cbfkit's definition: the
minimiser within the bounds of ``sum_i (max(0, -(A_i u + c_i)) / ||A_i D^-1||)^2``,
``D = sqrt(diag P)``) in :func:`least_violation`.

**Checks.** :func:`problems` lists what is wrong with a result (an empty list when nothing is):
the safety of ``u`` in each row's *own* units (``|c_i| + sum_j |A_ij u_j|``, never relative to
the largest correction), optimality against the exact reference (or, where the float data do
not fix the optimum, backward optimality: :func:`backward_optimal`), the status, and the
least-violating input when INFEASIBLE.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import signal
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np
import sympy as sp
from conftest import takes_slack

import cbfkit
from cbfkit import Status

INF = math.inf
EXACT = ("closed_form", "interval")
OK = (Status.NOMINAL, Status.FILTERED, Status.RELAXED)

#: Safety tolerance in each row's own units (the accuracy every backend is held to).
ROW_RTOL = 1e-6
#: Optimality tolerance on u, relative to max(1, |u*|) (the accuracy cbfkit promises), to
#: which problems() adds the nominal's own float64 precision (8 ulps of |k|): the answer is then
#: the exact optimum for a nominal within 8 ulps of the given one (backward stable).
U_RTOL = 1e-6
#: The data perturbation, in ulps of each term, within which an answer off the exact optimum
#: is still the exact optimum of the perturbed QP (:func:`backward_optimal`).
BACKWARD_ULPS = 32


# --- rows filters ------------------------------------------------------------------------------


@functools.cache
def rows_model(m: int, nb: int) -> tuple[cbfkit.ControlAffineSystem, tuple[cbfkit.Barrier, ...]]:
    """The rows system and its barriers (module docstring), built once per shape."""
    y = sp.symbols(f"y0:{m}", real=True)
    a = sp.symbols(f"a0:{nb * m}", real=True)
    z = sp.symbols(f"z0:{nb}", real=True)
    k = sp.symbols(f"k0:{m}", real=True)
    u = sp.symbols(f"u0:{m}", real=True)
    states = [*y, *a, *z, *k]
    g = sp.zeros(len(states), m)
    for j in range(m):
        g[j, j] = 1
    system = cbfkit.ControlAffineSystem(states, u, f=[0] * len(states), g=g)
    barriers = tuple(
        cbfkit.Barrier(sum(a[i * m + j] * y[j] for j in range(m)) + z[i], alpha=1.0, name=f"r{i}")
        for i in range(nb)
    )
    return system, barriers


def rows_filter(m: int, nb: int, **kw) -> cbfkit.SafetyFilter:
    """A fresh SafetyFilter on the rows system (keywords passed to SafetyFilter)."""
    system, barriers = rows_model(m, nb)
    kw.setdefault("nominal", list(system.states[-m:]))
    return cbfkit.SafetyFilter(system, list(barriers), **kw)


def rows_state(A, c, k) -> np.ndarray:
    """The state at which a rows filter has rows ``A u + c >= 0`` and nominal ``k``."""
    A = np.asarray(A, dtype=float)
    _nb, m = A.shape
    return np.concatenate([np.zeros(m), A.ravel(), np.asarray(c, dtype=float), np.asarray(k)])


def _key(v) -> tuple | None:
    return None if v is None else tuple(np.asarray(v, dtype=float).ravel().tolist())


@dataclass(frozen=True)
class Case:
    """One filter QP: rows ``A u + c >= 0``, bounds, weight, nominal, slack penalties."""

    A: np.ndarray
    c: np.ndarray
    k: np.ndarray
    P: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    rho: np.ndarray | None = None  # one penalty per row (inf: hard), None: no slack
    label: str = field(default="", compare=False)

    @property
    def m(self) -> int:
        return self.A.shape[1]

    @property
    def nb(self) -> int:
        return self.A.shape[0]

    @property
    def bounded(self) -> bool:
        return bool(np.isfinite(self.lo).any() or np.isfinite(self.hi).any())

    def state(self) -> np.ndarray:
        return rows_state(self.A, self.c, self.k)

    def applies(self, solver: str) -> bool:
        """Whether ``solver`` can be built for this shape (the exact forms are restricted)."""
        if solver == "interval":
            return self.m == 1
        if solver == "closed_form":
            return self.nb == 1 and not self.bounded
        if self.rho is not None and np.isfinite(self.rho).any():
            return takes_slack(solver)
        return True

    def build(self, solver: str, **kw) -> cbfkit.SafetyFilter:
        """A new (uncached) rows filter for this case (use it under fault injection)."""
        return _cached_filter.__wrapped__(
            solver,
            self.m,
            self.nb,
            _key(self.P),
            _key(self.lo),
            _key(self.hi),
            _key(self.rho),
            tuple(sorted(kw.items())),
        )

    def filter(self, solver: str, **kw) -> cbfkit.SafetyFilter:
        """The (cached) rows filter for this case's weight, bounds and slack."""
        return _cached_filter(
            solver,
            self.m,
            self.nb,
            _key(self.P),
            _key(self.lo),
            _key(self.hi),
            _key(self.rho),
            tuple(sorted(kw.items())),
        )


def make_case(A, c, k, P=None, lo=None, hi=None, rho=None, label="") -> Case:
    A = np.atleast_2d(np.asarray(A, dtype=float))
    nb, m = A.shape
    P = np.eye(m) if P is None else np.atleast_2d(np.asarray(P, dtype=float))
    lo = np.full(m, -INF) if lo is None else np.broadcast_to(np.asarray(lo, float), (m,)).copy()
    hi = np.full(m, INF) if hi is None else np.broadcast_to(np.asarray(hi, float), (m,)).copy()
    if rho is not None:
        rho = np.broadcast_to(np.asarray(rho, dtype=float), (nb,)).copy()
    return Case(
        A,
        np.asarray(c, dtype=float).reshape(nb),
        np.asarray(k, float).reshape(m),
        P,
        lo,
        hi,
        rho,
        label,
    )


@functools.lru_cache(maxsize=256)
def _cached_filter(solver, m, nb, P, lo, hi, rho, kw) -> cbfkit.SafetyFilter:
    Pm = np.array(P).reshape(m, m)
    bounds = None
    if not all(math.isinf(v) for v in (*lo, *hi)):
        bounds = (np.array(lo), np.array(hi))
    return rows_filter(
        m,
        nb,
        solver=solver,
        weight=Pm,
        input_bounds=bounds,
        slack=None if rho is None else np.array(rho),
        on_infeasible="status",
        **dict(kw),
    )


# --- exact QP reference ------------------------------------------------------------------------


def _frac_solve(K: list[list[Fraction]], b: list[Fraction]) -> list[Fraction] | None:
    """Solve ``K x = b`` exactly (Gauss-Jordan with exact pivots); None when singular."""
    n = len(b)
    M = [[*row[:], b[i]] for i, row in enumerate(K)]
    for col in range(n):
        piv = next((r for r in range(col, n) if M[r][col] != 0), None)
        if piv is None:
            return None
        M[col], M[piv] = M[piv], M[col]
        inv = 1 / M[col][col]
        pr = [v * inv for v in M[col]]
        M[col] = pr
        for r in range(n):
            if r != col and M[r][col] != 0:
                f = M[r][col]
                M[r] = [a - f * p for a, p in zip(M[r], pr, strict=True)]
    return [M[i][n] for i in range(n)]


def _F(a) -> list:
    return [[Fraction(float(v)) for v in row] for row in np.atleast_2d(a)]


@dataclass
class QPAnswer:
    """The exact optimum ``z`` (Fractions and floats), its active rows and multipliers."""

    z: list[Fraction]
    lam: list[Fraction]
    active: tuple[int, ...]

    @property
    def zf(self) -> np.ndarray:
        return np.array([float(v) for v in self.z])


def qp_exact(H, q, G, h, max_candidates: int | None = 400) -> QPAnswer | None:
    """``min 0.5 z'Hz + q'z  s.t.  G z <= h``: the exact optimum, or None when no point is
    feasible (module docstring). ``H`` symmetric positive semidefinite.

    Every nonsingular active set is a candidate, most promising first (by its float KKT
    defect); up to ``max_candidates`` (None: all) are checked exactly, which covers every
    active set of the sizes used in these tests.
    """
    H, q, G, h = (np.asarray(v, dtype=float) for v in (H, q, G, h))
    nz, nc = H.shape[0], G.shape[0]
    norms = np.linalg.norm(G, axis=1) if nc else np.zeros(0)
    zero = norms == 0
    if np.any(zero & (h < 0)):
        return None  # 0 <= h_i < 0: no point at all
    keep = np.flatnonzero(~zero)
    Gn = G[keep] / norms[keep, None]
    hn = h[keep] / norms[keep]
    nk = len(keep)
    cands = []
    for size in range(min(nz, nk) + 1):
        for S in itertools.combinations(range(nk), size):
            S = list(S)
            K = np.block([[H, Gn[S].T], [Gn[S], np.zeros((size, size))]])
            rhs = np.concatenate([-q, hn[S]])
            try:
                sol = np.linalg.solve(K, rhs)
            except np.linalg.LinAlgError:
                continue
            if not np.all(np.isfinite(sol)):
                continue
            z, lam = sol[:nz], sol[nz:]
            scale = 1.0 + np.abs(hn) + np.abs(Gn) @ np.abs(z)
            viol = float(((Gn @ z - hn) / scale).max(initial=-INF))
            dual = float(-lam.min(initial=0.0)) / (1.0 + float(np.abs(lam).max(initial=0.0)))
            cands.append((max(viol, dual, 0.0), 0.5 * z @ H @ z + q @ z, S))
    # the most promising active sets first; the exact check decides
    cands.sort(key=lambda t: (t[0] > 1e-9, t[0] > 1e-5, t[1] if t[0] <= 1e-5 else t[0]))
    HF, qF, GF, hF = _F(H), [Fraction(float(v)) for v in q], _F(G), [Fraction(float(v)) for v in h]
    for _, _, S in cands[:max_candidates]:
        rows = [int(keep[i]) for i in S]
        ns = len(rows)
        K = [HF[i] + [GF[r][i] for r in rows] for i in range(nz)]
        K += [GF[r] + [Fraction(0)] * ns for r in rows]
        sol = _frac_solve(K, [-v for v in qF] + [hF[r] for r in rows])
        if sol is None:
            continue
        z, lam = sol[:nz], sol[nz:]
        if any(v < 0 for v in lam):
            continue
        if all(sum(g * zi for g, zi in zip(GF[r], z, strict=True)) <= hF[r] for r in range(nc)):
            full = [Fraction(0)] * nc
            for r, v in zip(rows, lam, strict=True):
                full[r] = v
            return QPAnswer(z, full, tuple(rows))
    # No active set is exactly optimal: the QP is infeasible (a convex QP with a feasible point
    # has an optimum on some linearly independent active set, which the exact check accepts).
    return None


def _bound_rows(lo, hi, nz: int, cols) -> tuple[list, list]:
    """Finite input bounds as rows ``G z <= h`` on the input columns ``cols`` of z."""
    G, h = [], []
    for j, (a, b) in enumerate(zip(lo, hi, strict=True)):
        if math.isfinite(b):
            r = np.zeros(nz)
            r[cols[j]] = 1.0
            G.append(r)
            h.append(b)
        if math.isfinite(a):
            r = np.zeros(nz)
            r[cols[j]] = -1.0
            G.append(r)
            h.append(-a)
    return G, h


@dataclass
class Reference:
    """The exact answer of one Case.

    Attributes:
        feasible: Whether the hard rows and the bounds admit an input (exactly).
        u: The exact optimum (floats) when feasible, else None.
        sigma: The slack of each row at the optimum (zeros without slack).
        violation: With the QP infeasible, the least achievable sum of squared normalised
            violations (cbfkit's least-violating definition); 0 when feasible.
    """

    feasible: bool
    u: np.ndarray | None
    sigma: np.ndarray
    violation: float


def reference(case: Case) -> Reference:
    """The exact answer of ``case`` (hard QP, or the exact l1 problem with slack)."""
    m, nb = case.m, case.nb
    A, c, k, P = case.A, case.c, case.k, case.P
    rho = case.rho if case.rho is not None else np.full(nb, INF)
    soft = np.flatnonzero(np.isfinite(rho))
    ns = soft.size
    nz = m + ns
    # z = (u, sigma_soft): min (u-k)'P(u-k) + rho'sigma
    H = np.zeros((nz, nz))
    H[:m, :m] = 2 * P
    q = np.concatenate([-2 * P @ k, rho[soft]])
    G, h = [], []
    for i in range(nb):
        r = np.zeros(nz)
        r[:m] = -A[i]
        if i in soft:
            r[m + int(np.flatnonzero(soft == i)[0])] = -1.0
        G.append(r)
        h.append(c[i])
    for s in range(ns):
        r = np.zeros(nz)
        r[m + s] = -1.0
        G.append(r)
        h.append(0.0)
    Gb, hb = _bound_rows(case.lo, case.hi, nz, list(range(m)))
    ans = qp_exact(H, q, np.array(G + Gb).reshape(-1, nz), np.array(h + hb))
    hard = np.flatnonzero(~np.isfinite(rho))
    if ans is None:
        return Reference(False, None, np.zeros(nb), least_violation(case, hard)[0])
    u = ans.zf[:m]
    sigma = np.zeros(nb)
    sigma[soft] = ans.zf[m:]
    return Reference(True, u, sigma, 0.0)


def normalised_rows(case: Case, rows=None) -> tuple[np.ndarray, np.ndarray]:
    """The rows ``A_i / n_i``, ``c_i / n_i`` with ``n_i = ||A_i D^-1||`` (cbfkit's metric)."""
    rows = range(case.nb) if rows is None else rows
    D = np.sqrt(np.diag(case.P))
    A, c = case.A[list(rows)], case.c[list(rows)]
    n = np.linalg.norm(A / D, axis=1)
    n = np.where(n == 0, 1.0, n)
    return A / n[:, None], c / n


def violation_of(case: Case, u, rows=None) -> float:
    """``sum_i (max(0, -(A_i u + c_i)) / n_i)^2`` over ``rows``."""
    An, cn = normalised_rows(case, rows)
    return float(np.sum(np.maximum(0.0, -(An @ np.asarray(u, float) + cn)) ** 2))


def violation_rounding(case: Case, u, rows=None) -> float:
    """How far :func:`violation_of` at ``u`` may be from exact by rounding alone: each row's
    value is known to ``8 eps`` of its terms (``|c_i| + sum_j |A_ij u_j|``), which moves its
    squared normalised violation by at most ``2 t_i e_i + e_i^2``."""
    rows = range(case.nb) if rows is None else rows
    An, cn = normalised_rows(case, rows)
    u = np.asarray(u, dtype=float)
    e = 8 * np.finfo(float).eps * (np.abs(cn) + np.abs(An) @ np.abs(u))
    t = np.maximum(0.0, -(An @ u + cn))
    return float(np.sum(2 * t * e + e * e))


def least_violation(case: Case, rows=None) -> tuple[float, np.ndarray]:
    """The least violation within the bounds, and an input achieving it (to 1e-9 relative).

    Solved as ``min ||t||^2 + delta ||D (u - u_c)||^2  s.t.  A_n u + c_n + t >= 0``, bounds,
    exactly; ``delta`` is a tiny weight that makes the problem strictly convex. It raises the
    violation by at most ``delta |D(u - u_c)|^2`` (an upper bound on the least violation, never
    below it), which is large when the centre ``u_c`` is far from the least-violating set (a
    huge nominal): so the centre starts at the nominal clipped to the bounds and is moved to
    each answer in turn, with ``delta`` 1e3 times smaller each time, until that bound is below
    1e-9 of the violation (the solves are exact, so a tiny ``delta`` loses no accuracy). The
    violation returned is the exact ``sum t_i^2`` of the last solve, not the rows evaluated in
    float64 at its input (at a 1e12 input that rounding alone is 1e-6 of the violation).
    """
    m = case.m
    rows = list(range(case.nb)) if rows is None else list(rows)
    An, cn = normalised_rows(case, rows)
    nr = len(rows)
    uc = np.clip(case.k, case.lo, case.hi)
    D = np.sqrt(np.diag(case.P))
    span = np.where(np.isfinite(case.hi - case.lo), case.hi - case.lo, 0.0)
    size = 1.0 + float(np.sum((D * span) ** 2)) + float(np.sum(cn**2))
    delta = 1e-9 / size
    nz = m + nr
    H = np.zeros((nz, nz))
    H[m:, m:] = 2 * np.eye(nr)
    G = np.hstack([-An, -np.eye(nr)])
    Gb, hb = _bound_rows(case.lo, case.hi, nz, list(range(m)))
    G = np.vstack([G, *([np.array(Gb)] if Gb else [])])
    h = np.concatenate([cn, hb])
    for _ in range(12):
        H[:m, :m] = 2 * delta * np.diag(D**2)
        q = np.concatenate([-2 * delta * D**2 * uc, np.zeros(nr)])
        # every candidate: the float defects that order them mean little when delta is tiny
        # beside a wide box (3e-22 beside bounds of 5e5), and the problem is always feasible
        ans = qp_exact(H, q, G, h, max_candidates=None)
        assert ans is not None, "the least-violation problem is always feasible"
        u = ans.zf[:m]
        v = float(sum(t * t for t in ans.z[m:]))  # exact: at a 1e12 input the rows' rounding
        if delta * float(np.sum((D * (u - uc)) ** 2)) <= 1e-9 * v:
            break
        uc, delta = u, delta * 1e-3  # exact arithmetic: a tiny weight costs no accuracy
    return v, u


# --- what a result may and may not be -----------------------------------------------------------


def row_excess(case: Case, u, sigma=None) -> np.ndarray:
    """Violation of each row at ``u`` (relaxed by ``sigma``), in the row's own units:
    ``max(0, -(A_i u + c_i + sigma_i)) / (|c_i| + sum_j |A_ij u_j| + sigma_i)``."""
    u = np.asarray(u, dtype=float)
    s = np.zeros(case.nb) if sigma is None else np.asarray(sigma, dtype=float)
    with np.errstate(all="ignore"):
        r = case.A @ u + case.c + s
        scale = np.abs(case.c) + np.abs(case.A) @ np.abs(u) + np.abs(s)
        out = np.where(r >= 0, 0.0, -r / np.where(scale > 0, scale, 1.0))
    return np.where(np.isfinite(out), out, INF)


def bound_excess(case: Case, u) -> float:
    u = np.asarray(u, dtype=float)
    with np.errstate(all="ignore"):
        lo = np.where(np.isfinite(case.lo), (case.lo - u) / np.maximum(1.0, np.abs(case.lo)), 0)
        hi = np.where(np.isfinite(case.hi), (u - case.hi) / np.maximum(1.0, np.abs(case.hi)), 0)
    return float(max(0.0, lo.max(), hi.max()))


def _row_scale(case: Case) -> float:
    """The distance scale of the rows: 1 + the largest normalised offset |c_i| / n_i."""
    _, cn = normalised_rows(case)
    return 1.0 + float(np.abs(cn).max(initial=0.0))


def _marginal(case: Case, ref: Reference) -> bool:
    """An infeasible QP whose least violation is within the safety tolerance: a solver may
    call it feasible (then its u is judged by the rows' tolerance) or infeasible."""
    return math.sqrt(ref.violation) <= ROW_RTOL * _row_scale(case)


def backward_optimal(case: Case, u, sigma=None) -> bool:
    """Whether ``u`` (with slacks ``sigma``) is the exact optimum of the case's QP with its data
    perturbed by at most :data:`BACKWARD_ULPS` ulps of each term: the backward-stability
    criterion of floating-point QP solvers, for problems whose optimum the float data do not
    fix (a row within one ulp of a multiple of another, or rows whose multipliers' terms are
    1e11 times the cost gradient they balance, can move the exact optimum by O(1)).

    Checked independently of cbfkit, in exact arithmetic: every row holds to the perturbation
    of its terms (``|c_i| + sum_j |A_ij u_j| + sigma_i``), and multipliers exist (found by
    bounded least squares in float, then checked exactly) with ``lambda_i >= 0`` on the rows
    active to that perturbation (``lambda_i = rho_i`` on a row relaxed by a positive slack,
    ``<= rho_i`` on a soft row), the bounds' multipliers of the right sign, and a residual
    ``2 P (u - k) - A^T lambda - mu`` within the perturbation of each column's terms
    (``2 |P| (|u - k| + |k|) + |A|^T lambda``).
    """
    from scipy.optimize import lsq_linear

    tau = BACKWARD_ULPS * np.finfo(float).eps
    u = np.asarray(u, dtype=float)
    m, nb = case.m, case.nb
    rho = case.rho if case.rho is not None else np.full(nb, INF)
    soft = np.isfinite(rho)
    s = np.where(soft, np.zeros(nb) if sigma is None else np.asarray(sigma, float), 0.0)
    if np.any(s < 0) or np.any(u < case.lo) or np.any(u > case.hi):
        return False
    r = case.A @ u + case.c + s
    terms = np.abs(case.c) + np.abs(case.A) @ np.abs(u) + np.abs(s)
    if np.any(r < -tau * terms):
        return False
    act = np.flatnonzero(r <= tau * terms)
    if np.any((s > 0) & (r > tau * terms)):
        return False  # a slack beyond what its row needs costs rho for nothing
    g = 2.0 * case.P @ (u - case.k)
    at_lo, at_hi = u <= case.lo, u >= case.hi
    # unknowns: lambda on the active rows, then mu (>= 0 at lo, <= 0 at hi, free if fixed)
    cols, lob, upb = [], [], []
    for i in act:
        cols.append(case.A[i])
        fixed = soft[i] and s[i] > 0
        lob.append(rho[i] if fixed else 0.0)
        upb.append(rho[i] if fixed else (rho[i] if soft[i] else INF))
    for j in np.flatnonzero(at_lo | at_hi):
        e = np.zeros(m)
        e[j] = 1.0
        cols.append(e)
        lob.append(0.0 if not at_hi[j] else -INF)
        upb.append(0.0 if not at_lo[j] else INF)
    if cols:
        J = np.array(cols).T
        nrm = np.linalg.norm(J, axis=0)
        lb, ub = np.array(lob) * nrm, np.array(upb) * nrm
        free = lb < ub
        x = np.where(free, 0.0, lb)
        if np.any(free):
            # each column's residual over its own tolerance (its terms), so that the residual
            # goes where the data allow it: once unweighted, then weighted by those terms
            w = np.ones(m)
            base = 2.0 * np.abs(case.P) @ (np.abs(u - case.k) + np.abs(case.k))
            for _ in range(2):
                rhs = g - J[:, ~free] @ (x[~free] / nrm[~free])
                sol = lsq_linear(
                    (J[:, free] / nrm[free]) / w[:, None],
                    rhs / w,
                    bounds=(lb[free], ub[free]),
                    method="bvls",
                    tol=1e-15,
                )
                x[free] = sol.x
                w = base + np.abs(J[:, : len(act)]) @ (x[: len(act)] / nrm[: len(act)])
                w = np.maximum(w, 1e-300 + np.max(w, initial=0.0) * 1e-300)
        y = x / nrm
    else:
        J, y = np.zeros((m, 0)), np.zeros(0)
    na = len(act)
    lam, mu = y[:na], y[na:]
    # exact residual and tolerance per column
    F = Fraction
    uk = [F(float(a)) - F(float(b)) for a, b in zip(u, case.k, strict=True)]
    for j in range(m):
        gj = 2 * sum(F(float(case.P[j, q])) * uk[q] for q in range(m))
        res = gj - sum(F(float(case.A[i, j])) * F(float(lam[w])) for w, i in enumerate(act))
        res -= sum(F(float(J[j, na + w])) * F(float(mu[w])) for w in range(len(mu)))
        size = 2 * sum(
            abs(F(float(case.P[j, q]))) * (abs(uk[q]) + abs(F(float(case.k[q])))) for q in range(m)
        )
        size += sum(abs(F(float(case.A[i, j]))) * F(float(lam[w])) for w, i in enumerate(act))
        if abs(res) > F(tau) * size:
            return False
    return True


def backward_infeasible(case: Case) -> bool:
    """Whether the hard rows and the bounds admit no input once the data are perturbed by at
    most :data:`BACKWARD_ULPS` ulps of each term: the criterion for an INFEASIBLE answer to a
    QP that is feasible in exact arithmetic only through a row within an ulp of a multiple of
    another (its only points 1e13 away, where the rows hold by 1e-16 of their terms).

    A Farkas certificate with the perturbation: multipliers ``y >= 0`` and, per column, a
    combination ``a'_j`` within the perturbation ``tau sum_i |A_ij| y_i`` of ``a_j = sum_i
    A_ij y_i``, such that ``y^T c - tau |c|^T y + sum_j max over [lo_j, hi_j] of a'_j u_j < 0``
    (``a'_j = 0`` where the box is unbounded both ways). Found by a linear program on the
    normalised rows (at half the perturbation), then checked in exact arithmetic on the data.
    """
    from scipy.optimize import linprog

    F = Fraction
    eps = float(np.finfo(float).eps)
    tau = BACKWARD_ULPS * eps
    rho = case.rho if case.rho is not None else np.full(case.nb, INF)
    hard = np.flatnonzero(~np.isfinite(rho))
    if not hard.size:
        return False
    D = np.sqrt(np.diag(case.P))
    n = np.linalg.norm(case.A[hard] / D, axis=1)
    n = np.where(n == 0, 1.0, n)
    An, cn = case.A[hard] / n[:, None], case.c[hard] / n
    nh, m = An.shape
    lo, hi = case.lo, case.hi
    # variables (y, a', z): minimise y^T c - tau |c|^T y + sum z, z_j >= a'_j at both bounds
    obj = np.concatenate([cn - 0.5 * tau * np.abs(cn), np.zeros(m), np.ones(m)])
    rows, rhs = [], []
    bnd = [(0, None)] * nh
    abnd, zbnd = [], []
    for j in range(m):
        for sgn in (1.0, -1.0):  # |a'_j - a_j| <= tau/2 s_j
            r = np.zeros(nh + 2 * m)
            r[:nh] = -sgn * An[:, j] - 0.5 * tau * np.abs(An[:, j])
            r[nh + j] = sgn
            rows.append(r)
            rhs.append(0.0)
        for side in (lo[j], hi[j]):
            if math.isfinite(side):
                r = np.zeros(nh + 2 * m)
                r[nh + j], r[nh + m + j] = side, -1.0
                rows.append(r)
                rhs.append(0.0)
        abnd.append((0 if math.isinf(lo[j]) else None, 0 if math.isinf(hi[j]) else None))
        zbnd.append((0, 0) if math.isinf(lo[j]) and math.isinf(hi[j]) else (None, None))
    eq = np.concatenate([np.ones(nh), np.zeros(2 * m)])[None, :]
    sol = linprog(
        obj,
        A_ub=np.array(rows),
        b_ub=rhs,
        A_eq=eq,
        b_eq=[1.0],
        bounds=bnd + abnd + zbnd,
        method="highs",
    )
    if sol.status != 0 or not sol.fun < 0:
        return False
    # the exact check, on the data as given
    y = [F(float(max(v, 0.0) / ni)) for v, ni in zip(sol.x[:nh], n, strict=True)]
    ap = [F(float(v)) for v in sol.x[nh : nh + m]]
    T = F(tau)
    A = [[F(float(v)) for v in case.A[i]] for i in hard]
    c = [F(float(case.c[i])) for i in hard]
    total = sum(yi * ci - T * yi * abs(ci) for yi, ci in zip(y, c, strict=True))
    for j in range(m):
        a = sum(y[i] * A[i][j] for i in range(nh))
        if abs(ap[j] - a) > T * sum(y[i] * abs(A[i][j]) for i in range(nh)):
            return False
        if ap[j] == 0:
            continue
        side = hi[j] if ap[j] > 0 else lo[j]
        if not math.isfinite(side):
            return False
        total += ap[j] * F(float(side))
    return total < 0


def problems(case: Case, res, ref: Reference | None = None) -> list[str]:
    """What is wrong with ``res`` (a FilterResult) for ``case``; [] when it is right.

    The rules: every ``u`` is finite and within the bounds; NOMINAL is ``u == k`` exactly at a
    ``k`` that satisfies every row; NOMINAL/FILTERED/RELAXED inputs satisfy every hard row in its
    own units (soft rows up to their reported slack) and equal the exact optimum to 1e-6 (plus
    8 ulps of |k|, see U_RTOL) or are backward optimal (:func:`backward_optimal`: the float
    data do not fix the optimum); an infeasible QP gets no such status unless its answer is
    backward optimal (infeasible only by 32 ulps of the terms there); a feasible QP is never
    INFEASIBLE or FAILED; an INFEASIBLE answer is least-violating and says why.
    """
    ref = reference(case) if ref is None else ref
    out: list[str] = []
    u = np.asarray(res.u, dtype=float)
    st = res.status
    tag = f"status {st}, u = {u.tolist()}"
    if u.shape != (case.m,) or not np.all(np.isfinite(u)):
        return [f"{tag}: u is not {case.m} finite numbers"]
    if bound_excess(case, u) > 1e-9:
        out.append(f"{tag}: outside the bounds {case.lo.tolist()} .. {case.hi.tolist()}")
    rho = case.rho if case.rho is not None else np.full(case.nb, INF)
    hard = ~np.isfinite(rho)
    sigma = np.asarray(res.slack, dtype=float) if case.rho is not None else np.zeros(case.nb)
    if st in OK:
        ex = row_excess(case, u, np.where(hard, 0.0, sigma))
        if ex.max(initial=0.0) > ROW_RTOL:
            i = int(np.argmax(ex))
            out.append(
                f"{tag}: UNSAFE, row {i} violated by {ex[i]:.3g} of its own scale "
                f"(A_i u + c_i = {float(case.A[i] @ u + case.c[i]):.6g})"
            )
        # an infeasible QP whose contradiction is within 32 ulps of the terms at u (rows s <= -2/3
        # and s >= -2/3 + 1.4e-6 at u ~ 2.5e8 along their null space, the nominal's
        # projection): the answer is the exact optimum of the data perturbed by 32 ulps
        if not ref.feasible and not _marginal(case, ref) and not backward_optimal(case, u, sigma):
            out.append(f"{tag}: the QP is infeasible (least violation {ref.violation:.3g})")
    if st is Status.NOMINAL and not np.array_equal(u, case.k):
        out.append(f"{tag}: NOMINAL but u != k = {case.k.tolist()}")
    if st in (Status.NOMINAL, Status.FILTERED) and np.any(sigma > 0):
        out.append(f"{tag}: slack {sigma.tolist()} reported without RELAXED")
    if ref.feasible and st in OK:
        assert ref.u is not None
        err = float(np.abs(u - ref.u).max())
        # the optimum moves by up to |dk| when k moves by dk (a projection is non-expansive),
        # so a nominal stored in float64 fixes u* only to a few ulps of |k|: 1e12 -> 1e-4
        data = 8.0 * np.finfo(float).eps * float(np.abs(case.k).max(initial=0.0))
        if err > U_RTOL * max(1.0, float(np.abs(ref.u).max())) + data and not backward_optimal(
            case, u, sigma
        ):
            out.append(f"{tag}: not optimal, exact u* = {ref.u.tolist()} (error {err:.3g})")
        if case.rho is not None:
            s_err = np.abs(sigma - ref.sigma)
            s_scale = np.abs(case.c) + np.abs(case.A) @ np.abs(ref.u) + 1.0
            # a slack follows its row at u: the nominal's own precision (data, above) in u
            # moves it by |A_i| times that
            if np.any(s_err > U_RTOL * s_scale + np.abs(case.A).sum(axis=1) * data):
                out.append(f"{tag}: slack {sigma.tolist()}, exact {ref.sigma.tolist()}")
            relaxed = bool(np.any(ref.sigma > 1e-9 * s_scale))
            if relaxed and st is not Status.RELAXED:
                out.append(f"{tag}: the exact answer uses slack {ref.sigma.tolist()}")
    if ref.feasible and (
        st is Status.FAILED or (st is Status.INFEASIBLE and not backward_infeasible(case))
    ):
        out.append(f"{tag}: the QP is feasible (exact u* = {ref.u.tolist()})")  # type: ignore[union-attr]
    if st in (Status.INFEASIBLE, Status.FAILED) and getattr(res, "message", None) == "":
        out.append(f"{tag}: no reason given for {st}")
    if st is Status.FAILED and not ref.feasible:
        out.append(f"{tag}: FAILED on an infeasible QP (should be INFEASIBLE, certified)")
    if st is Status.INFEASIBLE and not ref.feasible:
        rows = np.flatnonzero(hard)
        v = violation_of(case, u, rows)
        slack = (ROW_RTOL * _row_scale(case)) ** 2 + violation_rounding(case, u, rows)
        if v > ref.violation * (1 + 1e-6) + slack:
            out.append(f"{tag}: not least-violating: violation {v:.6g}, least {ref.violation:.6g}")
    return out


def solve_case(case: Case, solver: str, **kw):
    """``flt.solve`` of ``case`` on ``solver`` (a cached rows filter, on_infeasible='status')."""
    return case.filter(solver, **kw).solve(case.state())


# --- fault injection at the native library level -----------------------------------------------
#
# Each native solver is replaced, at the library level, by a proxy of the real object whose
# ``solve`` runs the real solver and then corrupts what it returns. The table NATIVE_FAULTS is the
# one place that knows which native calls the backends make: if a backend changes the calls it
# uses, update its entry here.

#: Corruptions of a solved answer's primal ``x`` (the status still says solved).
X_FAULTS = ("nan", "short", "long", "scaled", "stale", "zeros")
#: Other faults: the native call raises; a solved QP reported infeasible; an unsolved one
#: reported solved (with a zero ``x``); a slow call (for time limits).
OTHER_FAULTS = ("raise", "claims_infeasible", "claims_solved")
FAULTS = (*X_FAULTS, *OTHER_FAULTS)


class InjectedFault(RuntimeError):
    """The exception a native solver raises under fault ``"raise"``."""


class _Over:
    """``base``'s attributes, except those given (a read-only view of a native result)."""

    def __init__(self, base, **over):
        self.__dict__["_base"] = base
        self.__dict__.update(over)

    def __getattr__(self, name):
        return getattr(self.__dict__["_base"], name)

    def __str__(self) -> str:
        return str(self.__dict__["_base"])


class _Fault:
    """One injected fault: its mode, an optional delay [s], and the last solved x (for stale)."""

    def __init__(self, mode: str, delay: float = 0.0):
        if mode not in (*FAULTS, "slow"):
            raise ValueError(f"unknown fault {mode!r}; choose from {(*FAULTS, 'slow')}")
        self.mode, self.delay, self.prev, self.calls = mode, delay, None, 0

    def before(self) -> None:
        import time

        self.calls += 1
        if self.delay:
            time.sleep(self.delay)
        if self.mode == "raise":
            raise InjectedFault("injected native solver failure")

    def x(self, x):
        """The corrupted primal of a solved answer (same container type as numpy arrays)."""
        x = np.array(x, dtype=float, copy=True).ravel()
        mode = self.mode
        if mode == "nan":
            return np.full_like(x, np.nan)
        if mode == "short":
            return x[:-1]
        if mode == "long":
            return np.concatenate([x, [0.0]])
        if mode == "scaled":
            return 1.5 * x
        if mode in ("zeros", "claims_solved"):
            return np.zeros_like(x)
        if mode == "stale":
            prev, self.prev = self.prev, x.copy()
            return x if prev is None or prev.shape != x.shape else prev
        return x


class _Proxy:
    """A native solver object whose ``solve`` goes through ``hook(real, fault, args, kw)``;
    attribute reads may be redirected by ``view(real, name, fault, state)``."""

    def __init__(self, real, fault: _Fault, hook, view=None):
        d = self.__dict__
        d["_real"], d["_fault"], d["_hook"], d["_view"], d["_state"] = real, fault, hook, view, {}

    def solve(self, *args, **kw):
        d = self.__dict__
        return d["_hook"](d["_real"], d["_fault"], d["_state"], args, kw)

    def __getattr__(self, name):
        d = self.__dict__
        if d["_view"] is not None:
            hit = d["_view"](d["_real"], name, d["_fault"], d["_state"])
            if hit is not None:
                return hit
        return getattr(d["_real"], name)

    def __setattr__(self, name, value):
        setattr(self.__dict__["_real"], name, value)


# daqp: Model().setup(...) / update(...) then solve() -> (x, fval, flag, info); flag 1 = solved.
def _daqp_solve(real, fault, state, args, kw):
    fault.before()
    x, fval, flag, info = real.solve(*args, **kw)
    if fault.mode in X_FAULTS and flag == 1:
        x = fault.x(x)
    elif fault.mode == "claims_infeasible" and flag == 1:
        flag = -1
    elif fault.mode == "claims_solved":
        x, flag = fault.x(x), 1
    return x, fval, flag, info


# osqp: OSQP(...).setup(...); the backend calls the pybind object ``_solver`` directly
# (solve(); .solution.x/.y; .info.status_val, 1 = solved, 3 = primal infeasible) or the
# interface's solve(raise_error=False) -> result with .x, .y, .info.
def _osqp_override(fault, sol, info):
    solved = int(info.status_val) == 1
    if fault.mode in X_FAULTS and solved:
        return _Over(sol, x=fault.x(sol.x)), info
    if fault.mode == "claims_infeasible" and solved:
        return sol, _Over(info, status_val=3, status="primal infeasible")
    if fault.mode == "claims_solved":
        return _Over(sol, x=fault.x(sol.x)), _Over(info, status_val=1, status="solved")
    return sol, info


def _osqp_fast_solve(real, fault, state, args, kw):
    fault.before()
    out = real.solve(*args, **kw)
    state["solution"], state["info"] = _osqp_override(fault, real.solution, real.info)
    return out


def _osqp_fast_view(real, name, fault, state):
    return state.get(name) if name in ("solution", "info") else None


def _osqp_solve(real, fault, state, args, kw):
    fault.before()
    res = real.solve(*args, **kw)
    sol, info = _osqp_override(fault, res, res.info)
    return _Over(sol, info=info) if (sol is not res or info is not res.info) else res


def _osqp_view(real, name, fault, state):
    if name == "_solver":
        fast = getattr(real, "_solver", None)
        if fast is None:
            return None
        if state.get("fast_real") is not fast:  # a new native workspace after setup()
            state["fast_real"] = fast
            state["fast"] = _Proxy(fast, fault, _osqp_fast_solve, _osqp_fast_view)
        return state["fast"]
    return None


# clarabel: DefaultSolver(...).solve() -> solution with .x, .z, .s, .status ("Solved").
def _clarabel_solve(real, fault, state, args, kw):
    fault.before()
    sol = real.solve(*args, **kw)
    solved = str(sol.status) == "Solved"
    if fault.mode in X_FAULTS and solved:
        return _Over(sol, x=list(fault.x(sol.x)))
    if fault.mode == "claims_infeasible" and solved:
        return _Over(sol, status="PrimalInfeasible")
    if fault.mode == "claims_solved":
        return _Over(sol, x=list(fault.x(sol.x)), status="Solved")
    return sol


# proxsuite: proxqp.dense.QP(...).init/update; solve(); .results.x/.z, .results.info.status.
def _proxqp_solve(real, fault, state, args, kw):
    from proxsuite import proxqp

    fault.before()
    out = real.solve(*args, **kw)
    res = real.results
    S = proxqp.QPSolverOutput
    solved = res.info.status == S.PROXQP_SOLVED
    state.pop("results", None)
    if fault.mode in X_FAULTS and solved:
        state["results"] = _Over(res, x=fault.x(res.x))
    elif fault.mode == "claims_infeasible" and solved:
        state["results"] = _Over(res, info=_Over(res.info, status=S.PROXQP_PRIMAL_INFEASIBLE))
    elif fault.mode == "claims_solved":
        state["results"] = _Over(
            res, x=fault.x(res.x), info=_Over(res.info, status=S.PROXQP_SOLVED)
        )
    return out


def _proxqp_view(real, name, fault, state):
    return state.get("results") if name == "results" else None


# piqp: DenseSolver().setup/update; solve() -> Status; .result.x/.z_u, .result.info.
def _piqp_solve(real, fault, state, args, kw):
    import piqp

    fault.before()
    status = real.solve(*args, **kw)
    res = real.result
    solved = status == piqp.Status.PIQP_SOLVED
    state.pop("result", None)
    if fault.mode in X_FAULTS and solved:
        state["result"] = _Over(res, x=fault.x(res.x))
    elif fault.mode == "claims_infeasible" and solved:
        return piqp.Status.PIQP_PRIMAL_INFEASIBLE
    elif fault.mode == "claims_solved":
        state["result"] = _Over(res, x=fault.x(res.x))
        return piqp.Status.PIQP_SOLVED
    return status


def _piqp_view(real, name, fault, state):
    return state.get("result") if name == "result" else None


# quadprog (the generic qpsolvers path): qpsolvers.solvers.quadprog_.solve_qp(...) -> (x, obj,
# xu, iterations, lagrangian, iact); "no solution" is a ValueError.
def _quadprog_call(real, fault, state, args, kw):
    fault.before()
    try:
        x, obj, xu, it, lag, iact = real(*args, **kw)
    except ValueError:
        if fault.mode != "claims_solved":
            raise
        n = np.shape(args[0])[0]
        ncon = np.shape(args[2])[1]
        return np.zeros(n), 0.0, np.zeros(n), np.zeros(2), np.zeros(ncon), np.zeros(0, int)
    if fault.mode in X_FAULTS or fault.mode == "claims_solved":
        x = fault.x(x)
    elif fault.mode == "claims_infeasible":
        raise ValueError("constraints are inconsistent, no solution")
    return x, obj, xu, it, lag, iact


#: backend name -> (module to patch, attribute of the native class, solve hook, attribute view).
NATIVE_FAULTS = {
    "daqp": ("daqp", "Model", _daqp_solve, None),
    "osqp": ("osqp", "OSQP", _osqp_solve, _osqp_view),
    "clarabel": ("clarabel", "DefaultSolver", _clarabel_solve, None),
    "proxqp": ("proxsuite.proxqp.dense", "QP", _proxqp_solve, _proxqp_view),
    "piqp": ("piqp", "DenseSolver", _piqp_solve, _piqp_view),
}
#: Generic (qpsolvers) backends whose native call is a function.
FUNCTION_FAULTS = {
    "quadprog": ("qpsolvers.solvers.quadprog_", "solve_qp", _quadprog_call),
}


def inject(monkeypatch, backend: str, mode: str, delay: float = 0.0) -> _Fault:
    """Make every native solver object of ``backend`` created from now on faulty.

    Build the filter *after* calling this (the backends create their native objects at
    construction). Returns the fault (``.calls`` counts the native solves).
    """
    import importlib

    if backend in FUNCTION_FAULTS:
        modname, attr, call = FUNCTION_FAULTS[backend]
        mod = importlib.import_module(modname)
        real_fn = getattr(mod, attr)
        fn_fault = _Fault(mode, delay)

        def patched(*args, **kw):
            return call(real_fn, fn_fault, {}, args, kw)

        monkeypatch.setattr(mod, attr, patched)
        _cached_filter.cache_clear()
        return fn_fault
    modname, attr, hook, view = NATIVE_FAULTS[backend]
    top, *rest = modname.split(".")
    mod = importlib.import_module(top)
    for part in rest:  # proxsuite's submodules are attributes of extension modules
        mod = getattr(mod, part)
    real_cls = getattr(mod, attr)
    fault = _Fault(mode, delay)

    def factory(*args, **kw):
        return _Proxy(real_cls(*args, **kw), fault, hook, view)

    monkeypatch.setattr(mod, attr, factory)
    _cached_filter.cache_clear()
    return fault


def fault_problems(case: Case, res, ref: Reference | None = None) -> list[str]:
    """Under an injected fault, the result is right (:func:`problems` finds nothing) or says it
    is not (FAILED or INFEASIBLE, with a finite input within the bounds); [] when acceptable."""
    if res.status in OK:
        return problems(case, res, ref)
    u = np.asarray(res.u, dtype=float)
    if u.shape != (case.m,) or not np.all(np.isfinite(u)) or bound_excess(case, u) > 1e-9:
        return [f"status {res.status}: u = {u.tolist()} is not a finite input within the bounds"]
    if getattr(res, "message", None) == "":
        return [f"status {res.status}: no reason given"]
    return []


@contextlib.contextmanager
def alarm(seconds: int, what: str = "a test"):
    """Fail with TimeoutError, instead of hanging, if the block runs over ``seconds`` [s] (a
    native call that never returns). Unix only; a no-op where SIGALRM does not exist."""
    if not hasattr(signal, "SIGALRM"):
        yield
        return

    def expired(signum, frame):
        raise TimeoutError(f"{what} ran over {seconds} s (a hung native call?)")

    old = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def faulty_filter(monkeypatch, case: Case, backend: str, mode: str, delay: float = 0.0, **kw):
    """``(filter, fault)``: a new rows filter for ``case`` whose native solver is faulty from
    its first step on. Classes are patched before the filter is built (the backends create
    their native objects then); functions after it (so a construction-time probe of the
    backend, if any, sees the real solver)."""
    if backend in FUNCTION_FAULTS:
        flt = case.build(backend, **kw)
        return flt, inject(monkeypatch, backend, mode, delay)
    fault = inject(monkeypatch, backend, mode, delay)
    return case.build(backend, **kw), fault
