"""DAQP backend: a persistent ``daqp.Model``, updated in place at every step.

DAQP (Arnström, Bemporad and Axehill 2022) is a dual active-set solver for small dense QPs:
exact up to rounding once its working set is right, and the fastest backend here. Its form is
``blower <= [z; G z] <= bupper`` (the first nz entries are simple bounds), so two preallocated
stacks ``[ub; h]`` and ``[lb; -inf]`` are refilled in place (three copies) and the model is
updated with ``Model.update(f=q, A=G, bupper, blower)``; it is set up at the first solve (and
again after a rejected update or for a cold re-solve). A caller that keeps the stacks itself
(:meth:`~cbfkit.qp.backends.base.Backend.bind`, the filter's canonical form does) saves the
copies.

Settings (defaults of this module, DAQP 0.11 names): ``primal_tol = 1e-9`` (DAQP's default is
1e-6) and ``eta_prox = 1e-12`` (DAQP's default -1, automatic); the rest at DAQP's defaults
(``iter_limit = 10000``, automatic proximal regularisation ``eps_prox < 0`` for the singular H of
l1-slack columns). Evidence, against an exact active-set enumeration
(``max ||z - z*|| / max(1, ||z*||)``): at ``primal_tol = 1e-6`` a constraint violated by less
than 1e-6 never enters the working set, and the error reached 1.3e-6 on a family of
near-degenerate QPs (nearly parallel and duplicate rows, weakly active rows and bounds; 152
feasible QPs) and 3.9e-7 with slack columns; at 1e-9 the maxima are 5.8e-11 (near-degenerate)
and 1.7e-10 (270 random canonical QPs, nz in {1, 2, 4}, nc <= 6, with and without bounds and
slack columns). With slack columns and a warm start, DAQP's proximal iterations stopped early
at the automatic ``eta_prox``: 4.8e-7 on a filter's step sequence (3.5e-6 in the filter's
units), 3.6e-11 at ``eta_prox = 1e-12`` (about one more iteration per step).

Warm start: ``update`` without ``sense`` starts from the previous working set. On pools of
steps that alternate between an active and an inactive constraint it needs more iterations
than a reset (mean 1.8 vs 1.4 at (nz, nc) = (1, 2), 3.4 vs 2.2 at (10, 20)) but is not slower
(median 7.8 vs 9.2 us and 11.1 vs 11.5 us: resetting costs an extra argument), and the answer
is always re-derived from a fresh factorisation of the new data, so it cannot be stale. It is
kept (slowly varying closed-loop steps are its favourable case).

Traps: DAQP silently ignores unknown setting names (checked here against
``Model().settings`` at ``make()``); its ``setup`` needs a writable H (a private copy is
kept); ``setup``/``update`` can reject a problem with a negative exit flag (seen on
infeasible QPs with duplicate rows), which is reported, not solved. DAQP 0.11 returns fresh
arrays from ``solve()`` (checked: no aliasing between calls), so no copy is made.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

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

_FLAGS = {
    2: "soft optimal",
    1: "optimal",
    -1: "primal infeasible",
    -2: "cycling detected",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "nonconvex",
    -6: "initial working set overdetermined",
    -7: "time limit",
}


class DaqpBackend(Backend):
    """DAQP through one persistent ``daqp.Model`` (see the module docstring)."""

    name: ClassVar[str] = "daqp"
    defaults: ClassVar[dict[str, Any]] = {"primal_tol": 1e-9, "eta_prox": 1e-12}

    def _setup(self) -> None:
        import daqp

        model = daqp.Model()
        check_option_names(self.name, self.options, frozenset(model.settings))
        try:
            model.settings = dict(self.options)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"invalid option value for backend 'daqp' in {self.options!r}: {exc}. DAQP "
                "settings are numbers (see daqp.Model().settings)."
            ) from exc
        self.native = model
        nz, nc = self.nz, self.nc
        self._own_bu = self._bu = np.empty(nz + nc)
        self._own_bl = self._bl = np.full(nz + nc, -np.inf)
        self._bu_box = self._bu[:nz]
        self._bu_row = self._bu[nz:]
        self._bl_box = self._bl[:nz]
        self._sense = np.zeros(nz + nc, dtype=np.intc)
        self._H = np.array(self.H)  # DAQP's setup takes a writable buffer
        self._ready = False

    def _solve(
        self, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> Attempt:
        self._fill(h, lb, ub)
        if not self._ready:
            return self._setup_solve(q, G)
        model = self.native
        t0 = time.perf_counter()
        try:
            flag = model.update(f=q, A=G, bupper=self._bu, blower=self._bl)
            if flag >= 0:
                x, _fval, flag, info = model.solve()
                if flag == 1:
                    return (
                        x,
                        info["lam"][self.nz :],
                        SOLVED,
                        "1 (optimal)",
                        info["iterations"],
                        time.perf_counter() - t0,
                    )
                it = info["iterations"]
            else:  # rejected at update: set up again at the next step
                self._ready = False
                it = 0
        except Exception as exc:
            raise self._raise(exc, "update/solve") from exc
        return self._outcome(flag, it, time.perf_counter() - t0)

    def _setup_solve(self, q: FloatArray, G: FloatArray) -> Attempt:
        """Set the model up from scratch (first step, cold re-solve) and solve."""
        model = self.native
        t0 = time.perf_counter()
        try:
            flag = model.setup(self._H, q, G, self._bu, self._bl, self._sense)[0]
            it = 0
            if flag >= 0:  # a negative flag: rejected at setup (e.g. a presolve infeasibility)
                self._ready = True
                x, _fval, flag, info = model.solve()
                it = info["iterations"]
        except Exception as exc:
            raise self._raise(exc, "setup/solve") from exc
        dt = time.perf_counter() - t0
        if flag == 1:
            return x, info["lam"][self.nz :], SOLVED, "1 (optimal)", it, dt
        return self._outcome(flag, it, dt)

    @staticmethod
    def _outcome(flag: int, it: int, dt: float) -> Attempt:
        raw = f"{flag} ({_FLAGS.get(flag, 'unknown')})"
        outcome = CLAIMS_INFEASIBLE if flag == -1 else LIMIT if flag in (-4, -7, -2) else FAILED
        return None, None, outcome, raw, it, dt

    def _solve_cold(
        self, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> Attempt:
        self._fill(h, lb, ub)
        return self._setup_solve(q, G)

    def _fill(self, h: FloatArray, lb: FloatArray, ub: FloatArray) -> None:
        """Point at the stacked bounds ``[ub; h]`` and ``[lb; -inf]``: the caller's bound views
        when these are its arrays (:meth:`bind`), else this backend's own, refilled."""
        stacks = self._bound_stacks(h, lb, ub)
        if stacks is not None:
            self._bu, self._bl = stacks
            return
        self._bu, self._bl = self._own_bu, self._own_bl
        self._bu_box[...] = ub
        self._bu_row[...] = h
        self._bl_box[...] = lb
