"""One step of a QP backend: canonical QP -> backend -> verify -> result.

:class:`QPSolver` is what a filter with a QP backend calls at every step that the nominal
input does not already satisfy. The chain, each link tried only when the previous gave no
verified answer:

1. the canonical QP (:mod:`cbfkit.qp.canonical`) is solved by the persistent backend (warm,
   then once cold: :meth:`cbfkit.qp.backends.base.Backend.attempt`);
2. its answer is verified in the rows' own units, and polished to the exact optimum on its
   active set (:mod:`cbfkit.qp.verify`): only then is the status FILTERED or RELAXED;
3. an infeasibility claim, a void row violated, an answer that cannot be verified, or one
   whose rows hold only to ``FEAS_RTOL`` (a row below zero beyond rounding, ``ROUND_RTOL``)
   goes to the least-violation phase: the least-violating point is exact, whatever the
   backend (a second persistent backend of this kind, with one violation column per row,
   answers first, and its point is kept only if it meets the least-squares optimality
   conditions to rounding; else the bounded least squares of the whitened violations is
   solved by BVLS, :func:`least_violation_lsq`), the QP is re-solved with each row relaxed by
   exactly its violation, and the result is verified like any answer. The QP is INFEASIBLE
   only if the violations give a Farkas certificate in the rows' own units whose margin
   exceeds their rounding and ``FEAS_RTOL`` of its terms (:meth:`QPSolver._farkas_margin`);
   else it was feasible and its verified optimum is returned;
4. a backend failure is answered by the reference solver (Clarabel at tight tolerances with an
   exact polish) on the same canonical data, verified the same way, with a one-time
   :class:`~cbfkit.errors.CBFKitWarning`;
5. nothing verified: status FAILED with the reason, and as ``u`` the reference's answer when
   it has one, else the nominal projected onto the bounds.

A per-step time budget is passed to the backend's native limit where it has one and checked
after the call: a step over budget is FAILED with the reason.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from ..errors import CBFKitWarning, SolverError
from . import registry
from .backends import base
from .canonical import Canonical
from .problem import Layout
from .result import QPResult, Status
from .verify import (
    FEAS_RTOL,
    KKT,
    ROUND_RTOL,
    Certified,
    farkas_margin,
    least_violation_lsq,
    row_scale,
    rows_hold,
)

__all__ = ["QPSolver"]

_NO_AUX = np.zeros(0)
_NO_AUX.flags.writeable = False

#: A least violation below this fraction of the rows' terms may be the phase-1 solver's error:
#: a verified feasible optimum is then looked for before INFEASIBLE is said.
LV_RTOL = 1e-6


class QPSolver:
    """A QP backend behind the verified pipeline.

    Args:
        name: A QP backend name (:mod:`cbfkit.qp.registry`).
        layout: The filter's QP layout.
        options: Native settings of the backend, merged over cbfkit's defaults.
        time_limit: Per-step budget [s] of the backend, or None (no limit).
    """

    exact = False

    def __init__(
        self,
        name: str,
        layout: Layout,
        options: Mapping[str, Any] | None = None,
        time_limit: float | None = None,
    ) -> None:
        from .backends import make

        self.name = name
        self.layout = layout
        self.m, self.nr = layout.m, layout.nr
        self.canon = Canonical(layout)
        self.time_limit = time_limit
        opts = dict(options or {})
        native_limit = registry.info(name).time_limit
        if time_limit is not None and native_limit and native_limit not in opts:
            opts[native_limit] = float(time_limit)
        self._options = opts
        self.backend = make(name, self.canon.H, layout.nr, opts)
        cn = self.canon
        self.backend.bind(cn.q, cn.G, cn.h, cn.lb, cn.ub, cn.upper, cn.lower)
        self.kkt = KKT(
            layout.P, layout.lb, layout.ub, layout.E, layout.weight, layout.cost, layout.lower
        )
        self._E = np.ascontiguousarray(layout.E, dtype=np.float64)
        self._phase1: Any = None  # the least-violation backend, built on first use
        self._warned = False
        self.soft = bool(layout.slack_cols.size)
        self.has_bounds = layout.has_bounds
        # the compiled least-violation link (cbfkit.qp.least_violation): a definite QP solved
        # by the compiled backend, without auxiliary columns
        self._lv: tuple[np.ndarray, ...] | None = None
        self._rescuer: Any = None  # the exact dual active-set solver, built on first need
        J0 = getattr(self.backend, "J0", None)
        if J0 is not None and not layout.na:
            from .least_violation import scratch

            self._lv = (J0, *scratch(self.canon.nz, layout.nr), np.zeros(3))

    # --- the step ----------------------------------------------------------------------------

    def solve(self, k: np.ndarray, A: np.ndarray, c: np.ndarray) -> QPResult:
        """The verified answer at one state: nominal ``k`` (m,), rows ``A`` (nr, m), ``c`` (nr,).

        Raises:
            SolverError: the backend raised (chained); the caller decides whether that becomes
                a FAILED result.
        """
        self.canon.fill(k, A, c)
        return self.solve_filled(k, A, c)

    def solve_filled(self, k: np.ndarray, A: np.ndarray, c: np.ndarray) -> QPResult:
        """:meth:`solve` once the canonical form holds this step (a caller that filled it in
        its own compiled step, :mod:`cbfkit.filter.qpstep`)."""
        cn = self.canon
        t0 = time.perf_counter()
        log: list[str] = []
        iters = 0
        if not cn.any_void_bad:
            z, _y, outcome, raw, iters, _dt = self.backend.attempt(cn.q, cn.G, cn.h, cn.lb, cn.ub)
            if self.time_limit is not None and self._over(t0):
                return self._failed(k, None, t0, iters, self._budget_reason(t0))
            if outcome == base.SOLVED:
                cert = self.kkt.certify_z(k, A, c, z, cn)  # type: ignore[arg-type]
                if cert is not None and rows_hold(A, self._E, c, cert.v, ROUND_RTOL):
                    return self._result(cert, Status.FILTERED, iters, t0)
                log.append(f"{self.name}: {raw!r}, not verified in the rows' units")
                if self.backend.stateful:
                    # a warm state left by earlier steps can make a 'solved' answer poor: the
                    # same QP once more from a reset native state before the slow links
                    z, _y, outcome, raw, it2, _dt = self.backend.attempt_cold(
                        cn.q, cn.G, cn.h, cn.lb, cn.ub
                    )
                    iters += it2
                    if outcome == base.SOLVED:
                        cert = self.kkt.certify_z(k, A, c, z, cn)  # type: ignore[arg-type]
                        if cert is not None and rows_hold(A, self._E, c, cert.v, ROUND_RTOL):
                            return self._result(cert, Status.FILTERED, iters, t0)
                    log.append(f"{self.name} (cold): {raw!r}, not verified")
            else:
                log.append(f"{self.name}: {base._OUTCOME_NAMES[outcome]} ({raw!r})")
                if outcome == base.CLAIMS_INFEASIBLE and self._lv is not None:
                    res = self._infeasible_compiled(k, A, c, t0, iters, log[-1])
                    if res is not None:
                        return res
            # any outcome: the least-violation phase certifies infeasibility or finds the
            # verified optimum from the least-violating point (a backend's 'failed' included)
            res = self._least_violation(k, A, c, t0, iters, log)
            if res is not None:
                return res
        else:
            log.append("a row no input can move is violated")
            if self._lv is not None:
                res = self._infeasible_compiled(k, A, c, t0, iters, log[0])
                if res is not None:
                    return res
            res = self._least_violation(k, A, c, t0, iters, log)
            if res is not None:
                return res
        res = self._rescue(k, A, c, t0, iters, log)
        if res is not None:
            return res
        return self._reference(k, A, c, t0, iters, log)

    def _rescue(
        self, k: np.ndarray, A: np.ndarray, c: np.ndarray, t0: float, iters: int, log: list[str]
    ) -> QPResult | None:
        """For a definite QP whose backend's chain found nothing: cbfkit's exact dual
        active-set solver on the same canonical data, and its compiled least-violation link,
        verified like any answer (None when it is not this filter's backend already, the QP is
        not definite, or nothing verified)."""
        if self._lv is not None or self.layout.na or self._rescuer is False:
            return None
        if self._rescuer is None:
            from .backends import make

            try:
                self._rescuer = make("goldfarb_idnani", self.canon.H, self.nr)
            except (ValueError, SolverError):
                self._rescuer = False
                return None
        cn = self.canon
        cn.fill(k, A, c)  # the chain may have relaxed it
        cn.uncap()
        if cn.any_void_bad:
            return None
        z, _y, outcome, _raw, it, _dt = self._rescuer.attempt(cn.q, cn.G, cn.h, cn.lb, cn.ub)
        iters += it
        if outcome == base.SOLVED:
            cert = self.kkt.certify_z(k, A, c, z, cn)  # type: ignore[arg-type]
            if cert is not None and rows_hold(A, self._E, c, cert.v, ROUND_RTOL):
                log.append("answered by goldfarb_idnani (exact dual active set), verified")
                self._warn_once(log)
                return self._result(cert, Status.FILTERED, iters, t0)
        elif outcome == base.CLAIMS_INFEASIBLE:
            from .least_violation import scratch

            self._lv = (self._rescuer.J0, *scratch(cn.nz, self.nr), np.zeros(3))
            try:
                res = self._infeasible_compiled(k, A, c, t0, iters, "; ".join(log))
            finally:
                self._lv = None
            return res
        return None

    # --- the slow links ----------------------------------------------------------------------

    def _least_violation(
        self, k: np.ndarray, A: np.ndarray, c: np.ndarray, t0: float, iters: int, log: list[str]
    ) -> QPResult | None:
        """The least-violation phase (module docstring, step 3); None when it found nothing."""
        cn = self.canon
        cn.uncap()
        M = self.kkt.M  # filled by certify, or now
        M[:, : self.m] = A
        v1, exact = self._lv_point_of_phase1(A, c, log)
        if v1 is None:
            return None
        # within the bounds exactly (the canonical map back can round a bound's value: from a
        # centre at -3e10, the bound 0.5 came back as 0.5000038)
        v1 = np.minimum(np.maximum(v1, self.kkt.lo), self.kkt.hi)
        viol = self._violations(c, v1)
        margin = self._farkas_margin(c, v1, viol)
        if margin == 0.0 and not exact and np.any(viol > 0.0):
            # the certificate may need the exact point with the smallest terms
            ve = self._exact_lv(c)
            if ve is not None:
                v1, viol = ve, self._violations(c, ve)
                margin = self._farkas_margin(c, v1, viol)
        c2 = c + viol
        cn.relax(viol)
        z, _y, outcome, raw, it2, _ = self.backend.attempt(cn.q, cn.G, cn.h, cn.lb, cn.ub)
        iters += it2
        if self._over(t0):
            return self._failed(k, None, t0, iters, self._budget_reason(t0))
        v0 = cn.original(z) if outcome == base.SOLVED else v1  # type: ignore[arg-type]
        # the relaxed QP's optimum from the backend's answer, else from the least-violating
        # point, else from kb (the exact active-set iteration on the relaxed rows). It is the
        # least-violating input only if its relaxed rows hold to rounding: to FEAS_RTOL of
        # terms of 8e8 (an input of 1.35e8 along the rows' null space) a relaxed row may miss
        # its violation by 0.25, and the input is then not least-violating
        starts = [v0, v1] if outcome == base.SOLVED else [v1]
        cert = loose = None
        for start in [*starts, self._start()]:
            got = self.kkt.certify(k, A, c2, start)
            if got is None:
                continue
            if rows_hold(A, self._E, c2, got.v, ROUND_RTOL):
                cert = got
                break
            loose = loose or got
        M[:, : self.m] = A
        if margin <= LV_RTOL:
            # no certificate of infeasibility beyond the phase-1 accuracy: is there a verified
            # optimum (from the least-violating point the QP prefers, from kb, or from the
            # exact least-violating point, which no backend's state decides)?
            # Beside a certificate (margin > FEAS_RTOL) only an optimum whose rows hold to
            # rounding is one: FEAS_RTOL of the terms at a far input is no test (s <= -1 and
            # s >= -0.9999986 under a nominal of -3000: at u ~ (-1352, 1351), along the rows'
            # null space, their exact contradiction of 4.2e-6 is 5e-10 of the terms)
            near = cert or loose
            for start in self._starts(near.v if near is not None else v1, c, exact):
                opt = self.kkt.certify(k, A, c, start)
                if opt is not None and (
                    margin <= FEAS_RTOL or rows_hold(A, self._E, c, opt.v, ROUND_RTOL)
                ):
                    return self._result(opt, Status.FILTERED, iters, t0)
        if margin > FEAS_RTOL:
            log.append(
                f"infeasible: the least violation has a Farkas certificate (margin {margin:.3g} "
                "of its terms)"
            )
            if cert is None:  # the least-violating point itself (not the QP's preferred one)
                log.append(f"least-violation phase: relaxed QP {raw!r}, not verified")
                cert = self._lv_point(c, v1)
            return self._result(cert, Status.INFEASIBLE, iters, t0, "; ".join(log))
        if cert is None:
            log.append(f"least-violation phase: relaxed QP {raw!r}, not verified")
        log.append("feasible to rounding, but the optimum was not verified")
        return None

    def _infeasible_compiled(
        self, k: np.ndarray, A: np.ndarray, c: np.ndarray, t0: float, iters: int, why: str
    ) -> QPResult | None:
        """The least-violation phase in one compiled call (:mod:`cbfkit.qp.least_violation`);
        None when one of its checks did not pass (the general phase then decides)."""
        from .least_violation import infeasible_step

        cn, K = self.canon, self.kkt
        J0, fs, iw, info = self._lv  # type: ignore[misc]
        count = infeasible_step(
            cn.q,
            cn.G,
            cn.h_full if cn.capped else cn.h,
            cn.lb,
            cn.ub,
            cn.n,
            cn.kb,
            cn.Dinv,
            cn.scalars,
            cn.whiten,
            J0,
            cn.H,
            k,
            A,
            c,
            K.lo,
            K.hi,
            K._kc,
            K._dims,
            v := np.empty(self.m),
            K._act,
            fs,
            iw,
            info,
        )
        if count < 0:
            return None
        cert = Certified(v, tuple(K._act[:count].tolist()), 0)
        reason = self.compiled_infeasible_reason(float(info[0]), why)
        return self._result(cert, Status.INFEASIBLE, iters + int(info[2]), t0, reason)

    def _starts(self, v1: np.ndarray, c: np.ndarray, exact: bool) -> Iterator[np.ndarray]:
        """Starts of the exact active-set iteration for a QP feasible to rounding: ``v1``, the
        projected nominal, and (unless ``v1`` was it) the exact least-violating point."""
        yield v1
        yield self._start()
        if not exact:
            ve = self._exact_lv(c)
            if ve is not None:
                yield ve

    def _farkas_margin(self, c: np.ndarray, v1: np.ndarray, viol: np.ndarray) -> float:
        """How surely the rows and bounds admit no point (:func:`farkas_margin`), from the
        violations at the least-violating ``v1``; 0 when they give no certificate.

        At an exact least-violating point, ``y_i = viol_i / n_i^2`` (``n_i`` the canonical row
        norms) are Farkas multipliers: the least-squares optimality balances ``M^T y`` by the
        bounds alone. Computed violations carry the rows' rounding, so ``M^T y`` may miss zero
        on a column without the bound to balance it; ``y`` is then projected (in the rows'
        normalised units, on its support) onto the combinations that leave those columns
        exactly at zero, and that non-negative ``y`` is the candidate. Any ``y >= 0`` that
        passes is a proof: the margin is a property of the QP in the rows' own units, not of
        ``v1``, so a huge nominal's pull cannot hide a contradiction.
        """
        K, cn = self.kkt, self.canon
        M, n = K.M, cn.n
        # a violation within the rounding of its row's terms carries no information
        noise = 8.0 * (K.nv + 1) * np.finfo(float).eps * row_scale(M, c, v1)
        y = np.where(viol > noise, viol, 0.0) / (n * n)
        # a row with a negligible share of the combination's terms only spoils it (y = 5e-20
        # on a met row beside 6.5 on a violated void row points a column to its unbounded side)
        share = y * row_scale(M, c, v1)
        y = np.where(share >= 1e-12 * share.sum(), y, 0.0)
        S = np.flatnonzero(y > 0.0)
        if not S.size:
            return 0.0
        plain = farkas_margin(M, c, K.lo, K.hi, y)
        a = M[S].T @ y[S]
        size = np.abs(M[S]).T @ y[S]
        moved = np.abs(M[S]).T @ (noise[S] / (n[S] * n[S]))  # how far rounding may move a
        # columns whose combination must vanish: no bound on the side a points to, or a
        # combination within rounding (which a far bound would otherwise multiply)
        Z = np.flatnonzero(
            ((a > 0.0) & ~np.isfinite(K.hi))
            | ((a < 0.0) & ~np.isfinite(K.lo))
            | ((a != 0.0) & (np.abs(a) <= 1e-6 * size + moved))
        )
        best = plain
        # then, if that fails, every column's combination left at zero: a least-violating
        # point known only to 3e-6 of its violations (an interior-point phase 1 on rows with a
        # null direction) leaves a 1e-12 combination that a bound of 0.5 makes decisive
        for second, cols in enumerate((Z, np.flatnonzero(a != 0.0))):
            if not cols.size or (second and best > 0.0):
                continue
            N = (M[S][:, cols] / n[S, None]).T  # (|cols|, |S|): combinations of normalised rows
            w = y[S] * n[S]
            for _ in range(2):  # the second pass removes what rounding left of the first
                x, *_ = np.linalg.lstsq(N, N @ w, rcond=None)  # the part of w moving cols
                w = w - x
            # any y >= 0 is a candidate (the margin decides): a rounding-sized negative left
            # by the projection (a violated void row beside a met row) is taken as zero
            yp = np.zeros_like(y)
            yp[S] = np.maximum(w, 0.0) / n[S]
            best = max(best, farkas_margin(M, c, K.lo, K.hi, yp))
        return best

    def _lv_point(self, c: np.ndarray, v: np.ndarray) -> Certified:
        """``v`` as an INFEASIBLE answer: its violated and binding rows, its bounds."""
        K = self.kkt
        r = K.M @ v + c
        rows = np.flatnonzero(r <= FEAS_RTOL * row_scale(K.M, c, v)).tolist()
        lower = np.flatnonzero(v <= K.lo).tolist()
        upper = np.flatnonzero(v >= K.hi).tolist()
        return Certified(v, K._encode(rows, lower, upper), 0)

    def _lv_point_of_phase1(
        self, A: np.ndarray, c: np.ndarray, log: list[str]
    ) -> tuple[np.ndarray | None, bool]:
        """An exact least-violating point, and whether it came from :meth:`_exact_lv`.

        The persistent phase-1 backend (warm, cheap) is asked first; its point is kept when it
        satisfies the least-squares optimality conditions to rounding (:func:`lsq_optimal`: an
        active-set phase 1, or a polished interior-point one). Otherwise the exact bounded least
        squares decides, independent of the backend; the reference's two phases are the last
        resort.
        """
        cn = self.canon
        v1 = self._phase1_point(log)
        if v1 is not None:
            if not self.layout.na:
                v1 = self._polish_lv(A, c, v1)
            z1 = np.minimum(np.maximum(self._canonical(v1), cn.lb), cn.ub)
            # at its bounds exactly: the map back from a far centre rounds them (u <= 0.5 from
            # k = -1.5e10 came back as 0.49999809, least-violating in the canonical units only)
            K = self.kkt
            v1 = np.where(z1 <= cn.lb, K.lo, np.where(z1 >= cn.ub, K.hi, v1))
            if lsq_optimal(cn.G, cn.h, cn.lb, cn.ub, z1) and self._lsq_optimal_in_rows(c, v1):
                return v1, False
        ve = self._exact_lv(c)
        if ve is not None:
            return ve, True
        log.append("exact least-violation phase: no answer")
        return (v1 if v1 is not None else self._reference_lv(log)), False

    def _lsq_optimal_in_rows(self, c: np.ndarray, v: np.ndarray) -> bool:
        """:func:`lsq_optimal` in the rows' own units: the gradient of the summed squared
        whitened violations ``sum_i (viol_i / n_i)^2`` vanishes on the free entries of ``v`` and
        points out of the box at its bounds, each entry against its own terms."""
        K, n = self.kkt, self.canon.n
        w = self._violations(c, v) / (n * n)
        g = K.M.T @ w
        tol = 1e-9 * (np.abs(K.M).T @ w)
        at_lo, at_hi = v <= K.lo, v >= K.hi
        free = ~(at_lo | at_hi)
        lo_only, hi_only = at_lo & ~at_hi, at_hi & ~at_lo
        return not (
            np.any(np.abs(g[free]) > tol[free])
            or np.any(g[lo_only] > tol[lo_only])
            or np.any(g[hi_only] < -tol[hi_only])
        )

    def _violations(self, c: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Each row's violation at ``v`` [row units]; a void row's is fixed by its offset."""
        cn = self.canon
        viol = np.maximum(-(self.kkt.M @ v + c), 0.0)
        if cn.void.any():
            viol[cn.void] = np.maximum(-c[cn.void], 0.0)
        return viol

    def _canonical(self, v: np.ndarray) -> np.ndarray:
        """The canonical ``z`` of ``v = (u, a)`` in the rows' units (the inverse of
        :meth:`~cbfkit.qp.canonical.Canonical.original`)."""
        cn, m = self.canon, self.m
        z = np.empty(cn.nz)
        z[:m] = (v[:m] - cn.kb) * (cn.D if cn.whiten else 1.0) / cn.s
        z[m:] = v[m:] / (cn.s * cn.cs)
        return z

    def _exact_lv(self, c: np.ndarray) -> np.ndarray | None:
        """An exact least-violating point (rows' units), independent of the backend: the
        least squares of the whitened violations ``(M v + c)_- / n_i`` within the bounds, by
        :func:`least_violation_lsq` on the uncentred rows, so that its point has the smallest
        terms and its violations (the Farkas multipliers, :meth:`_farkas_margin`) are exact to
        the rows' rounding; None when it did not converge."""
        K = self.kkt
        return least_violation_lsq(K.M, c, self.canon.n, K.lo, K.hi)

    def _start(self) -> np.ndarray:
        """The start of the exact active-set iteration: the nominal projected onto the bounds,
        auxiliary columns at zero."""
        return np.concatenate([self.canon.kb, np.zeros(self.layout.na)])

    def _polish_lv(self, A: np.ndarray, c: np.ndarray, u1: np.ndarray) -> np.ndarray:
        """The exact least-violating point on the active sets of a phase-1 answer ``u1``.

        An interior-point phase 1 is only ``O(sqrt(mu))`` accurate at the kinks of the
        violation; on the sets it found (violated rows, rows at their boundary, inputs at a
        bound) the least squares problem is solved exactly. The polished point is kept only if
        it stays within the bounds and its summed squared (whitened) violation is not larger.
        """
        L, cn = self.layout, self.canon
        w = 1.0 / (cn.n * cn.n)
        r = A @ u1 + c
        sc = row_scale(A, c, u1)
        V = np.flatnonzero(r < -1e-9 * sc)
        E = np.flatnonzero(np.abs(r) <= 1e-9 * sc)
        at = (u1 <= L.lb + 1e-12 * np.abs(u1)) | (u1 >= L.ub - 1e-12 * np.abs(u1))
        F = np.flatnonzero(~at)
        if not V.size or not F.size:
            return u1
        AV = A[np.ix_(V, F)] * np.sqrt(w[V])[:, None]
        bV = -(A[V] @ np.where(at, u1, 0.0) + c[V]) * np.sqrt(w[V])
        AE = A[np.ix_(E, F)]
        bE = -(A[E] @ np.where(at, u1, 0.0) + c[E])
        nf, ne = F.size, E.size
        K = np.zeros((nf + ne, nf + ne))
        K[:nf, :nf] = AV.T @ AV
        K[:nf, nf:] = AE.T
        K[nf:, :nf] = AE
        rhs = np.concatenate([AV.T @ bV, bE])
        try:
            sol = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            return u1
        u = u1.copy()
        u[F] = sol[:nf]
        if not (np.all(np.isfinite(u)) and np.all(u >= L.lb) and np.all(u <= L.ub)):
            return u1

        def lv(x: np.ndarray) -> float:
            return float(np.sum(w * np.maximum(-(A @ x + c), 0.0) ** 2))

        return u if lv(u) <= lv(u1) * (1.0 + 1e-12) else u1

    def _phase1_point(self, log: list[str]) -> np.ndarray | None:
        """A least-violating point ``v`` (rows' units): ``min ||sigma||^2`` over ``G z - sigma
        <= h`` within the bounds, by a persistent backend of this filter's kind (DAQP for one that
        needs a definite Hessian)."""
        cn = self.canon
        nz, nr = cn.nz, cn.nr
        if self._phase1 is None:
            from .backends import make

            H1 = np.zeros((nz + nr, nz + nr))
            H1[nz:, nz:] = np.eye(nr)
            # phase 1's Hessian is singular: a backend that needs a definite one hands phase 1
            # to DAQP (a dependency), at its defaults
            definite = registry.info(self.name).definite
            name, opts = ("daqp", None) if definite else (self.name, self._options)
            try:
                self._phase1 = make(name, H1, nr, opts)
            except (ValueError, SolverError) as exc:  # this backend cannot: the reference can
                log.append(f"no phase-1 backend ({type(exc).__name__}: {exc})")
                self._phase1 = False
            self._G1 = np.zeros((nr, nz + nr))
            self._G1[:, nz:] = -np.eye(nr)
            self._q1 = np.zeros(nz + nr)
            self._lb1 = np.zeros(nz + nr)
            self._ub1 = np.full(nz + nr, np.inf)
        if self._phase1 is False:
            return None
        G1 = self._G1
        G1[:, :nz] = cn.G
        self._lb1[:nz] = cn.lb
        self._ub1[:nz] = cn.ub
        try:
            z1, _y, outcome, raw, _it, _ = self._phase1.attempt(
                self._q1, G1, cn.h, self._lb1, self._ub1
            )
        except SolverError as exc:
            outcome, raw, z1 = base.FAILED, str(exc), None
        if outcome != base.SOLVED:
            log.append(f"phase 1: {raw!r}")
            return None
        zz = np.minimum(np.maximum(z1[:nz], cn.lb), cn.ub)  # type: ignore[index]
        return cn.original(zz)

    def _reference_lv(self, log: list[str]) -> np.ndarray | None:
        """A least-violating point by the reference solver (Clarabel, two exact phases)."""
        cn = self.canon
        try:
            zr, _ = base.least_violating(cn.H, cn.q, cn.G, cn.h, cn.lb, cn.ub)
        except SolverError as exc:
            log.append(f"least-violation phase failed; reference: {exc}")
            return None
        return cn.original(zr)

    def _reference(
        self, k: np.ndarray, A: np.ndarray, c: np.ndarray, t0: float, iters: int, log: list[str]
    ) -> QPResult:
        """The reference solver on the canonical data (module docstring, steps 4-5)."""
        cn = self.canon
        cn.fill(k, A, c)  # the least-violation phase may have relaxed it
        cn.uncap()
        z, _y, outcome, raw, _it, _ = base.reference_solve(cn.H, cn.q, cn.G, cn.h, cn.lb, cn.ub)
        if outcome == base.SOLVED and z is not None and np.all(np.isfinite(z)):
            v = cn.original(z)
            cert = self.kkt.certify(k, A, c, v)
            if cert is not None:
                self._warn_once(log)
                return self._result(cert, Status.FILTERED, iters, t0)
            log.append(f"reference: {raw!r}, not verified in the rows' units")
        else:
            v = None
            log.append(f"reference: {base._OUTCOME_NAMES[outcome]} ({raw!r})")
        # last: the exact active-set iteration alone, from the projected nominal
        cert = self.kkt.certify(k, A, c, self._start())
        if cert is not None:
            self._warn_once(log)
            return self._result(cert, Status.FILTERED, iters, t0)
        return self._failed(k, None if v is None else v[: self.m], t0, iters, "; ".join(log))

    # --- results -----------------------------------------------------------------------------

    def certified(
        self,
        v: np.ndarray,
        active: tuple[int, ...],
        iterations: int,
        seconds: float,
        status: Status = Status.FILTERED,
        reason: str = "",
    ) -> QPResult:
        """The result of an answer ``v = (u, a)`` certified by the caller's compiled step
        (:func:`cbfkit.filter.qpstep.solve_step`: the same checks as this chain's first link,
        or as :mod:`cbfkit.qp.least_violation` for INFEASIBLE) in ``seconds`` [s]; ``v`` is
        copied."""
        res = self._result(Certified(v.copy(), active, 0), status, iterations, 0.0, reason)
        res.solve_time = seconds
        return res

    def compiled_infeasible_reason(self, margin: float, why: str = "") -> str:
        """The reason of an INFEASIBLE step certified by the compiled least-violation link
        (``why``: what sent the step there, by default the solver's claim)."""
        why = why or f"{self.name}: claims infeasible ('infeasible (no step)')"
        return (
            f"{why}; infeasible: the least violation has a Farkas certificate (margin "
            f"{margin:.3g} of its terms)"
        )

    def _result(
        self, cert: Certified, status: Status, iters: int, t0: float, reason: str = ""
    ) -> QPResult:
        m, L = self.m, self.layout
        v = cert.v  # a fresh array of each certification: its parts need no copy
        active = cert.active
        if L.na:
            aux = v[m:]
            if L.slack_cols.size and np.any(aux[L.slack_cols] > 0.0):
                if status is Status.FILTERED:
                    status = Status.RELAXED
                # a relaxed row counts as active
                used = {int(L.slack_rows[i]) for i, j in enumerate(L.slack_cols) if aux[j] > 0.0}
                active = tuple(sorted(used.union(active)))
            u = v[:m]
        else:
            aux, u = _NO_AUX, v
        return QPResult(
            u,
            status,
            aux,
            active,
            iters + cert.iterations,
            time.perf_counter() - t0,
            reason,
        )

    def _failed(
        self, k: np.ndarray, u: np.ndarray | None, t0: float, iters: int, reason: str
    ) -> QPResult:
        L = self.layout
        if u is None or not np.all(np.isfinite(u)):
            u = np.minimum(np.maximum(k, L.lb), L.ub)
        else:
            u = np.minimum(np.maximum(u, L.lb), L.ub)
        aux = np.maximum(np.zeros(L.na), np.where(np.isfinite(L.lower), L.lower, 0.0))
        return QPResult(u, Status.FAILED, aux, (), iters, time.perf_counter() - t0, reason)

    def _over(self, t0: float) -> bool:
        return self.time_limit is not None and time.perf_counter() - t0 > self.time_limit

    def _budget_reason(self, t0: float) -> str:
        return (
            f"backend {self.name!r} exceeded the time limit of {self.time_limit:g} s "
            f"({time.perf_counter() - t0:.3g} s). Fix: raise time_limit=, or use a faster "
            "solver (solver='auto' picks the fastest installed)."
        )

    def _warn_once(self, log: list[str]) -> None:
        if self._warned:
            return
        self._warned = True
        warnings.warn(
            f"backend {self.name!r} gave no verified answer ({'; '.join(log)}); the answer came "
            "from another solver (the reference solver, or cbfkit's exact dual active-set solver "
            "for a definite QP). This warning is issued once per filter: if it recurs, "
            f"use another solver or tighter options for {self.name!r}.",
            CBFKitWarning,
            stacklevel=4,
        )


# --- the exact least violation --------------------------------------------------------------


def lsq_optimal(
    G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray, z: np.ndarray
) -> bool:
    """Whether ``z`` (within the bounds) minimises ``0.5 sum_i max(0, G_i z - h_i)^2`` over
    ``lb <= z <= ub`` to rounding: the gradient ``G^T e`` (``e`` the violations) vanishes on
    the free entries and points into the box at the bounds, each entry judged against its
    own terms ``|G|^T e`` (a violation within the rounding of its row's terms is none)."""
    e = G @ z - h
    e = np.where(e > 8.0 * (z.size + 1) * np.finfo(float).eps * row_scale(G, h, z), e, 0.0)
    g = G.T @ e
    tol = 1e-9 * (np.abs(G).T @ e)
    at_lo, at_hi = z <= lb, z >= ub
    free = ~(at_lo | at_hi)
    return not (
        np.any(np.abs(g[free]) > tol[free])
        or np.any(g[at_lo & ~at_hi] < -tol[at_lo & ~at_hi])
        or np.any(g[at_hi & ~at_lo] > tol[at_hi & ~at_lo])
    )
