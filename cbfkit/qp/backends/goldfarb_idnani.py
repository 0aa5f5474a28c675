"""cbfkit's own dual active-set backend (Goldfarb and Idnani 1983), compiled with numba.

A safety filter's QP is small (a few inputs, tens of rows) and its answer is usually the
nominal input moved onto one to three rows. The dual method of Goldfarb and Idnani fits that
shape: it starts at the unconstrained minimum (in the canonical form, the projected nominal's
pull alone) and adds the most violated constraint one at a time, so a step costs one iteration
per active constraint, each ``O(nz^2)`` plus a pass over the rows to find the next violation.
There is no warm state (every solve starts from the unconstrained minimum): the answer is a
function of the step alone, and a cold re-solve is the same solve.

The method (the notation of the paper):

- ``H = L L^T`` is factored once, when the backend is built; ``J = L^-T Q`` and the upper
  triangular ``R`` hold the QR factorisation of the active constraints in the metric of ``H``
  (``J^T N = [R; 0]``);
- for the most violated constraint ``a_p^T z <= b_p``, ``d = J^T a_p`` gives the primal step
  direction ``J_2 d_2`` (the part of ``H^-1 a_p`` that leaves the active constraints at their
  boundary) and the dual one ``R^-1 d_1``;
- the step is the smaller of the full step (``a_p`` becomes active) and the partial step at which
  an active constraint's multiplier reaches zero (that constraint is dropped and ``a_p`` tried
  again); ``J`` and ``R`` are updated by Givens rotations;
- no step at all (no primal direction, no multiplier that can decrease) proves that no point
  satisfies the active constraints and ``a_p``: the QP is infeasible.

It needs ``H`` positive definite: the QP of a filter without l1 slack or other linear-cost
columns (:func:`cbfkit.qp.registry.resolve` offers it to ``auto`` only then). Its answer is
verified and polished like any backend's (:mod:`cbfkit.qp.verify`).

Settings: ``max_iter`` (default ``0``: ``5 (nc + 2 nz) + 10``, far above the one iteration per
active constraint and per drop that a step takes).
"""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar

import numba
import numpy as np

from cbfkit.qp.backends.base import (
    CLAIMS_INFEASIBLE,
    FAILED,
    LIMIT,
    SOLVED,
    Attempt,
    Backend,
    FloatArray,
    check_option_names,
)

__all__ = [
    "GI_INFEASIBLE",
    "GI_LIMIT",
    "GI_NONFINITE",
    "GoldfarbIdnaniBackend",
    "HessianNotDefinite",
    "gi_solve",
]

#: Failure codes of :func:`gi_solve` (a solved QP returns its iteration count, >= 0).
GI_INFEASIBLE, GI_LIMIT, GI_NONFINITE = -1, -2, -3

#: A constraint is violated when ``a^T z - b`` exceeds this fraction of ``max(1, |b|)``
#: (canonical rows have unit norm and O(1) data).
VIOLATION_TOL = 1e-12
#: A Hessian whose Cholesky pivots span more than this ratio (condition number above about
#: 1e14) is refused as numerically singular.
PIVOT_RTOL = 1e-7
#: A primal direction is zero when ``||J_2^T a||^2`` is below this fraction of ``||J^T a||^2``.
DIRECTION_TOL = 1e-20

_jit = numba.njit(cache=True, nogil=True)


def workspace(nz: int, nc: int) -> tuple[FloatArray, np.ndarray]:
    """The float and integer scratch of :func:`gi_solve` for ``nz`` variables and ``nc`` rows."""
    return np.empty(2 * nz * nz + 4 * nz + 1), np.empty(nz + nc + 2 * nz, dtype=np.int64)


# One function, its helpers written out in place: in compiled code a call that passes arrays
# costs reference counting per array, more than this solve's arithmetic at these sizes.
@_jit
def gi_solve(
    J0: np.ndarray,
    q: np.ndarray,
    G: np.ndarray,
    h: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    max_iter: int,
    x: np.ndarray,
    y: np.ndarray,
    fs: np.ndarray,
    iw: np.ndarray,
) -> int:
    """Solve ``min 0.5 z^T H z + q^T z`` s.t. ``G z <= h``, ``lb <= z <= ub`` (module docstring).

    Constraint ``p`` is row ``p`` of ``G`` (``p < nr``), the upper bound ``z_j <= ub_j``
    (``p = nr + j``) or the lower bound ``-z_j <= -lb_j`` (``p = nr + nz + j``); infinite bounds
    are skipped.

    Args:
        J0: ``L^-T`` with ``H = L L^T``, shape (nz, nz).
        q, G, h, lb, ub: The canonical data (bounds may be infinite).
        max_iter: The iteration limit.
        x: Output, the solution, shape (nz,).
        y: Output, the rows' multipliers, shape (nc,).
        fs, iw: Scratch from :func:`workspace`.

    Returns:
        The number of iterations when solved, else :data:`GI_INFEASIBLE`, :data:`GI_LIMIT` or
        :data:`GI_NONFINITE` (data or iterate not finite).
    """
    n, nr = J0.shape[0], G.shape[0]
    nt = nr + 2 * n
    J = fs[0 : n * n].reshape((n, n))
    R = fs[n * n : 2 * n * n].reshape((n, n))
    o = 2 * n * n
    d = fs[o : o + n]
    zd = fs[o + n : o + 2 * n]
    r = fs[o + 2 * n : o + 3 * n]
    u = fs[o + 3 * n : o + 4 * n + 1]
    act = iw[0:n]
    isact = iw[n : n + nt]
    for i in range(n):
        for k in range(n):
            J[i, k] = J0[i, k]
    # the unconstrained minimum x = -H^-1 q = -J0 J0^T q
    for i in range(n):
        t = 0.0
        for k in range(n):
            t += J0[k, i] * q[k]
        d[i] = t
    for i in range(n):
        t = 0.0
        for k in range(n):
            t += J0[i, k] * d[k]
        x[i] = -t
        if not math.isfinite(x[i]):
            return GI_NONFINITE
    for i in range(nt):
        isact[i] = 0
    for i in range(nr):
        if h[i] != h[i]:
            return GI_NONFINITE
    for j in range(n):
        if lb[j] != lb[j] or ub[j] != ub[j]:
            return GI_NONFINITE
    nact = 0
    it = 0
    while True:
        # the most violated constraint: rows, then upper, then lower bounds
        p, worst = -1, 0.0
        for i in range(nr):
            if isact[i]:
                continue
            s = -h[i]
            for k in range(n):
                s += G[i, k] * x[k]
            if s > VIOLATION_TOL * max(1.0, abs(h[i])) and s > worst:
                p, worst = i, s
        for j in range(n):
            if not isact[nr + j] and ub[j] < math.inf:
                s = x[j] - ub[j]
                if s > VIOLATION_TOL * max(1.0, abs(ub[j])) and s > worst:
                    p, worst = nr + j, s
            if not isact[nr + n + j] and lb[j] > -math.inf:
                s = lb[j] - x[j]
                if s > VIOLATION_TOL * max(1.0, abs(lb[j])) and s > worst:
                    p, worst = nr + n + j, s
        if worst != worst:
            return GI_NONFINITE
        if p < 0:
            for i in range(nr):
                y[i] = 0.0
            for k in range(nact):
                if act[k] < nr:
                    y[act[k]] = u[k]
            return it
        up = 0.0  # the multiplier of p
        while True:
            it += 1
            if it > max_iter:
                return GI_LIMIT
            # d = J^T a_p
            if p < nr:
                for i in range(n):
                    t = 0.0
                    for k in range(n):
                        t += J[k, i] * G[p, k]
                    d[i] = t
            elif p < nr + n:
                for i in range(n):
                    d[i] = J[p - nr, i]
            else:
                for i in range(n):
                    d[i] = -J[p - nr - n, i]
            zz, dd = 0.0, 0.0
            for i in range(n):
                dd += d[i] * d[i]
                if i >= nact:
                    zz += d[i] * d[i]
            # the primal direction J_2 d_2 and the dual one R^-1 d_1
            for i in range(n):
                t = 0.0
                for k in range(nact, n):
                    t += J[i, k] * d[k]
                zd[i] = t
            for k in range(nact - 1, -1, -1):
                t = d[k]
                for i in range(k + 1, nact):
                    t -= R[k, i] * r[i]
                r[k] = t / R[k, k]
            t1, drop = math.inf, -1
            for k in range(nact):
                if r[k] > 0.0:
                    tk = u[k] / r[k]
                    if tk < t1:
                        t1, drop = tk, k
            # the violation of p now (a partial step moved x)
            if p < nr:
                s = -h[p]
                for k in range(n):
                    s += G[p, k] * x[k]
            elif p < nr + n:
                s = x[p - nr] - ub[p - nr]
            else:
                s = lb[p - nr - n] - x[p - nr - n]
            t2 = s / zz if zz > DIRECTION_TOL * dd else math.inf
            if t2 <= 0.0:  # satisfied after a partial step (rounding): the next constraint
                break
            t = min(t1, t2)
            if t == math.inf:
                return GI_INFEASIBLE
            for k in range(nact):
                u[k] -= t * r[k]
            up += t
            if t2 < math.inf:
                for i in range(n):
                    x[i] -= t * zd[i]
            if t2 <= t1:
                # full step: p joins the active set; rotations zero d[nact + 1:] and turn the
                # same columns of J, and d[:nact + 1] becomes R's new column
                for jj in range(n - 1, nact, -1):
                    b = d[jj]
                    if b == 0.0:
                        continue
                    a = d[jj - 1]
                    rho = math.hypot(a, b)
                    c, sn = a / rho, b / rho
                    d[jj - 1] = rho
                    d[jj] = 0.0
                    for k in range(n):
                        ja, jb = J[k, jj - 1], J[k, jj]
                        J[k, jj - 1] = c * ja + sn * jb
                        J[k, jj] = c * jb - sn * ja
                for i in range(n):
                    R[i, nact] = d[i] if i <= nact else 0.0
                u[nact] = up
                act[nact] = p
                isact[p] = 1
                nact += 1
                break
            # partial step: the constraint whose multiplier reached zero leaves; R's columns
            # after it shift left and rotations restore the triangle (and turn J's columns)
            isact[act[drop]] = 0
            for k in range(drop, nact - 1):
                for i in range(n):
                    R[i, k] = R[i, k + 1]
                u[k] = u[k + 1]
                act[k] = act[k + 1]
            for k in range(drop, nact - 1):
                a, b = R[k, k], R[k + 1, k]
                if b == 0.0:
                    continue
                rho = math.hypot(a, b)
                c, sn = a / rho, b / rho
                for col in range(k, nact - 1):
                    ra, rb = R[k, col], R[k + 1, col]
                    R[k, col] = c * ra + sn * rb
                    R[k + 1, col] = c * rb - sn * ra
                R[k + 1, k] = 0.0
                for i in range(n):
                    ja, jb = J[i, k], J[i, k + 1]
                    J[i, k] = c * ja + sn * jb
                    J[i, k + 1] = c * jb - sn * ja
            nact -= 1


class HessianNotDefinite(ValueError):
    """The QP's Hessian has no Cholesky factor (singular, or too close to it)."""


class GoldfarbIdnaniBackend(Backend):
    """The compiled dual active-set solver (see the module docstring)."""

    name: ClassVar[str] = "goldfarb_idnani"
    defaults: ClassVar[dict[str, Any]] = {"max_iter": 0}
    stateful: ClassVar[bool] = False

    def _setup(self) -> None:
        check_option_names(self.name, self.options, frozenset(self.defaults))
        mi = self.options["max_iter"]
        if isinstance(mi, bool) or not isinstance(mi, int | np.integer) or mi < 0:
            raise ValueError(
                f"invalid option value for backend 'goldfarb_idnani': max_iter = {mi!r}. It "
                "is a non-negative integer (0: the default limit)."
            )
        nz, nc = self.nz, self.nc
        self.max_iter = int(mi) or 5 * (nc + 2 * nz) + 10
        try:
            L = np.linalg.cholesky(np.asarray(self.H, dtype=np.float64))
            piv = np.diag(L)
            if not piv.min() > PIVOT_RTOL * piv.max():  # numerically singular
                raise np.linalg.LinAlgError(f"Cholesky pivots {piv.min():.3g} .. {piv.max():.3g}")
        except np.linalg.LinAlgError as exc:
            raise HessianNotDefinite(
                "backend 'goldfarb_idnani' needs a positive definite Hessian; this QP's could "
                "not be factored (l1 slack or linear-cost columns, or a weight too close to "
                "singular). Fix: use another backend, e.g. 'daqp', or solver='auto'."
            ) from exc
        self.J0 = np.ascontiguousarray(np.linalg.inv(L).T)
        self._fs, self._iw = workspace(nz, nc)
        self.native = gi_solve

    def _run(
        self,
        q: FloatArray,
        G: FloatArray,
        h: FloatArray,
        lb: FloatArray,
        ub: FloatArray,
        cold: bool,
    ) -> Attempt:
        t0 = time.perf_counter()
        x = np.empty(self.nz)
        y = np.empty(self.nc)
        try:
            code = self.native(
                self.J0,
                q,
                np.ascontiguousarray(G, dtype=np.float64),
                h,
                lb,
                ub,
                self.max_iter,
                x,
                y,
                self._fs,
                self._iw,
            )
        except Exception as exc:
            raise self._raise(exc, "solve") from exc
        dt = time.perf_counter() - t0
        if code >= 0:
            return x, y, SOLVED, "optimal", code, dt
        if code == GI_INFEASIBLE:
            return None, None, CLAIMS_INFEASIBLE, "infeasible (no step)", 0, dt
        if code == GI_LIMIT:
            return None, None, LIMIT, f"iteration limit ({self.max_iter})", self.max_iter, dt
        return None, None, FAILED, "data or iterate not finite", 0, dt
