"""The exact forms as solvers of the filter's QP: ``interval`` and ``closed_form``.

They answer a step with the same :class:`~cbfkit.qp.result.QPResult` as the QP backends
(:mod:`cbfkit.qp.pipeline`), from the closed forms of :mod:`cbfkit.qp.exact`. Their answers
are exact by construction: the one-input answer is the nominal clipped to the intersection of
the half-lines (which *is* the feasibility test), and eq. 15 is the KKT point of its one row.
They take the l1 slack but no other auxiliary column (:func:`cbfkit.qp.registry.resolve`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from . import exact
from .problem import Layout
from .result import QPResult, Status

__all__ = ["ClosedFormSolver", "IntervalSolver"]

ACTIVE_RTOL = 1e-6  # a row is active within this fraction of the correction's size
SLACK_RTOL = 1e-9  # a slack below this fraction of its row's terms is rounding: reported as 0


def _clean(sigma: float, scale: float) -> float:
    """A slack value, with rounding-level (or negative) values reported as exactly 0."""
    return sigma if sigma > SLACK_RTOL * scale else 0.0


class _Exact:
    """Common data of the exact forms: weight, bounds, slack penalties per row."""

    name = ""
    exact = True

    def __init__(self, layout: Layout) -> None:
        self.layout = layout
        self.P, self.lb, self.ub = layout.P, layout.lb, layout.ub
        self.m, self.nb = layout.m, layout.nr
        rho = np.full(layout.nr, math.inf)
        rho[layout.slack_rows] = layout.cost[layout.slack_cols]
        self.rho = rho
        self.has_bounds = layout.has_bounds
        self.soft = bool(np.any(np.isfinite(rho)))

    def _aux(self, slack: Sequence[float] | None) -> np.ndarray:
        """The slack per column (the layout's order) from a slack per row."""
        if slack is None or not self.soft:
            return np.zeros(self.layout.na)
        return np.asarray(slack, dtype=float)[self.layout.slack_rows]


class IntervalSolver(_Exact):
    """One input: intersect the half-lines of the rows and the bounds (exact)."""

    name = "interval"

    def __init__(self, layout: Layout) -> None:
        super().__init__(layout)
        self.lb0, self.ub0 = float(self.lb[0]), float(self.ub[0])
        self.p = float(self.P[0, 0])
        self.rho_list = self.rho.tolist()
        self.hard_rows = [i for i, r in enumerate(self.rho_list) if r == math.inf]

    def solve_floats(
        self, k: float, a: Sequence[float], c: Sequence[float]
    ) -> tuple[float, list[float] | None, bool, tuple[int, ...]]:
        """``(u, slack or None, feasible, active)`` on plain floats (the per-step fast path)."""
        if not self.soft:
            sol = exact.interval(k, a, c, self.lb0, self.ub0)
            if sol is not None:
                u, lo, hi = sol
                if lo == -1 and hi == -1:
                    return u, None, True, ()
                j = lo if lo != -1 else hi
                return u, None, True, ((self.nb if lo != -1 else self.nb + 1) if j == -2 else j,)
            u = exact.interval_least_violating(k, a, c, self.lb0, self.ub0)
            return u, None, False, self._binding(u, a, c)
        hard_a = [a[i] for i in self.hard_rows]
        hard_c = [c[i] for i in self.hard_rows]
        if exact.interval(k, hard_a, hard_c, self.lb0, self.ub0) is None:
            u = exact.interval_least_violating(k, hard_a, hard_c, self.lb0, self.ub0)
            feasible = False
        else:
            u = exact.interval_slack(k, a, c, self.lb0, self.ub0, self.p, self.rho_list)
            feasible = True
        slack = [
            _clean(-(ai * u + ci), abs(ci) + abs(ai * u)) if r < math.inf else 0.0
            for ai, ci, r in zip(a, c, self.rho_list, strict=True)
        ]
        active = set(self._binding(u, a, c, k)) | {i for i, si in enumerate(slack) if si > 0.0}
        return u, slack, feasible, tuple(sorted(active))

    def _binding(
        self, u: float, a: Sequence[float], c: Sequence[float], k: float | None = None
    ) -> tuple[int, ...]:
        """Rows and bounds that hold with equality at ``u`` (relative to the correction)."""
        tol = ACTIVE_RTOL * abs(u - k) if k is not None else 0.0
        act = [
            i
            for i, (ai, ci) in enumerate(zip(a, c, strict=True))
            if ai != 0 and abs(ai * u + ci) <= tol * abs(ai)
        ]
        if u <= self.lb0:
            act.append(self.nb)
        if u >= self.ub0:
            act.append(self.nb + 1)
        return tuple(act)

    def solve(self, k: np.ndarray, A: np.ndarray, c: np.ndarray) -> QPResult:
        """The exact answer at one state (arrays in, :class:`QPResult` out)."""
        u, slack, feasible, active = self.solve_floats(float(k[0]), A[:, 0].tolist(), c.tolist())
        return self.result(u, slack, feasible, active)

    def result(
        self, u: float, slack: list[float] | None, feasible: bool, active: tuple[int, ...]
    ) -> QPResult:
        """The :class:`QPResult` of a :meth:`solve_floats` answer."""
        if not feasible:
            status = Status.INFEASIBLE
        elif slack and max(slack) > 0.0:
            status = Status.RELAXED
        else:
            status = Status.FILTERED
        reason = "" if feasible else "the rows' half-lines do not intersect within the bounds"
        return QPResult(np.array([u]), status, self._aux(slack), active, 0, 0.0, reason)

    def solve_batch(
        self, K: np.ndarray, A: np.ndarray, C: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised hard-constraint solve of N problems: ``(U (N,), feasible (N,))``.

        Args:
            K: Nominal inputs, shape (N,).
            A: Row coefficients, shape (nb, N) (one row of the arrays per barrier).
            C: Row offsets, shape (nb, N).
        """
        N = K.shape[0]
        lo = np.full(N, self.lb0)
        hi = np.full(N, self.ub0)
        void = None
        with np.errstate(divide="ignore", invalid="ignore"):
            for a, c in zip(A, C, strict=True):
                t = np.divide(c, a)
                np.negative(t, out=t)  # the threshold -c/a of each half-line
                pos, neg = a > 0, a < 0
                # where= updates in place without the temporaries of np.where
                np.maximum(lo, t, out=lo, where=pos)
                np.minimum(hi, t, out=hi, where=neg)
                if np.count_nonzero(pos) + np.count_nonzero(neg) < N:  # a = 0: need c >= 0
                    bad = ~(pos | neg) & (c < 0)
                    void = bad if void is None else void | bad
        feasible = lo <= hi
        if void is not None:
            feasible &= ~void
        U = np.maximum(K, lo)
        np.minimum(U, hi, out=U)
        return U, feasible


class ClosedFormSolver(_Exact):
    """Paper eq. 15: one row, no bounds, any number of inputs (exact)."""

    name = "closed_form"

    def __init__(self, layout: Layout) -> None:
        super().__init__(layout)
        self.P_inv = np.linalg.inv(self.P)
        self.rho0 = float(self.rho[0])

    def solve(self, k: np.ndarray, A: np.ndarray, c: np.ndarray) -> QPResult:
        """The exact answer at one state (arrays in, :class:`QPResult` out)."""
        sol = exact.closed_form(k, A[0], float(c[0]), self.P_inv, self.rho0)
        if sol is None:
            return QPResult(
                k.copy(),
                Status.INFEASIBLE,
                self._aux([0.0]),
                (),
                0,
                0.0,
                "the row has no input coefficient (Lg psi = 0) and is violated",
            )
        u, sigma = sol
        corrected = float(A[0] @ k) + float(c[0]) < 0.0
        status = Status.RELAXED if sigma > 0.0 else Status.FILTERED
        return QPResult(u, status, self._aux([sigma]), (0,) if corrected else (), 0, 0.0)

    def solve_batch(
        self, K: np.ndarray, A: np.ndarray, C: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised solve of N problems (no slack): ``(U (m, N), feasible (N,))``.

        Args:
            K: Nominal inputs, shape (m, N).
            A: The row, shape (m, N).
            C: Row offsets, shape (N,).
        """
        r = -(np.einsum("iN,iN->N", A, K) + C)
        PA = self.P_inv @ A
        apa = np.einsum("iN,iN->N", A, PA)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where((r > 0) & (apa > 0), r / apa, 0.0)
            U = K + step * PA
            for _ in range(2):  # the refinement of exact.closed_form, on the active rows
                r2 = -(np.einsum("iN,iN->N", A, U) + C)
                U += np.where(step > 0, r2 / apa, 0.0) * PA
            r2 = -(np.einsum("iN,iN->N", A, U) + C)  # and its last step, doubled if needed
            U += np.where((step > 0) & (r2 > 0), 2.0 * r2 / apa, 0.0) * PA
        feasible = (r <= 0) | (apa > 0)
        return U, feasible
