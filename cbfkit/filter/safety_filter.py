"""The safety filter: the minimally invasive CBF-QP (seed paper eq. 14) at every control step.

    u*(x) = argmin_u (u - k(x))^T P (u - k(x))
            s.t.  Lf_psi_i + Lg_psi_i u + Le_psi_i w + alpha_r(psi_i) >= margin_i   (barrier i)
                  u_min <= u <= u_max                                                (optional)

Everything symbolic happens in the constructor: the HOCBF rows of every barrier are derived
(:mod:`cbfkit.symbolic.lie`) and compiled with the nominal law and the disturbance model into
one function of the state (:mod:`cbfkit.filter.rows`); the QP's fixed part (weight, bounds,
auxiliary columns such as l1 slacks) becomes a :class:`~cbfkit.qp.problem.Layout` and the solver
is chosen by name (:mod:`cbfkit.qp.registry`). A step evaluates the rows, returns the nominal
input exactly (status ``NOMINAL``) when it already satisfies every row and bound, and otherwise
asks the solver, whose answer is verified before it is returned (:mod:`cbfkit.qp.pipeline`).

Infeasible steps are never hidden: by default :class:`~cbfkit.errors.InfeasibleError` is raised
(and :class:`~cbfkit.errors.SolverError` when no answer could be verified); with
``on_infeasible="status"`` the result has status ``INFEASIBLE`` (the least-violating input
within the bounds) or ``FAILED`` (with the reason).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, cast

import numpy as np
import sympy as sp

from .. import qp
from ..errors import (
    BarrierError,
    DimensionError,
    InfeasibleError,
    ParameterError,
    SolverError,
)
from ..qp.result import QPResult
from ..symbolic.barriers import Barrier
from ..symbolic.lie import HOCBFRow, hocbf_row
from ..symbolic.systems import ControlAffineSystem
from . import checks
from .batch import solve_batch
from .clf import CLFInterval, CLFTerms, check_clfs
from .disturbances import Estimated, check_model
from .fastpath import clip_function, no_clip
from .result import FilterResult, Status
from .rows import CompiledRows, nominal_exprs

_F64 = np.dtype(np.float64)
_EMPTY = np.zeros(0)  # an absent run-time argument of the compiled step (size 0: immutable)
_NOMINAL = 0  # cbfkit.filter.qpstep.NOMINAL (qpstep imports numba: imported with the filter)
_new_result = tuple.__new__  # a FilterResult from a tuple, without the NamedTuple's __new__

__all__ = ["FilterResult", "SafetyFilter", "Status"]

_STATUS = tuple(Status)


class SafetyFilter:
    """A CBF safety filter over a nominal controller.

    Args:
        system: The control-affine plant.
        barriers: One :class:`~cbfkit.Barrier` or a sequence of them (distinct names).
        nominal: The nominal law k(x): a sympy expression (m = 1) or a sequence/Matrix of m
            expressions in the states and parameters (compiled with the rows), or a callable
            ``(t, x) -> u`` returning m numbers. Optional with CLFs (``k = 0``).
        clfs: One :class:`~cbfkit.CLF` or a sequence of them: each adds a decrease row relaxed
            by a slack priced ``penalty * delta**2`` (the CLF-CBF QP, :mod:`cbfkit.filter.clf`).
        weight: The QP's symmetric positive definite weight P, shape (m, m), or a positive number
            (times the identity); identity when None.
        solver: A name from :func:`cbfkit.solvers`: ``"auto"`` (exact where it applies, else the
            fastest accurate installed backend), ``"interval"``, ``"closed_form"``, or any
            qpsolvers backend name (``"daqp"``, ``"osqp"``, ``"clarabel"``, ``"proxqp"``, ...).
        input_bounds: ``(u_min, u_max)``, each m numbers (or one number for all); ``-inf``/``inf``
            allowed.
        slack: l1 penalty on a slack relaxing each row: one positive number, or one per barrier
            (``inf`` keeps that row hard). Off (all hard) when None.
        on_infeasible: ``"raise"`` (default: :class:`~cbfkit.errors.InfeasibleError`, or
            :class:`~cbfkit.errors.SolverError` when nothing could be verified) or ``"status"``
            (return results with status ``INFEASIBLE`` or ``FAILED``).
        disturbance: How ``w`` is treated (:mod:`cbfkit.filter.disturbances`): None (``w = 0``),
            ``"known"``, :class:`~cbfkit.Estimated` or :class:`~cbfkit.Bounded`.
        solver_options: Native settings of the QP backend, merged over cbfkit's defaults.
        params: Parameter values overriding the system's (nothing is re-derived).
        cse: Share common subexpressions in the compiled rows.
        time_limit: Per-step budget of the QP backend [s] (None: off). Passed to the backend's
            own limit where it has one and checked after each call: a step over budget is
            ``FAILED`` with the reason.

    Raises:
        BarrierError: (or RelativeDegreeError, DimensionError, ParameterError, SymbolError,
            ExpressionError, SolverNotFound) at construction, with the reason and the fix.
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        barriers: Barrier | Sequence[Barrier],
        *,
        nominal: Any = None,
        clfs: Any = None,
        weight: Any = None,
        solver: str = "auto",
        input_bounds: tuple[Any, Any] | None = None,
        slack: float | Sequence[float] | None = None,
        on_infeasible: str = "raise",
        disturbance: Any = None,
        solver_options: Mapping[str, Any] | None = None,
        params: Mapping[Any, float] | None = None,
        cse: bool = True,
        time_limit: float | None = None,
    ) -> None:
        if not isinstance(system, ControlAffineSystem):
            raise TypeError(f"system must be a cbfkit.ControlAffineSystem; got {type(system)}.")
        self.system = system.with_params(params) if params else system
        self.barriers = checks.barriers(barriers)
        self.m, self.n, self.nb = system.m, system.n, len(self.barriers)
        if on_infeasible not in ("raise", "status"):
            raise ParameterError(
                f"on_infeasible must be 'raise' or 'status'; got {on_infeasible!r}."
            )
        self.on_infeasible = on_infeasible
        self.disturbance = check_model(disturbance)
        self.P = checks.weight(weight, self.m)
        self.u_min, self.u_max = checks.bounds(input_bounds, self.m)
        self.rho = checks.slack(slack, self.nb)
        self.time_limit = checks.time_limit(time_limit)
        options = checks.solver_options(solver_options)
        names = [b.name for b in self.barriers]
        # CLFs (cbfkit.filter.clf): one row after the barrier rows and one column each
        self.clfs = check_clfs(clfs, names)
        self._clf = (
            CLFTerms(self.system, self.clfs, self.disturbance, self.nb, cse) if self.clfs else None
        )
        if nominal is None and self.clfs:
            nominal = [sp.Integer(0)] * self.m  # the CLF-CBF QP of the papers: k = 0
        clf_cols = self._clf.columns() if self._clf is not None else ()
        # the QP's rows and columns are assembled here, once (cbfkit.qp.problem)
        self.layout = qp.Layout(
            self.P,
            self.u_min,
            self.u_max,
            self.nb + len(clf_cols),
            (*qp.slack_columns(self.rho, names), *clf_cols),
        )
        # the solver first: a name that does not apply fails before any derivation
        try:
            self._solver: Any = (
                CLFInterval(self.layout, self.nb)
                if self.clfs and self.m == 1 and solver in ("auto", "interval")
                else qp.make_solver(solver, self.layout, options, self.time_limit)
            )
        except ValueError as exc:  # a backend's refusal of an option
            if isinstance(exc, ParameterError):
                raise
            raise ParameterError(f"solver_options: {exc}") from exc
        if self._solver.exact and options:
            raise ParameterError(
                f"solver_options={options!r} were given, but solver {self._solver.name!r} is an "
                "exact form without settings. Fix: drop solver_options, or choose a QP backend."
            )
        self.solver = self._solver.name
        self.rows: tuple[HOCBFRow, ...] = tuple(hocbf_row(self.system, b) for b in self.barriers)
        self._check_disturbance_order()
        self.psi_names = tuple(f"{row.name}.psi{i}" for row in self.rows for i in range(row.order))
        k_exprs = nominal_exprs(nominal, self.system)
        self._nominal_fn: Any = nominal if k_exprs is None else None
        self._k_symbolic = k_exprs is not None
        self._rows = CompiledRows(
            self.system,
            self.rows,
            k_exprs,
            self.disturbance,
            not self._solver.exact and not self.clfs,
            cse,
            use_tape=self.solver != "interval",  # the one-input path stays on Python floats
        )
        self._w_runtime = self._rows.w_runtime
        self._float_path = self.solver == "interval"
        self._use_tape = self._rows.tape is not None
        self._m_shape = (self.m,)
        self._plain: Any = None  # a cbfkit.filter.qpstep.PlainStep
        self._one_call: Any = None  # the same, when it also solves and certifies
        self._x_shape = (self.n,)
        if isinstance(self._solver, qp.QPSolver) and self._use_tape and not self.clfs:
            from ..qp.kernels import all_finite
            from . import qpstep

            self._plain = qpstep.PlainStep(self._rows, self._solver)
            self._all_finite = all_finite
            if self._plain.solves:
                self._one_call = self._plain
                self._solve_step = qpstep.solve_step
                self._names_of: dict[bytes, tuple[str, ...]] = {}
        self._cse = cse  # the fused observed step (fastpath.observed_step) compiles alike
        self._fused = (
            self._float_path
            and not self._solver.soft
            and self._k_symbolic
            and not self._w_runtime
            and not self.clfs
        )
        lb0, ub0 = float(self.u_min[0]), float(self.u_max[0])
        self._clip_fn: Any = clip_function(self._rows, lb0, ub0, cse) if self._fused else no_clip
        self._sim_fn: Any = (
            clip_function(self._rows, lb0, ub0, cse, with_psi=True) if self._fused else None
        )
        self._prepare_fused()
        self._constraint_names = (
            *names,
            *(c.name for c in self.clfs),
            *(f"u_min[{u}]" for u in system.inputs),
            *(f"u_max[{u}]" for u in system.inputs),
        )
        self._lb_list, self._ub_list = self.u_min.tolist(), self.u_max.tolist()
        self._state_names = [str(s) for s in self.system.states]
        self._no_slack = np.zeros(self.nb)
        self._no_slack.flags.writeable = False  # shared by every result without slack
        self._no_clf = np.zeros(0)
        self._no_clf.flags.writeable = False
        if self._one_call is not None:
            one = self._one_call
            self._one_call_parts = (
                self._solve_step,
                one.args,
                self._rows.k,
                self._rows.psi,
                one.v,
                one._act,
                one._wo,
                one.CERTIFIED,
                one.INFEASIBLE,
                self._no_slack,
                self._no_clf,
            )

    def _check_disturbance_order(self) -> None:
        if self.disturbance is None:
            return
        for row in self.rows:
            if row.early_disturbance:
                raise BarrierError(
                    f"barrier {row.name!r} (relative degree {row.order}): the disturbance enters "
                    f"psi_{row.early_disturbance[0] + 1} already, before the input does, so the "
                    f"HOCBF row would need derivatives of w. Fix: model w as states (e.g. a "
                    f"wave-force model), or use disturbance=None (w = 0 assumed)."
                )

    def _prepare_fused(self) -> None:
        p = self._rows.p
        self._clip_consts = self._clip_fn.prepare(p) if self._fused else None
        self._sim_consts = self._sim_fn.prepare(p) if self._sim_fn is not None else None

    # --- public views ----------------------------------------------------------------------

    @property
    def params(self) -> dict[sp.Symbol, float]:
        """Current parameter values."""
        return dict(zip(self._rows.param_syms, self._rows.p, strict=True))

    def update_params(self, params: Mapping[Any, float]) -> None:
        """Change parameter values in place (nothing is re-derived or re-compiled).

        Raises:
            ParameterError: an unknown parameter or a non-finite value.
        """
        self.system = self.system.with_params(params)
        self._rows.prepare([self.system.params[s] for s in self._rows.param_syms])
        if self._clf is not None:
            self._clf.update_params(self.system.params)
        self._prepare_fused()

    @property
    def disturbance_known(self) -> bool:
        """True when the filter expects the true ``w`` at each call (``disturbance="known"``)."""
        return self.disturbance == "known"

    # --- per step --------------------------------------------------------------------------

    def _state(self, x: Any) -> list[float]:
        xs = checks.state(x, self.n, self._state_names)
        if not math.isfinite(sum(xs)):
            raise self._nonfinite(xs, "")
        return xs

    def _nonfinite(self, xs: list[float], where: str) -> DimensionError:
        bad = [str(s) for s, v in zip(self.system.states, xs, strict=True) if not math.isfinite(v)]
        if bad:
            return DimensionError(
                f"state x has non-finite entries {bad} (x = {xs}){where}. Fix: check the "
                f"estimator or simulation that produced it."
            )
        return DimensionError(
            f"the barrier rows are not finite at x = {xs}{where} (overflow or a singular "
            f"expression at this state). Fix: check the model's domain."
        )

    def _nominal(
        self, xs: list[float], vals: tuple[float, ...] | None, t: float, u_nominal: Any
    ) -> Any:
        """k as a list of m finite floats (``vals``: the rows' outputs, None to read the
        buffer)."""
        if u_nominal is not None:
            k = checks.float_array(u_nominal, (self.m,), "u_nominal").tolist()
        elif self._k_symbolic:
            kv = self._rows.k_in_vals
            if kv is not None and vals is not None:
                return [vals[i] for i in kv]
            return self._rows.k.tolist()
        else:
            k = checks.float_array(
                self._nominal_fn(t, np.array(xs)), (self.m,), "nominal(t, x)"
            ).tolist()
        if not math.isfinite(sum(k)):
            raise DimensionError(
                f"the nominal input is not finite at x = {xs}: k = {k}. Fix: check the nominal "
                "law (or the u_nominal passed)."
            )
        return k

    def _runtime_w(self, xs: list[float], t: float, w: Any) -> np.ndarray | None:
        """This step's ``w`` when the model needs one at run time (known, callable estimate)."""
        if not self._w_runtime:
            if w is not None:
                raise self._unused_w(w)
            return None
        q = self._rows.qe
        if self.disturbance == "known":
            if w is None:
                raise DimensionError(
                    "this filter has disturbance='known': pass w to each call "
                    f"(flt.solve(x, w=...), {q} number(s)); cbfkit.simulate does it for you."
                )
            wv = checks.float_array(w, (q,), "w")
        else:  # Estimated with a callable (t, x) -> w
            if w is not None:
                raise self._unused_w(w)
            model = cast(Estimated, self.disturbance)
            wv = checks.float_array(model.estimate(t, np.array(xs)), (q,), "Estimated(t, x)")
        if not math.isfinite(sum(wv.tolist())):  # NaN or inf anywhere (cheaper than np.all)
            raise DimensionError(f"the disturbance is not finite: w = {wv.tolist()}.")
        return wv

    def _unused_w(self, w: Any) -> DimensionError:
        return DimensionError(
            f"w = {w!r} was passed, but this filter's disturbance model is "
            f"{self.disturbance!r}, which does not use a measured w (it would be ignored). Fix: "
            "build the filter with disturbance='known' to use w, or do not pass w."
        )

    def _within_bounds(self, k: list[float]) -> bool:
        return all(
            lo <= kj <= hi for lo, kj, hi in zip(self._lb_list, k, self._ub_list, strict=True)
        )

    def _step(
        self,
        xs: list[float],
        t: float,
        u_nominal: Any,
        w: Any,
        margin: np.ndarray | None,
        x: Any = None,
    ) -> tuple[list[float], QPResult | None]:
        """One step on a validated state ``xs`` (``x``: the caller's array, if any): ``(k,
        result)``; result None means NOMINAL (u = k)."""
        rows = self._rows
        bounded = self.layout.has_bounds
        if self._plain is not None:  # rows, decision and canonical fill in one compiled call
            own_k = u_nominal is None and self._k_symbolic
            if own_k:
                kin = _EMPTY
            elif (  # an override of the right kind needs no conversion, only a finite check
                type(u_nominal) is np.ndarray
                and u_nominal.dtype is _F64
                and u_nominal.shape == self._m_shape
                and self._all_finite(u_nominal)
            ):
                kin = u_nominal
            else:
                kin = np.array(self._nominal(xs, None, t, u_nominal))
            wv = self._runtime_w(xs, t, w)
            t0 = time.perf_counter()
            code = self._plain(
                x if type(x) is np.ndarray and x.dtype is _F64 else np.array(xs),
                kin,
                _EMPTY if wv is None else wv,
                _EMPTY if margin is None else margin,
            )
            if code == self._plain.NOMINAL:
                return (rows.k.tolist() if own_k else kin.tolist()), None
            if code >= self._plain.CERTIFIED:  # solved and certified in the same call
                kv = rows.k.copy() if own_k else kin
                res = self._plain.result(code, time.perf_counter() - t0)
                if res.status is Status.INFEASIBLE:
                    self._check_status(xs, kv, rows.A, self._plain.c, res)
                return kv.tolist(), res
            if code != self._plain.OTHER:
                kv = rows.k.copy() if own_k else kin
                return kv.tolist(), self._qp(xs, kv, rows.A, self._plain.c, filled=True)
            # OTHER: the general step below finds the reason (and raises it)
        if self._use_tape:  # the rows by the compiled tape, straight into the buffer
            xa = x if type(x) is np.ndarray and x.dtype is _F64 else np.array(xs)
            low = rows.run(xa, xs)
            k = self._nominal(xs, None, t, u_nominal)
            wv = self._runtime_w(xs, t, w)
            plain = u_nominal is None and margin is None and wv is None
            decided = plain and rows.tape_checks
            if decided and low >= 0.0 and (not bounded or self._within_bounds(k)):
                return k, None
        else:
            vals = rows.evaluate(xs)
            k = self._nominal(xs, vals, t, u_nominal)
            wv = self._runtime_w(xs, t, w)
            plain = u_nominal is None and margin is None and wv is None
            gv = rows.g_in_vals
            decided = plain and gv is not None
            if decided:  # decided on floats, without arrays
                if min(vals[gv]) >= 0.0 and (not bounded or self._within_bounds(k)):  # type: ignore[index]
                    return k, None
        A = rows.A
        c = rows.c  # the buffer's view: replaced, never written, below
        if wv is not None:
            c = c + rows.Le @ wv
        if margin is not None:
            c = c - margin
        if self._clf is not None:  # the CLF rows after the barrier rows
            try:
                A, c = self._clf.stack(xs, A, c, wv)
            except (ValueError, ZeroDivisionError, OverflowError) as exc:
                raise self._nonfinite(xs, " (in the CLF rows)") from exc
        kv = np.array(k)
        if self._float_path:
            u, slack, feasible, active = self._solver.solve_floats(
                k[0], A[:, 0].tolist(), c.tolist()
            )
            if feasible and not active and u == k[0] and not (slack and max(slack) > 0.0):
                return k, None
            res = self._solver.result(u, slack, feasible, active)
        else:
            if not decided:
                g = A @ kv + c
                if min(g.tolist()) >= 0.0 and (not bounded or self._within_bounds(k)):
                    return k, None
            return k, self._qp(xs, kv, A, c, filled=False)
        self._check_status(xs, kv, A, c, res)
        return k, res

    def _qp(
        self, xs: list[float], kv: np.ndarray, A: np.ndarray, c: np.ndarray, filled: bool
    ) -> QPResult:
        """The QP backend's verified answer (``filled``: the canonical form holds the step)."""
        solver = cast(qp.QPSolver, self._solver)
        try:
            res = solver.solve_filled(kv, A, c) if filled else solver.solve(kv, A, c)
        except SolverError as exc:
            if self.on_infeasible != "status":
                raise
            lo, hi = self.u_min, self.u_max
            res = QPResult(
                np.minimum(np.maximum(kv, lo), hi),
                Status.FAILED,
                np.zeros(self.layout.na),
                (),
                0,
                0.0,
                str(exc),
            )
        if res.status.value > 2:
            self._check_status(xs, kv, A, c, res)
        return res

    def _check_status(
        self, xs: list[float], kv: np.ndarray, A: np.ndarray, c: np.ndarray, res: QPResult
    ) -> None:
        """Raise for INFEASIBLE / FAILED unless ``on_infeasible="status"``."""
        if res.status is Status.INFEASIBLE and self.on_infeasible == "raise":
            self._raise_infeasible(xs, kv, A[: self.nb], c[: self.nb], res)
        if res.status is Status.FAILED and self.on_infeasible == "raise":
            raise SolverError(
                f"no verified answer at x = {xs}: {res.reason}. Fix: try another solver "
                "(cbfkit.solvers()), or pass on_infeasible='status' to get a FAILED result."
            )

    def _raise_infeasible(
        self, xs: list[float], k: np.ndarray, A: np.ndarray, c: np.ndarray, res: QPResult
    ) -> None:
        raise InfeasibleError(
            f"no input satisfies the barrier rows and input bounds at x = {xs} "
            f"(rows G_qp u <= h_qp: G_qp = {(-A).tolist()}, h_qp = {c.tolist()}; "
            f"bounds {self.u_min.tolist()} .. {self.u_max.tolist()}). Fix: enable "
            f"slack=penalty, widen the input bounds, lower the class-K gains, or pass "
            f"on_infeasible='status' to get the least-violating input.",
            qp=self._qp_data(k, A, c),
            x=np.array(xs),
            u=np.asarray(res.u, dtype=float).copy(),
        )

    def _qp_data(self, k: np.ndarray, A: np.ndarray, c: np.ndarray) -> dict[str, np.ndarray]:
        """The step's QP in the original units: min 1/2 u^T P_qp u + q_qp^T u, G_qp u <= h_qp."""
        return {
            "P_qp": 2.0 * self.P,
            "q_qp": -2.0 * self.P @ k,
            "G_qp": -A.copy(),
            "h_qp": c.copy(),
            "lb": self.u_min.copy(),
            "ub": self.u_max.copy(),
        }

    def _slack(self, res: QPResult) -> np.ndarray:
        L = self.layout
        if not L.slack_cols.size:
            return self._no_slack
        sl = np.zeros(self.nb)
        sl[L.slack_rows] = res.aux[L.slack_cols]
        return sl

    def solve(
        self,
        x: Any,
        u_nominal: Any = None,
        w: Any = None,
        t: float = 0.0,
        *,
        margin: Any = None,
    ) -> FilterResult:
        """Filter the nominal input at state ``x``.

        Args:
            x: State, shape (n,) [SI units].
            u_nominal: Overrides k(x) for this call, shape (m,).
            w: The disturbance for this call, shape (q,): required with ``disturbance="known"``,
                refused (DimensionError) by the other models, which would ignore it.
            t: Time [s], passed to callable nominal laws and estimates.
            margin: Tightening of each barrier row for this call, shape (nb,), finite and
                >= 0 [row units]: row i becomes ``Lf psi + Lg psi u + Le psi w + alpha(psi) >=
                margin_i``.

        Returns:
            A :class:`FilterResult`.

        Raises:
            InfeasibleError: no input satisfies the rows and bounds (unless
                ``on_infeasible="status"``).
            SolverError: no answer could be verified (unless ``on_infeasible="status"``).
            DimensionError: wrong shapes, or non-finite states or rows.
            ParameterError: a bad time or margin.
        """
        t0 = time.perf_counter()
        if (
            self._one_call is not None
            and w is None
            and margin is None
            and type(t) is float
            and t == 0.0
            and type(x) is np.ndarray
            and x.dtype is _F64
            and x.shape == self._x_shape
        ):
            done = self._solve_one_call(x, u_nominal, t0)
            if done is not None:
                return done
        xs = self._state(x)
        if t != 0.0 or type(t) is not float:
            t = checks.time(t)
        mg = None if margin is None else checks.margin(margin, (self.nb,))
        k, res = self._step(xs, t, u_nominal, w, mg, x)
        psi = self._rows.psi.copy()
        if res is None:
            kv = np.array(k, dtype=float)
            return FilterResult(
                kv,
                kv.copy(),
                Status.NOMINAL,
                (),
                self._no_slack,
                psi,
                time.perf_counter() - t0,
                clf_slack=self._no_clf if self._clf is None else self._clf.slack(None),
            )
        names = self._constraint_names
        return FilterResult(
            res.u,
            np.array(k, dtype=float),
            res.status,
            tuple([names[i] for i in res.active]),
            self._slack(res) if self.layout.slack_cols.size else self._no_slack,
            psi,
            time.perf_counter() - t0,
            res.iterations,
            res.reason,
            self._no_clf if self._clf is None else self._clf.slack(res.u),
        )

    def _solve_one_call(self, x: np.ndarray, u_nominal: Any, t0: float) -> FilterResult | None:
        """:meth:`solve` of a plain call (float64 state, no ``w``, ``margin`` or ``t``) as one
        compiled call (:func:`cbfkit.filter.qpstep.solve_step`); None when the step needs
        the general path (a non-finite or unusual input, a step not certified in that call):
        the general path then decides, and raises what it must."""
        if u_nominal is None:
            if not self._k_symbolic:
                return None
            kin = _EMPTY
        elif (
            type(u_nominal) is np.ndarray
            and u_nominal.dtype is _F64
            and u_nominal.shape == self._m_shape
        ):
            kin = u_nominal
        else:
            return None
        # one tuple of what a step reads (attribute lookups cost as much as the arithmetic)
        step, args, k_buf, psi_buf, v, act, wo, certified, infeasible, no_slack, no_clf = (
            self._one_call_parts
        )
        code = step(x, kin, _EMPTY, _EMPTY, *args)
        if certified <= code < infeasible:
            return _new_result(
                FilterResult,
                (
                    v.copy(),
                    k_buf.copy() if kin is _EMPTY else kin.copy(),
                    Status.FILTERED,
                    self._active_names(act[: code - certified]),
                    no_slack,
                    psi_buf.copy(),
                    time.perf_counter() - t0,
                    int(wo[9]),
                    "",
                    no_clf,
                ),
            )
        if code == _NOMINAL:
            kv = k_buf.copy() if kin is _EMPTY else kin.copy()
            return _new_result(
                FilterResult,
                (
                    kv,
                    kv.copy(),
                    Status.NOMINAL,
                    (),
                    no_slack,
                    psi_buf.copy(),
                    time.perf_counter() - t0,
                    0,
                    "",
                    no_clf,
                ),
            )
        if code >= infeasible and self.on_infeasible == "status":
            res = self._one_call.result(code, 0.0)
            return FilterResult(
                res.u,
                k_buf.copy() if kin is _EMPTY else kin.copy(),
                Status.INFEASIBLE,
                self._active_names(act[: code - infeasible]),
                no_slack,
                psi_buf.copy(),
                time.perf_counter() - t0,
                res.iterations,
                res.reason,
                no_clf,
            )
        return None

    def _active_names(self, act: np.ndarray) -> tuple[str, ...]:
        """The names of the active constraints ``act`` (encoded as in ``QPResult.active``),
        remembered per active set (a filter meets few)."""
        key = act.tobytes()
        names = self._names_of.get(key)
        if names is None:
            all_names = self._constraint_names
            names = tuple([all_names[i] for i in act.tolist()])
            if len(self._names_of) < 4096:
                self._names_of[key] = names
        return names

    def __call__(
        self,
        x: Any,
        u_nominal: Any = None,
        w: Any = None,
        t: float = 0.0,
        *,
        margin: Any = None,
        _ndarray: type = np.ndarray,
        _array: Callable[..., np.ndarray] = np.array,
    ) -> np.ndarray:
        """The filtered input at ``x``, shape (m,) (the arguments of :meth:`solve`)."""
        # The fused one-input path (cbfkit.filter.fastpath): one generated call. A wrong shape
        # fails its unpacking or arithmetic; any doubt returns None and solve() decides. (The
        # keyword-only defaults are fast local names, not options.)
        if (
            self._fused
            and u_nominal is None
            and w is None
            and margin is None
            and type(x) is _ndarray
            and t == 0.0
        ):
            try:
                u = self._clip_fn(x.tolist(), self._clip_consts)  # type: ignore[attr-defined]
            except (ZeroDivisionError, OverflowError, ValueError, TypeError):
                u = None
            if u is not None:
                return _array((u,))
        return self.solve(x, u_nominal, w, t, margin=margin).u

    def constraints(
        self, x: Any, w: Any = None, t: float = 0.0, *, margin: Any = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The barrier rows at ``x`` as ``G_qp u <= h_qp``: shapes (n_barriers, m), (n_barriers,).

        ``margin`` (shape (nb,), >= 0) tightens the rows as in :meth:`solve`. Input bounds are
        not included (they are ``self.u_min``, ``self.u_max``).
        """
        xs = self._state(x)
        t = checks.time(t)
        mg = None if margin is None else checks.margin(margin, (self.nb,))
        self._rows.evaluate(xs)
        A = self._rows.A.copy()
        c = self._rows.c.copy()
        wv = self._runtime_w(xs, t, w)
        if wv is not None:
            c += self._rows.Le @ wv
        if mg is not None:
            c -= mg
        return -A, c

    def solve_batch(
        self,
        X: Any,
        u_nominal: Any = None,
        w: Any = None,
        t: float = 0.0,
        *,
        margin: Any = None,
        return_status: bool = False,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Filter many states at once: vectorised for the exact solvers, a loop for QP backends.

        Args:
            X: States, shape (N, n).
            u_nominal: Nominal inputs, shape (N, m) (default k(x)), finite.
            w: Disturbances for ``disturbance="known"``, shape (N, q) or (q,).
            t: Time [s] for callable nominal laws and estimates.
            margin: Row tightenings, shape (N, nb) or (nb,), finite and >= 0 [row units].
            return_status: Also return the status of each state.

        Returns:
            ``U`` of shape (N, m), and with ``return_status`` an array of N :class:`Status`.

        Raises:
            InfeasibleError: at the first infeasible state (unless ``on_infeasible="status"``);
                its message gives the index.
        """
        return solve_batch(self, X, u_nominal, w, t, margin, return_status)

    def _simulation_step(self, known: bool) -> Callable[..., tuple[Any, ...]]:
        """``step(x, t, w) -> (u, u_nominal, psi, status code, slack)`` for :func:`cbfkit.simulate`.

        ``x`` is a list or tuple of floats; ``w`` the true disturbance (used only when
        ``known``); ``u``, ``u_nominal`` are lists, ``psi`` and ``slack`` tuples of floats, the
        status code is ``Status.value``. The fused one-input path is used where it applies.
        """
        no_slack = (0.0,) * self.nb
        rows = self._rows

        def general(x, t, w):
            xs = self._state(x)
            k, res = self._step(xs, t, None, w if known else None, None)
            psi = tuple(rows.psi.tolist())
            if res is None:
                return k, k, psi, 0, no_slack
            slack = (
                no_slack if not self.layout.slack_cols.size else tuple(self._slack(res).tolist())
            )
            return res.u.tolist(), k, psi, res.status.value, slack

        if self._sim_fn is None:
            return general
        fused, consts = self._sim_fn, self._sim_consts

        def fast(x, t, w):
            try:
                r = fused(x, consts)
            except (ZeroDivisionError, OverflowError, ValueError):
                r = None
            if r is not None:
                u, k = r[0], r[1]
                return [u], [k], r[2:], 0 if u == k else 1, no_slack
            return general(x, t, w)  # raises the precise error, or reports infeasibility

        return fast

    def check(self, lower: Any, upper: Any, n: int = 100_000, seed: int = 0, **kwargs: Any) -> Any:
        """Where in the box ``[lower, upper]`` the rows admit no input (a ``FeasibilityReport``).

        See :func:`cbfkit.filter.check.check_feasibility`; its keywords ``w`` and ``refine``
        pass through.
        """
        from .check import check_feasibility

        return check_feasibility(self, lower, upper, n, seed, **kwargs)

    def __repr__(self) -> str:
        names = ", ".join(repr(b.name) for b in self.barriers)
        return f"<SafetyFilter: {self.nb} barrier(s) [{names}], m={self.m}, solver={self.solver!r}>"
