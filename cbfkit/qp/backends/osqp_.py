"""OSQP backend: one persistent ``osqp.OSQP`` workspace, updated in place at every step.

OSQP (Stellato et al. 2020) is an ADMM solver for ``min 0.5 x'Px + q'x, l <= A x <= u``. Here
``A = [G; I]`` with a *fixed dense* CSC pattern built by hand (scipy drops explicit zeros, and
``update(Ax=...)`` needs every entry of the pattern); each step refills the values ``Ax`` (one
strided copy of ``G.T`` into a preallocated buffer), ``q``, and the stacks ``l = [-inf; lb]``,
``u = [h; ub]`` (infinities clipped to OSQP_INFTY = 1e30, as OSQP's own wrapper does). The
workspace uses ``algebra='builtin'`` (otherwise each construction retries the optional MKL/CUDA
imports, 90-160 us). It is set up at the first solve; later steps call the pybind workspace
(``OSQP._solver``) directly, which skips the pure-Python wrapper's per-call work (re-clipping in
``update``, a result namespace in ``solve``); where that attribute is missing (another osqp
version) the public ``update``/``solve`` are used.

Settings (defaults of this module, OSQP 1.1 names): ``eps_abs = eps_rel = 1e-9``,
``polishing = True``, ``max_iter = 20000``, ``verbose = False``; warm starting on (OSQP's
default). Evidence, against an exact active-set enumeration on 270 random canonical QPs
(nz in {1, 2, 4}, nc <= 6, bounds and slack columns or not) and 152 near-degenerate ones
(nearly parallel, duplicate and weakly active rows): at OSQP's defaults (eps 1e-3, no
polishing) the maximum relative error is 6.0e-3 (random) and 3.5e-2 (near-degenerate); with
polishing, eps 1e-5 gives 9.3e-5, eps 1e-7 1.8e-7 and eps 1e-9 7.4e-13 (near-degenerate; the
random ones are polished to 2e-15 at all three). eps 1e-7 would save about 20 % of the
iterations; 1e-9 keeps a margin. Warm starting (ADMM's termination is checked on the new
data, so it cannot return a stale answer) saves 2-10 % of the iterations and 1-35 % of the
time on pools of alternating active/inactive steps, (nz, nc) from (1, 2) to (10, 20).

Trap: with ``polishing = True`` OSQP 1.1.3 prints "Polishing not needed - no active set
detected at optimal point" to the C-level stdout (not ``sys.stdout``) whenever no constraint is
active at the optimum, whatever ``verbose`` says (confirmed). Redirecting file descriptor 1
around each solve costs about 1 us here, but it is process-wide (another thread's output is
lost meanwhile). This backend instead appends one decoupled variable ``w`` with cost
``0.5 w^2 - w`` and the row ``w <= 0``: that row is always active (multiplier 1), so OSQP's
polish always finds an active set, never prints, and polishes the real variables on their own
active set (the exact unconstrained optimum when none is active). Cost: one variable and one
row. With ``polishing = False`` no extra variable is added (and nothing is printed).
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

_OSQP_INFTY = 1e30
_STATUS = {
    1: "solved",
    2: "solved inaccurate",
    3: "primal infeasible",
    4: "primal infeasible inaccurate",
    5: "dual infeasible",
    6: "dual infeasible inaccurate",
    7: "maximum iterations reached",
    8: "run time limit reached",
    9: "problem non convex",
    10: "interrupted",
    11: "unsolved",
}
_EXTRA_OPTIONS = frozenset({"solver_type", "cg_preconditioner"})
_RENAMED = {"polish": "polishing", "warm_start": "warm_starting"}


class OsqpBackend(Backend):
    """OSQP through one persistent workspace (see the module docstring)."""

    name: ClassVar[str] = "osqp"
    defaults: ClassVar[dict[str, Any]] = {
        "eps_abs": 1e-9,
        "eps_rel": 1e-9,
        "polishing": True,
        "max_iter": 20000,
        "verbose": False,
    }

    def _setup(self) -> None:
        import osqp

        for old, new in _RENAMED.items():
            if old in self.options:
                raise ValueError(
                    f"option {old!r}={self.options[old]!r} for backend 'osqp' is the pre-1.0 name; "
                    f"OSQP 1.1 calls it {new!r}: pass {new}={self.options[old]!r}."
                )
        prob = osqp.OSQP(algebra="builtin")
        valid = {
            k for k in prob.ext.OSQPSettings.__dict__ if not k.startswith("_")
        } | _EXTRA_OPTIONS
        check_option_names(self.name, self.options, valid)
        self.native = prob
        nz, nc = self.nz, self.nc
        d = 1 if self.options.get("polishing") else 0
        n = nz + d
        m = nc + nz + d
        # P: dense upper triangle of H (explicit zeros kept) plus the dummy's 1.
        rows = [np.arange(j + 1) for j in range(nz)]
        Pi = np.concatenate(rows + ([np.array([nz])] if d else [])).astype(np.int64)
        Pp = np.concatenate([[0], np.cumsum([r.size for r in rows] + ([1] if d else []))]).astype(
            np.int64
        )
        Px = np.concatenate(
            [self.H[r, j] for j, r in enumerate(rows)] + ([np.ones(1)] if d else [])
        )
        # A = [G; I; (dummy row)]: column j holds rows 0..nc-1 then row nc + j.
        per = nc + 1
        Ai = np.concatenate(
            [np.concatenate([np.arange(nc), [nc + j]]) for j in range(nz)]
            + ([np.array([nc + nz])] if d else [])
        ).astype(np.int64)
        Ap = np.concatenate(
            [np.arange(nz + 1) * per, [nz * per + 1]] if d else [np.arange(nz + 1) * per]
        ).astype(np.int64)
        self._Ax = np.ones(nz * per + d)
        self._AxG = self._Ax[: nz * per].reshape(nz, per)[:, :nc]  # view: column-major G
        self._P = (Px, Pi, Pp, (n, n))
        self._A = (Ai, Ap, (m, n))
        self._q = np.full(n, -1.0)
        self._l = np.full(m, -_OSQP_INFTY)
        self._u = np.zeros(m)
        self._qv = self._q[:nz]
        self._uh = self._u[:nc]
        self._ub = self._u[nc : nc + nz]
        self._lb = self._l[nc : nc + nz]
        self._fast: Any = None
        self._ready = False
        # Validate option values now (OSQP checks them when its settings are applied).
        try:
            self._build()
        except (TypeError, ValueError, AssertionError, RuntimeError) as exc:
            raise ValueError(
                f"invalid options for backend 'osqp' {self.options!r}: {exc}. See the OSQP "
                "settings documentation for names and types."
            ) from exc
        self._ready = False

    def _build(self) -> None:
        from scipy import sparse

        Px, Pi, Pp, ps = self._P
        Ai, Ap, as_ = self._A
        import osqp

        P = sparse.csc_matrix((Px, Pi, Pp), shape=ps)
        A = sparse.csc_matrix((self._Ax.copy(), Ai, Ap), shape=as_)
        if self._ready:  # a cold start is a new native solver: nothing of the old one is kept
            self.native = osqp.OSQP(algebra="builtin")
        self.native.setup(P, self._q, A, self._l, self._u, **self.options)
        self._fast = getattr(self.native, "_solver", None)
        self._ready = True

    def _fill(
        self, q: FloatArray, G: FloatArray, h: FloatArray, lb: FloatArray, ub: FloatArray
    ) -> None:
        self._qv[...] = q
        self._AxG[...] = G.T
        np.minimum(h, _OSQP_INFTY, out=self._uh)
        np.minimum(ub, _OSQP_INFTY, out=self._ub)
        np.maximum(lb, -_OSQP_INFTY, out=self._lb)

    def _run(
        self,
        q: FloatArray,
        G: FloatArray,
        h: FloatArray,
        lb: FloatArray,
        ub: FloatArray,
        cold: bool,
    ) -> Attempt:
        try:
            self._fill(q, G, h, lb, ub)
            t0 = time.perf_counter()
            if cold or not self._ready:
                self._build()
            else:
                s = self._fast
                if s is not None:
                    s.update_data_vec(q=self._q, l=self._l, u=self._u)
                    s.update_data_mat(P_x=None, P_i=None, A_x=self._Ax, A_i=None)
                else:
                    self.native.update(q=self._q, l=self._l, u=self._u, Ax=self._Ax)
            s = self._fast
            if s is not None:
                s.solve()
                info = s.info
                sol = s.solution
            else:
                res = self.native.solve(raise_error=False)
                info, sol = res.info, res
            code = int(info.status_val)
            it = int(info.iter)
            if code == 1:
                z = np.array(sol.x[: self.nz])
                y = np.array(sol.y[: self.nc])
        except Exception as exc:
            raise self._raise(exc, "update/solve") from exc
        dt = time.perf_counter() - t0
        raw = _STATUS.get(code, str(code))
        if code == 1:
            return z, y, SOLVED, raw, it, dt
        outcome = CLAIMS_INFEASIBLE if code in (3, 4) else LIMIT if code in (2, 7, 8) else FAILED
        return None, None, outcome, raw, it, dt
