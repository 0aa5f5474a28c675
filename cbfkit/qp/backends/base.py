"""The backend base class: one persistent QP solver, verified after every solve.

Every backend solves the canonical QP the filter hands it (rows of unit norm, decision
variables O(1))::

    minimize    0.5 z^T H z + q^T z           z in R^nz
    subject to  G z <= h                      (nc rows, dense)
                lb <= z <= ub                 (entries may be -inf / +inf)

with ``H`` (symmetric positive semidefinite), ``nz`` and ``nc`` fixed when the backend is built
and ``q, G, h, lb, ub`` new at every step. A subclass only wraps its native solver (update the
data, solve, report what came back); everything that decides whether an answer may be returned
lives here, once:

1. **Verification.** After every solve, ``z`` must be finite and primal feasible:
   ``max(G z - h, lb - z, z - ub) <= tol`` (``tol`` absolute, ``1e-7`` by default; a violation
   above it is re-checked entry by entry relative to the size of that entry's own terms,
   ``max(1, |h_i|, sum_j |G_ij z_j|)``, against ``10 tol`` (1e-6, the accuracy every backend is
   held to) before it counts as a failure: a row far on the safe side, with a large ``h_i``, is
   judged relatively without loosening the test of the rows near their boundary).
2. **Recovery.** A failed check, an iteration limit or an infeasibility claim is never
   returned as is. The backend is re-solved cold (native state reset); if that fails too, the
   QP is solved by the *reference* (a fresh Clarabel solve at tight tolerances followed by an
   exact active-set polish, see :func:`reference_solve`) and a :class:`CBFKitWarning` is issued
   once per Backend object. The answer carries ``path="reference"`` so each such step is
   visible. If the reference fails as well, :class:`SolverError` is raised. Why the fallback and
   not an immediate error: in a closed-loop safety filter a numerical hiccup of one backend on
   one step is better answered by a correct input (at ~100 us) than by stopping the loop, and
   the warning tells the user to change backend or options. ``fallback=False`` at ``make()``
   raises instead. A backend *exception* always raises :class:`SolverError` at once, chained.
3. **Certification of infeasibility.** An infeasibility claim (or an iteration limit) is checked
   by computing the least achievable violations ``s*`` of ``G z <= h`` within the bounds
   (:func:`least_violating`, Clarabel one-shot plus an exact polish). If ``max(s*)`` exceeds the
   tolerance, the QP is infeasible: the solution has ``status="infeasible"`` and ``z`` the
   least-violating point the QP prefers (finite, within the bounds). Otherwise the claim was
   false and the optimum is found by the recovery chain above (the reference then sees ``h``
   relaxed by ``s*``, at most ``tol``).

The shape check and the verification cost about 3 us per step on this project's 2-core
machine (measured; the other per-step costs are in each backend's module docstring).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from cbfkit.errors import CBFKitWarning, DimensionError, SolverError

FloatArray = NDArray[np.float64]

#: Status of a returned solution.
OPTIMAL = "optimal"
INFEASIBLE = "infeasible"

# Outcome codes a subclass's ``_solve`` reports (its own reading of the native status).
SOLVED = 0  # the backend says it found the optimum
CLAIMS_INFEASIBLE = 1  # the backend says the QP is (primal) infeasible
LIMIT = 2  # iteration or time limit, or "solved inaccurate"
FAILED = 3  # anything else (numerical failure, dual infeasible, ...)

_OUTCOME_NAMES = ("solved", "claims infeasible", "limit reached", "failed")

_INF = math.inf
_F64 = np.dtype(np.float64)

#: A residual ``r = G z - h`` (or bound residual) in ``(-AMBIGUOUS_HI, -AMBIGUOUS_LO)`` marks a
#: row that is neither clearly active nor clearly inactive (see ``Backend._polished``).
AMBIGUOUS_LO = 1e-9
AMBIGUOUS_HI = 1e-4


@dataclass(slots=True, eq=False)
class QPSolution:
    """Result of one QP solve.

    Attributes:
        z: The solution, shape (nz,): the optimum when ``status == "optimal"``, the
            least-violating point within the bounds when ``status == "infeasible"``. A private
            array: mutating it changes nothing in the backend.
        status: ``"optimal"`` or ``"infeasible"`` (certified, see :mod:`cbfkit.qp.backends.base`).
        iterations: Iterations of the native solver on the call that produced ``z`` (0 when the
            backend does not report them).
        solve_time: Seconds [s] spent in native solver calls for this step (data update and
            solve; re-solves and certification included when they ran).
        backend_status: The backend's raw status of the call that produced ``z``.
        y: Multipliers of ``G z <= h``, shape (nc,), ``y >= 0``, when the backend gives them
            cheaply; else ``None``.
        max_violation: ``max(0, G z - h, lb - z, z - ub)`` at ``z``.
        path: How ``z`` was obtained: ``"direct"`` (the persistent solver, first try),
            ``"cold"`` (re-solved from a reset native state), ``"reference"`` (the reference
            solver, after the backend failed), ``"certified"`` (infeasible, least-violating).
        residual: ``G z - h`` as a list of nc floats when the verification computed it (the
            direct path), for callers that need the rows' slacks; else ``None``.
    """

    z: FloatArray
    status: str
    iterations: int
    solve_time: float
    backend_status: str
    y: FloatArray | None = None
    max_violation: float = 0.0
    path: str = "direct"
    residual: list[float] | None = None

    @property
    def found(self) -> bool:
        """Whether the QP was solved to optimality (``status == "optimal"``)."""
        return self.status == OPTIMAL


# A subclass's raw answer: z (private copy or None), y (or None), outcome code, raw status
# string, iterations, seconds in native calls.
Attempt = tuple["FloatArray | None", "FloatArray | None", int, str, int, float]


class Backend:
    """One persistent native QP solver, updated at every step and verified after each solve.

    Build it with :func:`cbfkit.qp.backends.make`, not directly.

    Attributes:
        name: The solver name (qpsolvers' string, e.g. ``"osqp"``).
        options: The effective native settings (defaults merged with the user's options),
            under the backend's own option names.
        native: The persistent native solver object (``None`` for the generic path).
        H: The QP Hessian, shape (nz, nz), read-only.
        nz: Number of decision variables.
        nc: Number of rows of ``G``.
        tol: Absolute primal-feasibility tolerance of the verification.
        fallback: Whether a failed backend falls back to the reference solver (with a warning)
            instead of raising :class:`SolverError`.
    """

    name: ClassVar[str] = ""
    #: Default native settings (the backend's own option names) chosen for 1e-6 accuracy.
    defaults: ClassVar[dict[str, Any]] = {}
    #: Whether the backend keeps native state between solves (a cold re-solve differs).
    stateful: ClassVar[bool] = True
    #: Interior-point backends get the degeneracy polish (see :func:`polish`); they implement
    #: ``_duals``.
    interior_point: ClassVar[bool] = False

    def __init__(
        self,
        H: FloatArray,
        nc: int,
        options: Mapping[str, Any] | None = None,
        *,
        tol: float = 1e-7,
        fallback: bool = True,
    ) -> None:
        self.H = H
        self.nz = H.shape[0]
        self.nc = nc
        self.tol = tol
        self.fallback = fallback
        from cbfkit.qp.kernels import all_finite  # numba: imported with the first backend

        self._all_finite = all_finite
        self.native: Any = None
        self._bound: tuple[FloatArray, ...] | None = None
        self._warned = False
        self._s1 = (self.nz,)
        self._s2 = (nc, self.nz)
        self._s3 = (nc,)
        merged = dict(self.defaults)
        if options:
            merged.update(options)
        self.options = merged
        self._setup()

    def bind(
        self,
        q: FloatArray,
        G: FloatArray,
        h: FloatArray,
        lb: FloatArray,
        ub: FloatArray,
        upper: FloatArray,
        lower: FloatArray,
    ) -> None:
        """Declare that the caller keeps its step data in ``q, G, h, lb, ub`` (of this
        backend's shapes, checked here once) and in the stacked views ``upper = [ub; h]``,
        ``lower = [lb; -inf]`` of the same memory. When exactly these arrays are passed, the
        shapes are not re-checked, and a backend whose native form stacks the box and the
        rows reads the views instead of copying (:meth:`_bound_stacks`)."""
        self._check_shapes(q, G, h, lb, ub)
        self._bound = (q, G, h, lb, ub, upper, lower)

    def _bound_stacks(
        self, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> tuple[FloatArray, FloatArray] | None:
        """The caller's ``[ub; h]`` and ``[lb; -inf]`` when these are its bound arrays."""
        b = self._bound
        if b is not None and h is b[2] and lb is b[3] and ub is b[4]:
            return b[5], b[6]
        return None

    # -- subclass hooks -------------------------------------------------------------------

    def _setup(self) -> None:
        """Create the native solver object and check ``self.options`` (may raise ValueError)."""

    def _run(
        self,
        q: FloatArray,
        G: FloatArray,
        h: FloatArray,
        lb: FloatArray,
        ub: FloatArray,
        cold: bool,
    ) -> Attempt:
        """Update the native solver with this step's data and solve: warm where it helps, or
        from a reset native state when ``cold`` (a stateless backend ignores ``cold``)."""
        raise NotImplementedError

    def _solve(
        self, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> Attempt:
        """One solve from the persistent native state."""
        return self._run(q, G, h, lb, ub, False)

    def _solve_cold(
        self, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> Attempt:
        """One solve from a reset native state."""
        return self._run(q, G, h, lb, ub, True)

    # -- the per-step path ----------------------------------------------------------------

    def solve(
        self, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> QPSolution:
        """Solve the QP with this step's data.

        Args:
            q: Linear cost, shape (nz,).
            G: Constraint matrix, shape (nc, nz), dense (C- or F-ordered float64).
            h: Constraint right-hand side, shape (nc,).
            lb: Lower bounds on z, shape (nz,); ``-inf`` where unbounded.
            ub: Upper bounds on z, shape (nz,); ``+inf`` where unbounded.

        Returns:
            The verified solution: the optimum (``status="optimal"``) or, for a QP certified
            infeasible, the least-violating point within the bounds (``status="infeasible"``).

        Raises:
            SolverError: The backend raised, or neither the backend (warm, then cold) nor the
                reference produced a verified answer. The backend's exception is chained.
        """
        self._check_shapes(q, G, h, lb, ub)
        att = self._solve(q, G, h, lb, ub)
        if att[2] == SOLVED:
            z = att[0]
            # The verification, inlined (it is most of this layer's per-step cost): the row,
            # upper and lower residuals in one list; its sum is NaN iff something is not finite
            # (z = +-inf meets an infinite bound as inf - inf, or a finite one and the other
            # side's -inf), and its max is the violation.
            rows = (G.dot(z) - h).tolist()  # type: ignore[arg-type]
            r = rows + (z - ub).tolist()  # type: ignore[operator]
            r += (lb - z).tolist()  # type: ignore[operator]
            v = max(r)
            t = sum(r)
            if v <= self.tol and t == t:
                if self.interior_point:
                    for x in r:
                        if -AMBIGUOUS_HI < x < -AMBIGUOUS_LO:
                            return self._polished(q, G, h, lb, ub, att)
                return QPSolution(
                    z,  # type: ignore[arg-type]
                    OPTIMAL,
                    att[4],
                    att[5],
                    att[3],
                    att[1],
                    v if v > 0.0 else 0.0,
                    "direct",
                    rows,
                )
        return self._recover(q, G, h, lb, ub, att)

    def _check_shapes(
        self, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> None:
        """DimensionError unless the data have this backend's shapes (before any native call:
        a wrong shape can crash a native solver, PIQP segfaults)."""
        try:
            bad = (
                q.shape != self._s1
                or G.shape != self._s2
                or h.shape != self._s3
                or lb.shape != self._s1
                or ub.shape != self._s1
            )
        except AttributeError:
            bad = True
        if bad:
            raise self._shape_error(q, G, h, lb, ub)

    def attempt(
        self, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> Attempt:
        """One solve for a caller that verifies the answer itself (the filter's pipeline).

        The persistent solver is tried first and, when it does not report an optimum (or
        returns no finite ``z`` of shape (nz,)), once more from a reset native state (which
        also makes what follows independent of the warm state). Nothing is certified and the
        reference solver is not called: the caller checks the answer in its own units and
        decides what to do next.

        Returns:
            ``(z or None, y or None, outcome code, raw status, iterations, seconds)``; the
            outcome is ``SOLVED`` only with a finite ``z`` of shape (nz,).

        Raises:
            DimensionError: wrong shapes of the data (before any native call).
            SolverError: the native solver raised (chained).
        """
        self._check_unless_bound(q, G, h, lb, ub)
        att = self._checked(self._solve(q, G, h, lb, ub))
        if att[2] != SOLVED and self.stateful:
            spent = att[5]
            att = self._checked(self._solve_cold(q, G, h, lb, ub))
            att = (*att[:5], att[5] + spent)
        return att

    def attempt_cold(
        self, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> Attempt:
        """:meth:`attempt` from a reset native state only (the caller's re-solve of an answer
        it could not verify); the same return value."""
        self._check_unless_bound(q, G, h, lb, ub)
        return self._checked(self._solve_cold(q, G, h, lb, ub))

    def _check_unless_bound(
        self, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> None:
        """:meth:`_check_shapes`, skipped for the arrays checked once by :meth:`bind`."""
        b = self._bound
        if b is None or q is not b[0] or G is not b[1] or h is not b[2]:
            self._check_shapes(q, G, h, lb, ub)

    def _checked(self, att: Any) -> Attempt:
        """A native answer with a usable ``z`` (finite, shape (nz,)), or a FAILED attempt."""
        try:
            z, y, outcome, raw, it, dt = att
        except (TypeError, ValueError) as exc:
            raise SolverError(
                f"backend {self.name!r} returned {att!r}, not an attempt tuple ({exc}). This is "
                "a defect of the backend module: report it, and use another solver meanwhile."
            ) from exc
        if outcome == SOLVED:
            try:
                if type(z) is not np.ndarray or z.dtype is not _F64:
                    z = np.asarray(z, dtype=np.float64)
                ok = z.shape == self._s1 and self._all_finite(z)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                shape = getattr(z, "shape", type(z).__name__)
                return None, None, FAILED, f"{raw}, but z of shape {shape} or not finite", it, dt
        return z, y, outcome, raw, it, dt

    def _duals(
        self, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Multipliers and slacks of the last solve, rows ``[G; I_u; -I_l]`` (finite bounds)."""
        raise NotImplementedError

    def _polished(
        self,
        q: FloatArray,
        G: FloatArray,
        h: FloatArray,
        lb: FloatArray,
        ub: FloatArray,
        att: Attempt,
    ) -> QPSolution:
        """Polish an interior-point answer that has a row neither clearly active nor inactive.

        On a weakly active row (it binds at the optimum with a zero multiplier: a barrier that
        just touches the nominal input, a bound at the unconstrained optimum) strict
        complementarity fails and an interior-point answer is only ``O(sqrt(mu))`` accurate:
        errors of 1e-5 were measured here for Clarabel and PIQP at tolerances 1e-10. Such a row
        has a slack between ``AMBIGUOUS_LO`` and ``AMBIGUOUS_HI``; only then are the duals read
        and the active set polished exactly (:func:`polish`), so the common step pays one pass
        over the residuals.
        """
        z = att[0]
        y, s = self._duals(h, lb, ub)
        A, b = _conic(self.H, q, G, h, lb, ub)
        zp = polish(self.H, q, A, b, z, y, s)  # type: ignore[arg-type]
        if zp is not None:
            v = self._violation(zp, G, h, lb, ub)
            if v <= self.tol:
                z = zp
        v = self._violation(z, G, h, lb, ub)  # type: ignore[arg-type]
        return QPSolution(z, OPTIMAL, att[4], att[5], att[3], att[1], max(v, 0.0))  # type: ignore[arg-type]

    @staticmethod
    def _violation(
        z: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> float:
        """Largest primal violation at ``z``; ``inf`` when z or a residual is not finite."""
        r = (G.dot(z) - h).tolist()
        r += (z - ub).tolist()
        r += (lb - z).tolist()
        t = sum(r)
        return max(r) if t == t else _INF

    # -- the slow path: recovery and certification -----------------------------------------

    @staticmethod
    def _relative_violation(
        z: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> float:
        """Largest violation at ``z``, each entry relative to the size of its own terms
        (``max(1, |h_i|, sum_j |G_ij z_j|)``; ``max(1, |bound|)``): a row far on the safe side
        with a large ``h_i`` must not loosen the test of the rows near their boundary, and a
        large ``z`` carries proportionally larger rounding. ``inf`` when not finite."""
        scale = np.maximum(np.maximum(1.0, np.abs(h)), np.abs(G) @ np.abs(z))
        parts = [
            (G.dot(z) - h) / scale,
            (z - ub) / np.maximum(1.0, np.abs(np.where(np.isfinite(ub), ub, 1.0))),
            (lb - z) / np.maximum(1.0, np.abs(np.where(np.isfinite(lb), lb, 1.0))),
        ]
        r = np.concatenate(parts)
        return float(r.max()) if np.all(~np.isnan(r)) and r.size else (_INF if r.size else 0.0)

    def _recover(
        self,
        q: FloatArray,
        G: FloatArray,
        h: FloatArray,
        lb: FloatArray,
        ub: FloatArray,
        first: Attempt,
    ) -> QPSolution:
        # On the relative violation (_relative_violation): 10 tol, i.e. 1e-6 by default, the
        # accuracy every backend is held to (an active-set answer with a proximal term, DAQP
        # with slack columns, sits a few 1e-7 outside).
        tol = 10.0 * self.tol
        spent = first[5]
        log: list[str] = []
        certified_feasible = False
        h_ref = h
        attempts: list[tuple[str, Any]] = [("direct", None)]
        if self.stateful:
            attempts.append(("cold", self._solve_cold))
        if self.fallback:
            attempts.append(("reference", None))
        for path, fn in attempts:
            if path == "direct":
                att = first
            elif path == "cold":
                att = fn(q, G, h, lb, ub)  # type: ignore[misc]
                spent += att[5]
            else:
                att = reference_solve(self.H, q, G, h_ref, lb, ub)
                spent += att[5]
            z, y, outcome, raw, it, _ = att
            v = _INF if z is None else self._relative_violation(z, G, h, lb, ub)
            log.append(
                f"{path}: {_OUTCOME_NAMES[outcome]} (raw status {raw!r}, max violation {v:.3g})"
            )
            if outcome == SOLVED and v <= tol:
                if path == "reference":
                    self._warn_once(log)
                return QPSolution(z, OPTIMAL, it, spent, raw, y, max(v, 0.0), path)  # type: ignore[arg-type]
            if outcome in (CLAIMS_INFEASIBLE, LIMIT) and not certified_feasible:
                t0 = time.perf_counter()
                z_lv, v_lv, s_star = _least_violation(self.H, q, G, h, lb, ub)
                spent += time.perf_counter() - t0
                v_star = float((s_star / np.maximum(1.0, np.abs(h))).max())
                if v_star > tol:
                    return QPSolution(z_lv, INFEASIBLE, it, spent, raw, None, v_lv, "certified")
                certified_feasible = True
                # Feasible within tol: the reference gets h relaxed by the least violation
                # (at most tol), so that it sees a QP that is feasible exactly.
                if v_star > 0.0:
                    h_ref = h + s_star
                log.append(f"  certified feasible (least max violation {v_star:.3g} <= {tol:.3g})")
        hint = (
            "set fallback=True to use the reference solver"
            if not self.fallback
            else "the reference failed too: check the QP data for NaN/inf and scaling"
        )
        raise SolverError(
            f"backend {self.name!r} returned no verified answer: {'; '.join(log)}. Try another "
            "solver (cbfkit.qp.backends.available() lists them) or tighter options for "
            f"{self.name!r}; {hint}."
        )

    def _warn_once(self, log: list[str]) -> None:
        if self._warned:
            return
        self._warned = True
        warnings.warn(
            f"backend {self.name!r} failed on a QP ({'; '.join(log[:-1])}); the answer came from "
            "the reference solver (solution.path == 'reference'). This warning is issued once "
            f"per backend: if it recurs, use another solver or tighter options for {self.name!r}.",
            CBFKitWarning,
            stacklevel=4,
        )

    def _shape_error(self, q: Any, G: Any, h: Any, lb: Any, ub: Any) -> DimensionError:
        got = ", ".join(
            f"{n} {getattr(a, 'shape', type(a).__name__)}"
            for n, a in zip(("q", "G", "h", "lb", "ub"), (q, G, h, lb, ub), strict=True)
        )
        return DimensionError(
            f"backend {self.name!r} was built for nz={self.nz}, nc={self.nc}: solve() needs numpy "
            f"arrays q ({self.nz},), G ({self.nc}, {self.nz}), h ({self.nc},), lb ({self.nz},), "
            f"ub ({self.nz},); got {got}. Pass float64 arrays of those shapes (or build another "
            "backend for other sizes)."
        )

    def _raise(self, exc: BaseException, what: str) -> SolverError:
        """The SolverError for an exception raised by the native solver (to ``raise ... from``)."""
        return SolverError(
            f"backend {self.name!r} raised {type(exc).__name__} during {what}: {exc}. Expected "
            f"float64 arrays q ({self.nz},), G ({self.nc}, {self.nz}), h ({self.nc},), "
            f"lb ({self.nz},), ub ({self.nz},) without NaN. Try another solver "
            "(cbfkit.qp.backends.available()) or other options."
        )

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} nz={self.nz} nc={self.nc}>"


# ---------------------------------------------------------------------------------------------
# Validation (at make())
# ---------------------------------------------------------------------------------------------


def validate_H(H: Any) -> FloatArray:
    """Check that H is a finite, symmetric positive semidefinite square matrix.

    Args:
        H: The QP Hessian, shape (nz, nz).

    Returns:
        A read-only float64 C-contiguous copy of H, exactly symmetric.

    Raises:
        DimensionError: H is not a square 2-D array with nz >= 1.
        ValueError: H is not finite, not symmetric or not positive semidefinite.
    """
    try:
        A = np.array(H, dtype=np.float64, order="C", copy=True)
    except (TypeError, ValueError) as exc:
        raise DimensionError(
            f"H must be a square float matrix, got {type(H).__name__}: {exc}. Pass a numpy array "
            "of shape (nz, nz)."
        ) from exc
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] < 1:
        raise DimensionError(
            f"H must be a square matrix of shape (nz, nz) with nz >= 1, got shape {A.shape}. "
            "Pass the full (not triangular, not flattened) Hessian of the QP."
        )
    if not np.isfinite(A).all():
        raise ValueError(
            f"H must be finite, got NaN or inf entries in H = {A!r}. Fix the cost matrix."
        )
    scale = max(1.0, float(np.abs(A).max()))
    asym = float(np.abs(A - A.T).max())
    if asym > 1e-10 * scale:
        raise ValueError(
            f"H must be symmetric, got max |H - H^T| = {asym:.3g}. Pass (H + H.T) / 2 if only "
            "the symmetric part is meant."
        )
    A = 0.5 * (A + A.T)
    lam = float(np.linalg.eigvalsh(A)[0])
    if lam < -1e-10 * scale:
        raise ValueError(
            f"H must be positive semidefinite, got smallest eigenvalue {lam:.3g}. The QP is not "
            "convex: check the sign of the cost weight."
        )
    A.setflags(write=False)
    return A


def validate_nc(nc: Any) -> int:
    """Check the number of constraint rows (an integer >= 1)."""
    if isinstance(nc, bool) or not isinstance(nc, (int, np.integer)):
        raise DimensionError(
            f"nc (the number of rows of G) must be an integer, got {nc!r} of type "
            f"{type(nc).__name__}. Pass G.shape[0]."
        )
    if nc < 1:
        raise DimensionError(
            f"nc (the number of rows of G) must be >= 1, got {nc}. A QP without constraint rows "
            "needs no solver: its box-constrained optimum is the filter's business."
        )
    return int(nc)


def check_option_names(
    name: str, options: Mapping[str, Any], valid: set[str] | frozenset[str]
) -> None:
    """Raise ValueError naming unknown options and listing the valid ones."""
    bad = sorted(k for k in options if k not in valid)
    if bad:
        raise ValueError(
            f"unknown option(s) {bad} for backend {name!r}. Valid options: {sorted(valid)}. "
            "Options use the backend's own setting names."
        )


# ---------------------------------------------------------------------------------------------
# Reference solver and least violation (Clarabel one-shot + exact active-set polish)
# ---------------------------------------------------------------------------------------------

_REF_SETTINGS = {
    "verbose": False,
    "tol_gap_abs": 1e-10,
    "tol_gap_rel": 1e-10,
    "tol_feas": 1e-10,
    "tol_ktratio": 1e-8,
    "max_iter": 400,
}


def _conic(
    P: FloatArray, c: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The stacked rows ``A x <= b``: G rows, then finite upper bounds, then finite lower bounds."""
    n = P.shape[0]
    eye = np.eye(n)
    fu = np.isfinite(ub)
    fl = np.isfinite(lb)
    A = np.vstack([G, eye[fu], -eye[fl]])
    b = np.concatenate([h, ub[fu], -lb[fl]])
    return A, b


def _clarabel_dense(
    P: FloatArray, c: FloatArray, A: FloatArray, b: FloatArray, settings: dict[str, Any]
) -> Any:
    import clarabel
    from scipy import sparse

    st = clarabel.DefaultSettings()
    for k, v in settings.items():
        setattr(st, k, v)
    Pc = sparse.csc_matrix(np.triu(P))
    Ac = sparse.csc_matrix(A)
    cones = [clarabel.NonnegativeConeT(A.shape[0])] if A.shape[0] else []
    return clarabel.DefaultSolver(Pc, c, Ac, b, cones, st).solve()


def _independent(A: FloatArray, order: NDArray[np.intp]) -> NDArray[np.intp]:
    """The rows of ``A[order]`` kept greedily, in that order, while linearly independent."""
    basis: list[FloatArray] = []
    keep: list[int] = []
    for i in order:
        a = A[i]
        na = float(np.linalg.norm(a))
        if na == 0.0:
            continue
        r = a.copy()
        for e in basis:
            r -= (e @ r) * e
        nr = float(np.linalg.norm(r))
        if nr > 1e-9 * na:
            basis.append(r / nr)
            keep.append(int(i))
    return np.array(keep, dtype=np.intp)


def polish(
    P: FloatArray,
    c: FloatArray,
    A: FloatArray,
    b: FloatArray,
    x: FloatArray,
    y: FloatArray,
    s: FloatArray,
    eq: NDArray[np.bool_] | None = None,
) -> FloatArray | None:
    """Exact active-set polish of an approximate answer of ``min 0.5 x'Px + c'x, A x <= b``.

    The active set is read from complementarity (row i active when its multiplier exceeds its
    slack), plus the rows ``eq`` (held as equalities: their multipliers may have either sign).
    Linearly dependent active rows are dropped (equalities first kept); the equality-constrained
    KKT system on the rest is solved exactly. The polished point is accepted only if it is
    primal feasible, the KKT residual is small and the inequality multipliers are >= 0, which
    together make it optimal.

    Args:
        P: Hessian, shape (n, n). c: linear cost, shape (n,).
        A: Rows, shape (m, n). b: right-hand side, shape (m,).
        x: Approximate primal answer, shape (n,). y: multipliers, shape (m,). s: slacks
            ``b - A x``, shape (m,).
        eq: Optional mask, shape (m,), of rows known to hold with equality.

    Returns:
        The polished point, shape (n,), or None when the active set does not give a valid one.
    """
    n = P.shape[0]
    act = y > s
    if eq is not None:
        act |= eq
        order = np.concatenate([np.flatnonzero(eq), np.flatnonzero(act & ~eq)])
    else:
        order = np.flatnonzero(act)
    kept = _independent(A, order) if order.size else order
    k = kept.size
    As = A[kept]
    K = np.zeros((n + k, n + k))
    K[:n, :n] = P
    K[:n, n:] = As.T
    K[n:, :n] = As
    rhs = np.concatenate([-c, b[kept]])
    try:
        sol = np.linalg.solve(K, rhs)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(sol)):
        return None
    res = float(np.abs(K @ sol - rhs).max())
    scale = max(1.0, float(np.abs(rhs).max()), float(np.abs(sol).max()))
    if res > 1e-9 * scale:
        return None
    xp, lam = sol[:n], sol[n:]
    ineq = np.ones(k, dtype=bool) if eq is None else ~eq[kept]
    if k and ineq.any() and float(lam[ineq].min()) < -1e-9 * scale:
        return None
    if A.shape[0] and float((A @ xp - b).max()) > 1e-9 * scale:
        return None
    return xp


def reference_solve(
    H: FloatArray, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
) -> Attempt:
    """Solve the QP once with the reference: Clarabel at 1e-10 tolerances plus an exact polish.

    ``AlmostSolved`` (Clarabel's reduced accuracy) is accepted only when the polish succeeds.

    Returns:
        A backend attempt tuple ``(z, y, outcome, raw_status, iterations, seconds)``.
    """
    t0 = time.perf_counter()
    A, b = _conic(H, q, G, h, lb, ub)
    try:
        sol = _clarabel_dense(H, q, A, b, _REF_SETTINGS)
    except Exception as exc:  # the reference's failure is reported by the caller, not raised
        return (
            None,
            None,
            FAILED,
            f"reference raised {type(exc).__name__}: {exc}",
            0,
            time.perf_counter() - t0,
        )
    raw = str(sol.status)
    outcome = FAILED
    x: FloatArray | None = None
    y: FloatArray | None = None
    if raw in ("Solved", "AlmostSolved"):
        x = np.array(sol.x)
        ydual = np.array(sol.z)
        xp = polish(H, q, A, b, x, ydual, np.array(sol.s))
        if xp is not None:
            x = xp
            outcome = SOLVED
        elif raw == "Solved":
            outcome = SOLVED
        else:
            outcome = LIMIT
        y = ydual[: G.shape[0]].copy()
    elif raw in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
        outcome = CLAIMS_INFEASIBLE
    elif raw in ("MaxIterations", "MaxTime", "InsufficientProgress"):
        outcome = LIMIT
    return x, y, outcome, "reference " + raw, int(sol.iterations), time.perf_counter() - t0


def _least_violation(
    H: FloatArray, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
) -> tuple[FloatArray, float, FloatArray]:
    """Least-violating point: ``(z, max violation at z, least achievable violations s*)``."""
    import clarabel
    from scipy import sparse

    bad = np.flatnonzero(lb > ub)
    if bad.size:
        i = int(bad[0])
        raise SolverError(
            f"the bounds cross at index {i}: lb = {float(lb[i])!r} > ub = {float(ub[i])!r}, so no "
            "point lies within the bounds and no least-violating point exists. Fix the bounds."
        )
    nz = H.shape[0]
    nc = G.shape[0]
    # Phase 1: s* = the least achievable violations (unique: the objective is strictly convex
    # in s), from  min 0.5 ||s||^2  s.t.  G z - s <= h, lb <= z <= ub.
    inf = np.full(nc, np.inf)
    P1 = np.zeros((nz + nc, nz + nc))
    P1[nz:, nz:] = np.eye(nc)
    c1 = np.zeros(nz + nc)
    A1, b1 = _conic(
        P1,
        c1,
        np.hstack([G, -np.eye(nc)]),
        h,
        np.concatenate([lb, -inf]),
        np.concatenate([ub, inf]),
    )
    sol1 = _lv_solve(P1, c1, A1, b1, [clarabel.NonnegativeConeT(A1.shape[0])], "phase 1")
    x1 = np.array(sol1.x)
    # A weakly active row (a kink of the violation) leaves the interior-point s* only
    # O(sqrt(mu)) accurate (3e-6 measured); polish it exactly where its KKT system is regular
    # (z unique); where it is not, s* is unique anyway and the answer stands.
    x1p = polish(P1, c1, A1, b1, x1, np.array(sol1.z), np.array(sol1.s))
    if x1p is not None:
        x1 = x1p
    s_star = np.maximum(G.dot(np.clip(x1[:nz], lb, ub)) - h, 0.0)
    # Phase 2: the QP's optimum on the least-violating set. A row violated at the least
    # violation holds with equality on that whole set (every least-violating z has
    # G_i z - h_i = s*_i), so it is an equality; the other rows keep h + s* (s* ~ 0 there).
    tiny = 1e-9 * max(1.0, float(np.abs(h).max()))
    eqm = s_star > tiny
    E = np.flatnonzero(eqm)
    E = E[_independent(G[E], np.arange(E.size))] if E.size else E
    Ineq = np.flatnonzero(~eqm)
    hs = h + s_star
    Ai, bi = _conic(H, q, G[Ineq], hs[Ineq], lb, ub)
    A2 = np.vstack([G[E], Ai])
    b2 = np.concatenate([hs[E], bi])
    cones = []
    if E.size:
        cones.append(clarabel.ZeroConeT(E.size))
    if Ai.shape[0]:
        cones.append(clarabel.NonnegativeConeT(Ai.shape[0]))
    sol2 = _lv_solve(H, q, A2, b2, cones, "phase 2")
    z = np.array(sol2.x)
    eq = np.zeros(A2.shape[0], dtype=bool)
    eq[: E.size] = True
    zp = polish(H, q, A2, b2, z, np.array(sol2.z), np.array(sol2.s), eq)
    if zp is not None:
        z = zp
    del sparse
    z = np.clip(z, lb, ub)
    v = float((G.dot(z) - h).max()) if nc else 0.0
    return z, (v if v > 0.0 else 0.0), s_star


def _lv_solve(
    P: FloatArray, c: FloatArray, A: FloatArray, b: FloatArray, cones: list[Any], what: str
) -> Any:
    import clarabel
    from scipy import sparse

    st = clarabel.DefaultSettings()
    for k, v in _REF_SETTINGS.items():
        setattr(st, k, v)
    try:
        sol = clarabel.DefaultSolver(
            sparse.csc_matrix(np.triu(P)), c, sparse.csc_matrix(A), b, cones, st
        ).solve()
    except Exception as exc:
        raise SolverError(
            f"the least-violation problem ({what}) failed in Clarabel ({type(exc).__name__}: "
            f"{exc}). Check the QP data for NaN/inf."
        ) from exc
    raw = str(sol.status)
    if raw not in ("Solved", "AlmostSolved"):
        raise SolverError(
            f"the least-violation problem ({what}) was not solved (Clarabel status {raw!r}); it is "
            "always feasible, so the QP data are likely degenerate (H singular with a cost "
            "unbounded below on the least-violating set?). Check q and the bounds."
        )
    return sol


def least_violating(
    H: FloatArray,
    q: FloatArray,
    G: FloatArray,
    h: FloatArray,
    lb: FloatArray,
    ub: FloatArray,
) -> tuple[FloatArray, float]:
    """The least-violating point of ``G z <= h`` within the bounds, preferred by the QP.

    This is the ``eps -> 0`` limit of the least-violation problem
    ``min 0.5 ||s||^2 + eps (0.5 z'Hz + q'z)  s.t.  G z - s <= h,  lb <= z <= ub``, computed
    exactly in two solves (Clarabel one-shot at tolerances 1e-10, then an exact active-set
    polish): (1) the least achievable violations ``s*`` (``min 0.5 ||s||^2``, unique in s);
    (2) the QP's optimum on the least-violating set, ``min 0.5 z'Hz + q'z`` s.t. ``G_i z = h_i +
    s*_i`` on the rows with ``s*_i > 0`` and ``G_i z <= h_i`` on the others, within the bounds.
    So z is the optimum of the QP with ``h`` relaxed by the smallest possible amount; for a
    feasible QP it is the QP's optimum and the violation is 0.

    Why not one solve at a small eps (1e-6): measured here, (a) a *feasible* QP then gets a
    violation of about ``eps * lambda`` (lambda its multiplier: 1e-5..1e-3 on nearly parallel
    rows), so that violation cannot certify infeasibility; (b) the eps-scaled objective leaves
    z resolved only to ~1e-3 by an interior-point solver at tolerances 1e-10.

    Args:
        H: QP Hessian, shape (nz, nz), symmetric positive semidefinite.
        q: Linear cost, shape (nz,).
        G: Rows, shape (nc, nz). h: right-hand side, shape (nc,).
        lb: Lower bounds, shape (nz,), may be -inf. ub: upper bounds, shape (nz,), may be +inf.

    Returns:
        ``(z, max_violation)``: z of shape (nz,), finite and within ``[lb, ub]`` exactly, and
        ``max(0, max(G z - h))`` at z.

    Raises:
        DimensionError: Inconsistent shapes.
        SolverError: The bounds cross (some ``lb > ub``) or Clarabel fails.
    """
    H = np.asarray(H, dtype=np.float64)
    q, G, h, lb, ub = (np.asarray(a, dtype=np.float64) for a in (q, G, h, lb, ub))
    nz = H.shape[0] if H.ndim == 2 else -1
    if H.shape != (nz, nz) or q.shape != (nz,) or lb.shape != (nz,) or ub.shape != (nz,):
        raise DimensionError(
            f"least_violating needs H (nz, nz) and q, lb, ub (nz,); got H {H.shape}, q {q.shape}, "
            f"lb {lb.shape}, ub {ub.shape}. Pass arrays of matching sizes."
        )
    if G.ndim != 2 or G.shape[1] != nz or h.shape != (G.shape[0],):
        raise DimensionError(
            f"least_violating needs G (nc, {nz}) and h (nc,); got G {G.shape}, h {h.shape}. "
            "Pass arrays of matching sizes."
        )
    z, v, _ = _least_violation(H, q, G, h, lb, ub)
    return z, v
