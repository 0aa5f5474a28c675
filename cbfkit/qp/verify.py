"""Verification of every QP answer in the rows' own units: feasibility and optimality.

The filter's QP at one state, in the units the rows were derived in (variables ``v = (u, a)``:
the inputs and the auxiliary columns, e.g. l1 slacks)::

    min  (u - k)^T P (u - k) + sum_j (W_j a_j^2 + r_j a_j)
    s.t. A u + E a + c >= 0          (nr rows: barrier rows and any other row block)
         lb <= u <= ub,  a >= a_lo

A backend's answer is only a *starting point* here. :func:`certify` reads its active set,
solves the equality-constrained KKT system on that set exactly (an active-set polish), and
accepts the point only when

- every row holds to ``FEAS_RTOL`` of its own terms, ``A_i u + E_i a + c_i >=
  -FEAS_RTOL (|c_i| + sum_j |M_ij v_j|)`` (``M = [A E]``), and the bounds hold exactly, and
- every multiplier of the active set is non-negative to ``DUAL_RTOL`` of the terms of its own
  stationarity equations (a bound's: ``|Q_j| |v| + |f_j| + |M_Wj|^T |lam|``; a row's: the
  largest of those of the free variables it moves), never of another variable's gradient: a
  bound under a pull of 4e11 (whitened) must not hide a wrong-signed 1e-3 on another input;
  where the active constraints are linearly dependent (more than the point needs), some
  non-negative multipliers must balance the gradient to ``STAT_RTOL`` of each variable's
  own terms (NNLS).

These are the KKT conditions of a convex QP, so the point is its optimum. Of two points that
pass (the polished one and the candidate it came from), the one with the smaller KKT defect
is kept. A wrong active set
(a scaled, stale or inaccurate answer) is repaired by adding the most violated row or dropping
the most negative multiplier, a few times; from a feasible candidate (e.g. the least-violating
point, which satisfies the relaxed rows of the least-violation phase) the repair is a primal
active-set method, whose every step stays feasible. Of linearly dependent rows in the working
set (parallel rows with other offsets, a thin slab) only one can be held: the row that blocks a
step, or is the most violated, is imposed in place of the one it depends on, and the others
stay in the step's ratio test. A start feasible only relative to far terms (a row violated by 3
in terms of 5e9) can leave a row violated once the iterate is small: the iteration then looks
for a feasible point again, and a search that stalls (rows that contradict given the bounds
held so far) restarts once, as a primal method, from the exact least-violating point
(:func:`least_violation_lsq`, feasible whenever the QP is), so the result does not depend on
where the candidate came from. Each equality solve is centred on the
current iterate and, when the step is much longer than the answer (from the unconstrained
optimum of a huge nominal), refined centred on the answer (up to three times), so no digit of
a small answer is lost to a far centre. If the repair does not converge, :func:`certify`
returns None and the caller tries the next solver of its chain. No tolerance here is relative
to the size of the correction or of any other row, so a huge nominal input or a row in 1e7
units cannot loosen the test of another row.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .canonical import Canonical

__all__ = [
    "ACTIVE_RTOL",
    "DUAL_RTOL",
    "FEAS_RTOL",
    "KKT",
    "ROUND_RTOL",
    "STAT_RTOL",
    "Certified",
    "farkas_margin",
    "infeasibility_certified",
    "least_violation_lsq",
    "row_scale",
    "rows_hold",
]

#: A row holds when its residual is >= -FEAS_RTOL times the size of its own terms.
FEAS_RTOL = 1e-9
#: A multiplier is non-negative when >= -DUAL_RTOL times the terms of its own stationarity
#: equations (:meth:`KKT._scaled_multipliers`).
DUAL_RTOL = 2e-15
#: A stationarity equation holds (at a degenerate point, by NNLS) when its residual is within
#: STAT_RTOL of its own terms. Both tolerances are 9 ulps: a multiplier wrong by d of its terms
#: moves the optimum by about ``2 d |k|`` (a nominal ``k``), so 1e-13 let a vertex 0.11 from the
#: optimum pass under ``|k| = 2e12``, where the data fix the optimum only to a few ulps of
#: ``|k|``.
STAT_RTOL = 2e-15
#: A backend answer's row is read as active within this fraction of the row's terms.
ACTIVE_RTOL = 1e-6
#: A row below zero by more than this fraction of its terms is violated beyond the rounding of
#: an exact solve (32 ulps): a verified answer with such a row is only feasible to FEAS_RTOL,
#: and the pipeline asks the least-violation phase whether the rows contradict. (At 450 ulps,
#: rows s <= -1.001 and s >= -1 under a nominal of 8e10 came back FILTERED on every backend:
#: at u ~ 7e9 the 0.003 contradiction is 5e-14 of the terms, and 30 times their rounding.)
ROUND_RTOL = 32 * 2.220446049250313e-16
_EPS = ROUND_RTOL / 32  # float64's machine epsilon


def row_scale(M: np.ndarray, c: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The size of each row's own terms at ``v``: ``|c_i| + sum_j |M_ij v_j|``."""
    return np.abs(c) + np.abs(M) @ np.abs(v)


def rows_hold(A: np.ndarray, E: np.ndarray, c: np.ndarray, v: np.ndarray, rtol: float) -> bool:
    """Whether every row ``A_i u + E_i a + c_i`` (``v = (u, a)``) is ``>= -rtol`` times its
    own terms (:func:`cbfkit.qp.kernels.rows_hold`; numba is imported with the first QP
    filter, not with cbfkit)."""
    from . import kernels

    return bool(kernels.rows_hold(A, E, c, v, rtol))


@dataclass(slots=True, eq=False)
class Certified:
    """A verified optimum: ``v`` (inputs then auxiliary columns) and its active constraints.

    Attributes:
        v: The optimum, shape (nv,).
        active: The active constraints, sorted, in the encoding of
            :attr:`cbfkit.qp.result.QPResult.active`: ``i < nr`` row i, ``nr + j`` input j at
            its lower bound, ``nr + m + j`` at its upper bound.
        iterations: Active-set changes the polish needed (0: the backend's set was right).
    """

    v: np.ndarray
    active: tuple[int, ...]
    iterations: int


class KKT:
    """The certificate of one filter's QP: fixed data built once, :meth:`certify` per step.

    Args:
        P: The input weight, shape (m, m), symmetric positive definite.
        lb: Lower input bounds, shape (m,) (``-inf`` allowed).
        ub: Upper input bounds, shape (m,) (``inf`` allowed).
        E: Coefficients of the auxiliary columns in the rows, shape (nr, na).
        weight: Quadratic weights ``W`` of the auxiliary columns, shape (na,), >= 0.
        cost: Linear costs ``r`` of the auxiliary columns, shape (na,).
        lower: Lower bounds of the auxiliary columns, shape (na,) (``-inf`` allowed).
    """

    def __init__(
        self,
        P: np.ndarray,
        lb: np.ndarray,
        ub: np.ndarray,
        E: np.ndarray,
        weight: np.ndarray,
        cost: np.ndarray,
        lower: np.ndarray,
    ) -> None:
        from . import kernels  # numba is imported with the first QP filter, not with cbfkit

        self._kernels = kernels
        m, na = P.shape[0], weight.shape[0]
        self.m, self.na, self.nv, self.nr = m, na, m + na, E.shape[0]
        nv = self.nv
        self.P2 = 2.0 * P
        self.Q = np.zeros((nv, nv))
        self.Q[:m, :m] = self.P2
        self.Q[m:, m:] = np.diag(2.0 * weight)
        dq = np.diag(self.Q)
        self.S = np.where(dq > 0.0, 1.0 / np.sqrt(np.where(dq > 0.0, dq, 1.0)), 1.0)
        self.f = np.zeros(nv)
        self.f[m:] = cost
        self.lo = np.concatenate([lb, lower])
        self.hi = np.concatenate([ub, np.full(na, np.inf)])
        self.M = np.zeros((self.nr, nv))
        self.M[:, m:] = E
        self.maxit = 2 * (self.nr + nv) + 4
        # a zero-weight column (an l1 slack) is determined only through its rows: when none of
        # them is active it sits at its lower bound (or the KKT system would be singular)
        self._linear = [
            (m + j, tuple(int(i) for i in np.flatnonzero(E[:, j])))
            for j in range(na)
            if weight[j] == 0.0 and np.isfinite(lower[j])
        ]
        # of those, the columns that only ever relax their rows (an l1 slack): raised to what
        # their rows need, any start meets them
        self._relaxing = [(j, rows) for j, rows in self._linear if np.all(E[list(rows), j - m] > 0)]
        self._dims = np.array([m, self.nr, na], dtype=np.int64)
        self._kc = kernels.pack(
            kernels.KKT_CONST,
            m,
            self.nr,
            na,
            {
                "Q": self.Q,
                "S": self.S,
                "cost": cost,
                "lo": self.lo,
                "hi": self.hi,
                "E": E,
                # the compiled step judges every multiplier against one tolerance (a fraction
                # of the largest whitened gradient entry), which a huge pull on one variable
                # makes large enough to pass another's wrong bound: it accepts only
                # multipliers >= 0 exactly, and leaves the rest to the general iteration,
                # which judges each against its own terms (_scaled_multipliers)
                "tols": [ACTIVE_RTOL, FEAS_RTOL, 0.0],
            },
        )
        self._act = np.zeros(self.nr + m, dtype=np.int64)

    def certify(
        self, k: np.ndarray, A: np.ndarray, c: np.ndarray, v0: np.ndarray
    ) -> Certified | None:
        """The verified optimum reached from the candidate ``v0``, or None.

        Args:
            k: Nominal input, shape (m,).
            A: Input coefficients of the rows, shape (nr, m).
            c: Row offsets, shape (nr,).
            v0: Candidate (inputs then auxiliary columns), shape (nv,); any finite values.

        Returns:
            The certified optimum, or None when the active-set repair did not converge (or the
            KKT systems were singular): the caller must not use ``v0`` then.
        """
        m = self.m
        # the common step, compiled: one exact solve on the candidate's active set and the
        # KKT check; anything not clean goes on to the general iteration below
        v = np.empty(self.nv)
        count = self._kernels.certify_fast(k, A, c, v0, self._kc, self._dims, v, self._act)
        if count >= 0:
            return Certified(v, tuple(self._act[:count].tolist()), 0)
        if count == self._kernels.NONFINITE:
            return None
        M, f, lo, hi = self.M, self.f, self.lo, self.hi
        M[:, :m] = A
        f[:m] = -self.P2 @ k
        v = self._lift(np.minimum(np.maximum(v0, lo), hi), c)
        W, Bl, Bu, feasible = self._working_set(v, c)
        v_in = v.copy()
        # feasible: the iteration is a primal active-set method (every step stays feasible,
        # so it cannot wander off); else it first looks for a feasible point by adding the
        # most violated constraint. The row ``lead`` must be imposed at the next solve (it
        # just blocked a step, or is the worst violated): when it is parallel to (or a
        # combination of) rows of W, it replaces one of them instead of being dropped as
        # dependent. A row that needs replacing twice means the search for a feasible point
        # is stalled (rows that contradict given the bounds held so far): it restarts once
        # from the exact least-violating point (:func:`least_violation_lsq`), feasible when
        # the QP is, as a primal method
        lead = -1
        swapped: set[int] = set()
        restarted = False
        for it in range(self.maxit):
            # a zero-weight column none of whose rows is in the working set is pinned at its
            # lower bound for this solve only: once one of its rows enters, the row sets it
            pins = [j for j in self.pinned(W) if j not in Bl and j not in Bu]
            sol = self._solve_eq(c, W, Bl + pins, Bu, v, lead)
            if sol is None:
                return self._candidate(v_in, c)
            v_eq, lam, g, imp = sol
            pins += [j for j in self.pinned(imp) if j not in Bl and j not in Bu and j not in pins]
            lead = -1
            if feasible:
                # a primal active-set step: move toward v_eq as far as feasibility allows
                p = v_eq - v
                if np.all(np.abs(p) <= 4.0 * _EPS * np.abs(v)):
                    # a step within the iterate's rounding is no step: a row it "moves" (the
                    # duplicate of an imposed row, at its boundary) would block it at alpha = 0,
                    # and the duplicates would swap in the working set without end
                    v_eq, p = v.copy(), np.zeros_like(p)
                Mp = M @ p
                r = M @ v + c
                alpha, block = 1.0, None
                # a step length that overflows to inf never blocks: the warning is noise
                with np.errstate(over="ignore"):
                    # a row the step moves only by rounding (a duplicate of an imposed row) does
                    # not block it: at its boundary it would block every step at alpha = 0
                    for i in np.flatnonzero(Mp < -1e-12 * (np.abs(M) @ np.abs(p))):
                        if i in imp:  # a row of W dropped as dependent is not held: it may block
                            continue
                        a_i = max(r[i], 0.0) / -Mp[i]
                        if a_i < alpha:
                            alpha, block = a_i, ("row", int(i))
                    for j in np.flatnonzero(p != 0.0):
                        if j in Bl or j in Bu:
                            continue
                        if p[j] < 0.0 and np.isfinite(lo[j]):
                            a_j = max(v[j] - lo[j], 0.0) / -p[j]
                            if a_j < alpha:
                                alpha, block = a_j, ("lo", int(j))
                        elif p[j] > 0.0 and np.isfinite(hi[j]):
                            a_j = max(hi[j] - v[j], 0.0) / p[j]
                            if a_j < alpha:
                                alpha, block = a_j, ("hi", int(j))
                if block is not None:
                    v = v + alpha * p
                    kind, idx = block
                    if kind == "row":
                        if idx not in W:
                            W.append(idx)
                        lead = idx
                    elif kind == "lo":
                        v[idx] = lo[idx]
                        Bl.append(idx)
                    else:
                        v[idx] = hi[idx]
                        Bu.append(idx)
                    continue
                v = v_eq
            else:
                v = v_eq
                vio_row, worst, vio_lo, jl, vio_hi, ju = self._worst(v, c)
                if vio_row > FEAS_RTOL and worst in imp and vio_row >= max(vio_lo, vio_hi):
                    # a row the solve imposed is left violated: the rounding of a step from a
                    # far centre (a row through the origin is violated by any negative
                    # rounding). The same set solved centred on the origin is exact there
                    sol0 = self._solve_eq(c, W, Bl + pins, Bu, np.zeros(self.nv))
                    if sol0 is not None:
                        w0 = self._worst(sol0[0], c)
                        if max(w0[0], w0[2], w0[4]) <= FEAS_RTOL:
                            v_eq, lam, g, imp = sol0
                            v = v_eq
                            vio_row, worst, vio_lo, jl, vio_hi, ju = w0
                if max(vio_row, vio_lo, vio_hi) > FEAS_RTOL:
                    stalled = vio_row >= max(vio_lo, vio_hi) and worst in swapped
                    if (stalled or it >= self.nr + self.nv) and not restarted:
                        restarted = True
                        vf = self._feasible_point(c)
                        if vf is None:
                            return self._candidate(v_in, c)
                        v = vf
                        W, Bl, Bu, feasible = self._working_set(v, c)
                        continue
                    if vio_row >= max(vio_lo, vio_hi):
                        if worst not in W:
                            W.append(worst)
                        elif worst not in imp:
                            swapped.add(worst)
                        lead = worst  # imposed next, even if W holds a row it depends on
                        fixed = Bl + Bu
                        if len(fixed) == self.nv:  # nothing free to move: release one variable
                            jr = max(fixed, key=lambda i: abs(M[worst, i]))
                            (Bl if jr in Bl else Bu).remove(jr)
                    elif vio_lo >= vio_hi:
                        Bl.append(jl)
                    else:
                        Bu.append(ju)
                    continue
                feasible = True
            # at a stationary point of the working set: the multipliers, in gradient units
            r = M @ v + c
            sc = row_scale(M, c, v)
            if float(np.min(r / np.maximum(sc, 1e-300), initial=0.0)) < -FEAS_RTOL:
                # a primal step left a row violated: the start was feasible only relative to
                # its far terms (a row violated by 3 in terms of 5e9 is violated beyond rounding
                # once the iterate is O(1)), or a dependent row was not held. The iteration goes
                # on from here by adding the most violated constraint
                feasible = False
                continue
            # each multiplier against the rounding of its own stationarity equations (not
            # the largest gradient entry: a bound pulled by 6e14 hid a wrong-signed 1e-3)
            held = Bl + pins + Bu
            cand = self._scaled_multipliers(v, W, lam, g, Bl + pins, Bu)
            neg = min(cand, default=(0.0, "", -1))
            if neg[0] < -1.0 and self._degenerate(W, lam, held):
                # a degenerate point (more active constraints than it needs) has many
                # multipliers: ask whether any non-negative ones exist before moving
                if self._nnls_ok(v, r, sc, g + (M[W].T @ lam if W else 0.0)):
                    neg = (0.0, "", -1)
            if neg[0] < -1.0:
                if neg[1] == "lo" and neg[2] in pins:
                    return self._candidate(v_in, c)  # a column whose cost falls without end
                if neg[1] == "row":
                    del W[neg[2]]
                elif neg[1] == "lo":
                    Bl.remove(neg[2])
                else:
                    Bu.remove(neg[2])
                continue
            v = np.minimum(np.maximum(v, lo), hi)
            if float(np.abs(v - v_in).max()) > 1e-6 * (1.0 + float(np.abs(v).max())):
                # the polish moved the answer: if the candidate was a KKT point too, the
                # problem is ill-conditioned (a huge nominal's pull): the candidate, computed
                # in the canonical coordinates that keep the correction's digits, is kept
                same = self._candidate(v_in, c)
                if same is not None and self._defect(same.v, c) < self._defect(v, c):
                    return same
            # a row of the working set is active when its residual is within rounding of its
            # terms at v or at the candidate the solve started from (a row through the origin
            # solved to 1e-55 has terms of 1e-55 at v, and is active)
            sa = sc + np.abs(M) @ np.abs(v_in)
            act = [i for i in W if r[i] <= 1e-9 * sa[i]]
            if any(
                val > 1.0 and r[W[j]] > 1e-9 * sa[W[j]] for val, kind, j in cand if kind == "row"
            ):
                return self._candidate(v_in, c)  # complementarity fails: the solve was not exact
            return Certified(v, self._encode(act, Bl, Bu), it)
        return self._candidate(v_in, c)

    def _lift(self, v: np.ndarray, c: np.ndarray) -> np.ndarray:
        """``v`` with each relaxing column (an l1 slack) raised to the least value that meets
        its rows: a start whose soft rows are violated (a slack at 0 where 500 is needed) made
        feasible in them, so the search for a feasible point never has to release a slack's
        bound (with duplicate rows on other slacks it cycled between them)."""
        for j, rows in self._relaxing:
            idx = list(rows)
            r = self.M[idx] @ v + c[idx]
            need = float(np.max(-r / self.M[idx, j]))
            if need > 0.0:
                v[j] += need
        return v

    def _imposed(
        self, c: np.ndarray, Wa: np.ndarray, F: np.ndarray, vref: np.ndarray, lead: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rows of ``Wa`` an equality solve on the free columns ``F`` imposes (indices into
        ``Wa``), their whitened coefficients on ``F`` normalised, and the norms: rows that some
        free column moves, ``lead`` first, then the most violated at ``vref``, each kept only
        if independent of those before it."""
        M, S = self.M, self.S
        nf = F.size
        MF = M[np.ix_(Wa, F)] * S[F] if Wa.size else np.zeros((0, nf))
        nrm = np.abs(MF).max(axis=1) if Wa.size else np.zeros(0)
        keep = np.flatnonzero(nrm > 0.0)  # a row no free variable moves: not imposed
        if keep.size > 1:
            dist = (c[Wa[keep]] + M[Wa[keep]] @ vref) / nrm[keep]
            keep = keep[np.lexsort((dist, Wa[keep] != lead))]
        MF, nrm = MF[keep], nrm[keep]
        MF /= nrm[:, None]
        if keep.size > 1:
            ind = _independent(MF)
            if ind.size < keep.size:
                keep, MF, nrm = keep[ind], MF[ind], nrm[ind]
        return keep, MF, nrm

    def pinned(self, rows: set[int] | list[int]) -> list[int]:
        """The zero-weight columns (l1 slacks) none of whose rows is among ``rows``: they sit at
        their lower bound (the KKT system does not determine them)."""
        return [j for j, rs in self._linear if not any(i in rows for i in rs)]

    def _working_set(
        self, v: np.ndarray, c: np.ndarray
    ) -> tuple[list[int], list[int], list[int], bool]:
        """The constraints active at ``v`` (rows within ``ACTIVE_RTOL`` of their terms,
        variables at a bound) and whether ``v`` is feasible to ``FEAS_RTOL``."""
        M, lo, hi = self.M, self.lo, self.hi
        r = M @ v + c
        sc = row_scale(M, c, v)
        W = [int(i) for i in np.flatnonzero(r <= ACTIVE_RTOL * sc)]
        vs = np.maximum(ACTIVE_RTOL * np.abs(v), 1e-300)
        Bl = [int(j) for j in np.flatnonzero(v - lo <= vs)]
        Bu = [int(j) for j in np.flatnonzero(hi - v <= vs) if j not in Bl]
        feasible = bool(np.min(r / np.maximum(sc, 1e-300), initial=0.0) >= -FEAS_RTOL)
        return W, Bl, Bu, feasible

    def _feasible_point(self, c: np.ndarray) -> np.ndarray | None:
        """A point within the bounds that meets every row to ``FEAS_RTOL`` (the exact
        least-violating point of the rows), or None when the rows admit none."""
        M = self.M
        n = np.abs(M * self.S).max(axis=1)
        v = least_violation_lsq(M, c, np.where(n > 0.0, n, 1.0), self.lo, self.hi)
        if v is None or not np.all(np.isfinite(v)):
            return None
        r = M @ v + c
        if float(np.min(r / np.maximum(row_scale(M, c, v), 1e-300), initial=0.0)) < -FEAS_RTOL:
            return None
        return v

    def certify_z(
        self, k: np.ndarray, A: np.ndarray, c: np.ndarray, z: np.ndarray, cn: Canonical
    ) -> Certified | None:
        """:meth:`certify` of a backend's canonical answer ``z`` (of ``cn``'s step), the
        conversion to the rows' units and the common step in one compiled call."""
        v = np.empty(self.nv)
        count = self._kernels.certify_canonical(
            z,
            cn.kb,
            cn.cs,
            cn.Dinv,
            cn.scalars,
            cn.whiten,
            k,
            A,
            c,
            self._kc,
            self._dims,
            v,
            self._act,
        )
        if count >= 0:
            return Certified(v, tuple(self._act[:count].tolist()), 0)
        if count == self._kernels.NONFINITE:
            return None
        return self.certify(k, A, c, cn.original(z))

    def _worst(self, v: np.ndarray, c: np.ndarray) -> tuple[float, int, float, int, float, int]:
        """The worst relative violations at ``v``: of a row (in its own terms), of a lower and
        of an upper bound, each with its index."""
        M, lo, hi = self.M, self.lo, self.hi
        r = M @ v + c
        rel = r / np.maximum(row_scale(M, c, v), 1e-300)
        worst = int(np.argmin(rel)) if self.nr else -1
        bscale = np.maximum(np.abs(v), 1e-300)
        over_lo = (lo - v) / bscale
        over_hi = (v - hi) / bscale
        jl = int(np.argmax(over_lo))
        ju = int(np.argmax(over_hi))
        vio_row = float(-rel[worst]) if worst >= 0 else 0.0
        return vio_row, worst, float(over_lo[jl]), jl, float(over_hi[ju]), ju

    def _scaled_multipliers(
        self,
        v: np.ndarray,
        W: list[int],
        lam: np.ndarray,
        g: np.ndarray,
        Bl: list[int],
        Bu: list[int],
    ) -> list[tuple[float, str, int]]:
        """The multipliers of the working set, each over its tolerance (``< -1``: negative
        beyond rounding), as ``(value, kind, index)``: a row's ``lam_w`` (index into ``W``),
        a bound's reduced gradient (index of the variable).

        A bound's multiplier is the reduced gradient ``g_j``, judged against ``DUAL_RTOL`` of
        the terms of its own stationarity equation ``|Q_j| |v| + |f_j| + |M_Wj|^T |lam|``; a
        row's, whitened, against the largest such terms of the free variables it moves. No
        tolerance follows another variable's gradient, so a huge pull on one input cannot hide
        a wrong active set of another (a 1e-6 weight's input beside a 1e6 one at its bound).
        """
        S, M = self.S, self.M
        own = np.abs(self.Q) @ np.abs(v) + np.abs(self.f)
        if W:
            own = own + np.abs(M[W]).T @ np.abs(lam)
        own = np.maximum(DUAL_RTOL * S * own, 1e-300)
        free = np.ones(self.nv, dtype=bool)
        free[Bl] = False
        free[Bu] = False
        out: list[tuple[float, str, int]] = []
        for w, i in enumerate(W):
            if lam[w] == 0.0:
                continue
            a = np.abs(M[i] * S) * free
            if not a.any():
                continue
            out.append((float(lam[w] * a.max() / own[a > 0.0].max()), "row", w))
        out += [(float(g[j] * S[j] / own[j]), "lo", j) for j in Bl]
        out += [(float(-g[j] * S[j] / own[j]), "hi", j) for j in Bu]
        return out

    def _degenerate(self, W: list[int], lam: np.ndarray, held: list[int]) -> bool:
        """Whether the working set's normals (rows and held bounds, whitened) are linearly
        dependent: only then are its multipliers not unique (and worth an NNLS)."""
        n = len(W) + len(held)
        if n <= 1:
            return False
        if n > self.nv:
            return True
        J = np.zeros((n, self.nv))
        if W:
            J[: len(W)] = self.M[W] * self.S
        J[np.arange(len(W), n), held] = 1.0
        nrm = np.linalg.norm(J, axis=1)
        if np.any(nrm == 0.0):
            return True
        return bool(_independent(J / nrm[:, None]).size < n)

    def _encode(self, rows: list[int], lower: list[int], upper: list[int]) -> tuple[int, ...]:
        """Active rows and bounds in :class:`Certified`'s encoding (inputs' bounds only)."""
        m, nr = self.m, self.nr
        out = sorted(rows)
        out += sorted(nr + j for j in lower if j < m)
        out += sorted(nr + m + j for j in upper if j < m)
        return tuple(out)

    def _candidate(self, v: np.ndarray, c: np.ndarray) -> Certified | None:
        """``v`` itself when it is a KKT point (feasible, non-negative multipliers), else None."""
        M, f, lo, hi = self.M, self.f, self.lo, self.hi
        r = M @ v + c
        sc = row_scale(M, c, v)
        if float(np.min(r / np.maximum(sc, 1e-300), initial=0.0)) < -FEAS_RTOL:
            return None
        if not self._nnls_ok(v, r, sc, self.Q @ v + f):
            return None
        act = np.flatnonzero(r <= 1e-9 * sc).tolist()
        return Certified(
            v,
            self._encode(act, np.flatnonzero(v <= lo).tolist(), np.flatnonzero(v >= hi).tolist()),
            0,
        )

    def _defect(self, v: np.ndarray, c: np.ndarray) -> float:
        """The KKT defect of ``v``: the largest stationarity residual over its own terms, with
        the best non-negative multipliers of the constraints active at ``v`` (:meth:`_nnls_ok`);
        of two KKT points to tolerance, the one with the smaller defect is the optimum."""
        r = self.M @ v + c
        return self._stationarity(v, r, row_scale(self.M, c, v), self.Q @ v + self.f)

    def _nnls_ok(self, v: np.ndarray, r: np.ndarray, sc: np.ndarray, grad: np.ndarray) -> bool:
        """:meth:`_stationarity` within ``STAT_RTOL``."""
        return self._stationarity(v, r, sc, grad) <= STAT_RTOL

    def _stationarity(
        self, v: np.ndarray, r: np.ndarray, sc: np.ndarray, grad: np.ndarray
    ) -> float:
        """How far ``grad = Q v + f`` is from a non-negative combination of the gradients of the
        constraints active at ``v`` (rows within rounding of equality, variables at a bound):
        the KKT condition, also at a degenerate point (the combination by NNLS).

        The residual is judged in each variable's own terms (over ``|Q_j| |v| + |f_j|`` plus
        its part of the combination; the largest ratio is returned), never against the largest
        gradient entry,
        which a huge nominal's pull on one input makes large enough to hide an l1 slack's
        whole cost or another input's wrong bound.
        """
        from scipy.optimize import nnls

        M, S = self.M, self.S
        act = np.flatnonzero(r <= 1e-9 * np.maximum(sc, 1e-300))
        cols = [M[i] for i in act]
        eye = np.eye(self.nv)
        cols += [eye[j] for j in np.flatnonzero(v <= self.lo)]
        cols += [-eye[j] for j in np.flatnonzero(v >= self.hi)]
        gs = grad * S
        own = S * (np.abs(self.Q) @ np.abs(v) + np.abs(self.f))
        if not cols:
            return float(np.max(np.abs(gs) / np.maximum(own, 1e-300), initial=0.0))
        J = np.array(cols).T * S[:, None]  # (nv, na), whitened: grad = J lam, lam >= 0
        nJ = np.linalg.norm(J, axis=0)
        nJ[nJ == 0.0] = 1.0
        Jn = J / nJ
        try:
            lam, _res = nnls(Jn, gs)
        except (RuntimeError, ValueError):
            return np.inf

        def ratio(lam: np.ndarray) -> float:
            rho = Jn @ lam - gs
            return float(np.max(np.abs(rho) / np.maximum(own + np.abs(Jn) @ lam, 1e-300)))

        # refined on its support (iterative refinement): NNLS keeps only about eps * cond of
        # the residual, and two nearly opposite rows (an l1 slack's row beside its hard twin)
        # make cond 1e10
        best = ratio(lam)
        S = np.flatnonzero(lam > 0.0)
        for _ in range(2):
            if best <= STAT_RTOL or not S.size:
                break
            d, *_ = np.linalg.lstsq(Jn[:, S], gs - Jn @ lam, rcond=None)
            trial = lam.copy()
            trial[S] += d
            if np.any(trial[S] < 0.0):
                break
            got = ratio(trial)
            if not got < best:
                break
            lam, best = trial, got
        return best

    def _solve_eq(
        self,
        c: np.ndarray,
        W: list[int],
        Bl: list[int],
        Bu: list[int],
        at: np.ndarray,
        lead: int = -1,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, set[int]] | None:
        """Solve the KKT system with rows ``W`` as equalities and bounds ``Bl``/``Bu`` fixed.

        Returns ``(v, row multipliers (len(W),), gradient Q v + f - M_W^T lam, the rows
        imposed)`` or None. Linearly dependent rows of ``W`` are dropped (multiplier 0): the
        row ``lead`` is kept first, then the rows in the order of their distance at ``at``
        (the most violated first), so that of two parallel rows with different offsets the
        binding one is imposed. With every variable fixed, ``W`` is not imposed (only checked).
        """
        nv = self.nv
        Q, f, M, S = self.Q, self.f, self.M, self.S
        v = np.zeros(nv)
        fixed = np.zeros(nv, dtype=bool)
        if Bl:
            v[Bl] = self.lo[Bl]
            fixed[Bl] = True
        if Bu:
            v[Bu] = self.hi[Bu]
            fixed[Bu] = True
        if not np.all(np.isfinite(v[fixed])):
            return None
        Wa = np.array(W, dtype=np.intp)
        lam = np.zeros(len(W))
        imposed: set[int] = set()
        for _pin in range(nv + 1):  # each pass fixes a column more, or ends
            F = np.flatnonzero(~fixed)
            nf = F.size
            if not nf:
                break
            # centre on the current iterate ``at`` (its free entries): the equalities'
            # right-hand side is then the iterate's residual, and no digit of the answer is
            # lost to the size of the correction or of the nominal
            vref = v.copy()
            vref[F] = np.minimum(np.maximum(at[F], self.lo[F]), self.hi[F])
            keep, MF, nrm = self._imposed(c, Wa, F, vref, lead)
            rows = Wa[keep] if W else Wa
            imposed = set(rows.tolist())
            # a zero-weight column that no imposed row moves (its row was dropped as dependent
            # on another) is pinned at its lower bound, as the caller pins one outside W
            # (:meth:`pinned`), else the system is singular
            extra = [j for j in self.pinned(imposed) if not fixed[j]]
            if not extra:
                break
            v[extra] = self.lo[extra]
            fixed[extra] = True
        if nf:
            R = 1.0 / nrm
            nw = rows.size
            SF = S[F]
            Qs = SF[:, None] * Q[np.ix_(F, F)] * SF[None, :]
            # null-space method: MF^T = [Y Z] [R_; 0]; a nominal's huge pull along the rows'
            # normals then never mixes into the step along the rows
            if nw:
                Qfull, Rfull = np.linalg.qr(MF.T, mode="complete")
                Rw = Rfull[:nw]
                if float(np.abs(np.diag(Rw)).min()) <= 1e-12:
                    return None
                Y, Z = Qfull[:, :nw], Qfull[:, nw:]
            else:
                Z = np.eye(nf)
            ZQZ = Z.T @ Qs @ Z if Z.shape[1] else None
            # a step much longer than the answer (from a far iterate, e.g. the unconstrained
            # optimum of a huge nominal) loses the answer's digits to the centre's size: the
            # same factorisations are applied again, centred on the answer (iterative
            # refinement), until the centre is within a few times the answer's size
            for _refine in range(3):
                gq = SF * (Q[F] @ vref + f[F])  # scaled gradient at the centre
                rc = -R * (c[rows] + M[rows] @ vref)
                y = Y @ np.linalg.solve(Rw.T, rc) if nw else np.zeros(nf)
                if ZQZ is not None:
                    try:
                        dZ = np.linalg.solve(ZQZ, -(Z.T @ (gq + Qs @ y)))
                    except np.linalg.LinAlgError:
                        return None
                    y = y + Z @ dZ
                if not np.all(np.isfinite(y)):
                    return None
                vF = vref[F] + SF * y
                far = float(np.abs(vref[F]).max(initial=0.0))
                near = far <= 4.0 * float(np.abs(vF).max(initial=0.0))
                # once more centred on the answer (the gradient there, not at a far centre: a
                # 1e-6-weighted input beside a 1e6 one kept 1e-5 of its gradient's rounding)
                if (near and _refine > 0) or not np.any(SF * y):
                    break
                vref[F] = vF
            v[F] = vF
            if nw:
                mu = np.linalg.solve(Rw, Y.T @ (Qs @ y + gq))
                lam[keep] = R * mu
        g = Q @ v + f
        if W:
            g -= M[Wa].T @ lam
        return v, lam, g, imposed


def farkas_margin(
    M: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray, y: np.ndarray
) -> float:
    """How surely ``y >= 0`` proves that no ``v`` in ``[lo, hi]`` satisfies ``M v + c >= 0``.

    Farkas: if ``max over the box of y^T (M v + c) < 0``, some row is violated at every point
    of the box. The maximum is ``y^T c + sum_j max(a_j lo_j, a_j hi_j)`` with ``a = M^T y``; an
    entry of ``a`` within rounding of zero (``1e-12`` of ``|M|^T y``) counts as zero, and the
    maximum must be below ``-FEAS_RTOL`` of the terms' size (``|c|^T y + sum_j |max(a_j lo_j,
    a_j hi_j)|``, the rows' own rounding), so a step that is infeasible only to rounding is not
    certified.

    Returns:
        ``-max`` over the terms' size (> FEAS_RTOL) when certified, else 0.
    """
    if not (np.all(y >= 0.0) and np.any(y > 0.0)):
        return 0.0
    a = M.T @ y
    a = np.where(np.abs(a) <= 1e-12 * (np.abs(M).T @ y), 0.0, a)
    with np.errstate(invalid="ignore"):
        top = np.where(a > 0.0, a * hi, np.where(a < 0.0, a * lo, 0.0))
    if not np.all(np.isfinite(top)):
        return 0.0  # the box is unbounded along the combination: no certificate
    total = float(y @ c + top.sum())
    size = float(y @ np.abs(c) + np.abs(top).sum())
    if not total < -FEAS_RTOL * size:
        return 0.0
    return -total / size


def infeasibility_certified(
    M: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray, y: np.ndarray
) -> bool:
    """Whether ``y >= 0`` proves that no ``v`` in ``[lo, hi]`` satisfies ``M v + c >= 0``
    (:func:`farkas_margin` with ``a`` zero within ``1e-12`` of ``|M|^T y``)."""
    return farkas_margin(M, c, lo, hi, y) > 0.0


def least_violation_lsq(
    M: np.ndarray, c: np.ndarray, n: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray | None:
    """A minimiser ``v`` of ``sum_i (max(0, -(M_i v + c_i)) / n_i)^2`` over ``lo <= v <= hi``.

    With a slack ``p_i >= 0`` per row it is the bounded linear least squares
    ``min sum_i ((M_i v + c_i) / n_i - p_i)^2`` (at its optimum ``p_i`` closes every satisfied
    row and is 0 on the violated ones), solved by the bounded-variable active-set method
    (BVLS, scipy), which ends with an exact (minimum-norm) least-squares solve on its free set:
    the point nearest the origin, whose rows have the smallest terms. The columns are
    equilibrated; variables fixed by ``lo == hi`` are eliminated first.

    Args:
        M: Rows, shape (nr, nv). c: offsets, shape (nr,). n: row weights, shape (nr,), > 0.
        lo, hi: Bounds of v, shape (nv,) (``-inf`` / ``inf`` allowed).

    Returns:
        ``v`` of shape (nv,) within the bounds, or None when BVLS did not converge.
    """
    from scipy.optimize import lsq_linear

    nr, nv = M.shape
    fixed = lo >= hi
    F = np.flatnonzero(~fixed)
    v = np.where(fixed, lo, 0.0)
    Mn = M / n[:, None]
    b = -c / n
    if fixed.any():
        b = b - Mn[:, fixed] @ lo[fixed]
    col = np.linalg.norm(Mn[:, F], axis=0)
    S = np.where(col > 0.0, 1.0 / np.where(col > 0.0, col, 1.0), 1.0)
    B = np.hstack([Mn[:, F] * S, -np.eye(nr)])
    xlo = np.concatenate([lo[F] / S, np.zeros(nr)])
    xhi = np.concatenate([hi[F] / S, np.full(nr, np.inf)])
    try:
        res = lsq_linear(B, b, bounds=(xlo, xhi), method="bvls", tol=1e-13, max_iter=50 * (nv + nr))
    except (ValueError, np.linalg.LinAlgError):
        return None
    x = np.asarray(res.x, dtype=np.float64)
    if res.status < 1 or not np.all(np.isfinite(x)):
        return None
    v[F] = np.minimum(np.maximum(x[: F.size] * S, lo[F]), hi[F])
    return v


def _independent(A: np.ndarray) -> np.ndarray:
    """Indices of the rows of ``A`` kept greedily, in order, while linearly independent."""
    basis: list[np.ndarray] = []
    keep: list[int] = []
    for i, a in enumerate(A):
        na = float(np.linalg.norm(a))
        if na == 0.0:
            continue
        r = a.copy()
        for e in basis:
            r -= (e @ r) * e
        nr = float(np.linalg.norm(r))
        if nr > 1e-9 * na:
            basis.append(r / nr)
            keep.append(i)
    return np.array(keep, dtype=np.intp)
