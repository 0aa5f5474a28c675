"""The step of a filter with a QP backend: everything before the backend in one call.

A step of a filter without CLF rows whose rows run as a tape (:mod:`cbfkit.tape`) needs,
before the backend, three things that each cost a compiled call of their own otherwise: the rows
into the buffer (with a run-time disturbance and row tightenings folded into the offsets), the
nominal decision (every residual ``>= 0`` at the nominal and the nominal within the bounds:
NOMINAL, no QP), and the canonical form (:func:`cbfkit.qp.kernels.fill`). :func:`prestep` does
them in one call; the backend and the
certificate follow in :meth:`cbfkit.qp.pipeline.QPSolver.solve_filled`. It is the same
arithmetic as the general step (the same tape and the same fill), in fewer calls, because a
step of a small QP costs about as much in calls as in arithmetic.

When the backend is compiled too (cbfkit's dual active-set solver,
:mod:`cbfkit.qp.backends.goldfarb_idnani`), :func:`solve_step` goes on in the same call: the
backend's solve and the whole verification of a FILTERED step
(:func:`cbfkit.qp.kernels.certify_step`). A step it cannot certify is handed, filled, to the
pipeline's chain (which solves it again and decides), so the one-call path only ever returns
what the chain would have returned first.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .. import _jitcache
from ..qp import kernels, least_violation
from ..qp.backends.goldfarb_idnani import (
    GI_INFEASIBLE,
    GoldfarbIdnaniBackend,
    gi_solve,
    workspace,
)
from ..qp.canonical import H_CAP
from ..qp.least_violation import infeasible_step
from ..qp.pipeline import QPSolver
from ..qp.result import QPResult, Status
from ..qp.verify import ROUND_RTOL
from ..tape import run
from .rows import CompiledRows

__all__ = [
    "CERTIFIED",
    "FILLED",
    "FILLED_CAPPED",
    "INFEASIBLE",
    "NOMINAL",
    "OTHER",
    "PlainStep",
    "prestep",
    "solve_step",
]

#: Outcomes of :func:`prestep` (FILLED_CAPPED: filled, with a row capped, ``Canonical.capped``).
OTHER, NOMINAL, FILLED, FILLED_CAPPED = -1, 0, 1, 3
#: :func:`solve_step` returns ``CERTIFIED + count`` for a certified FILTERED answer with
#: ``count`` active constraints, ``INFEASIBLE + count`` for a certified INFEASIBLE one.
CERTIFIED, INFEASIBLE = 4, 1 << 20


@numba.njit(cache=True, nogil=True)
def prestep(
    ops: np.ndarray,
    regs: np.ndarray,
    x: np.ndarray,
    x_regs: np.ndarray,
    out_regs: np.ndarray,
    out_idx: np.ndarray,
    flat: np.ndarray,
    check: np.ndarray,
    lay: np.ndarray,
    k_in: np.ndarray,
    w: np.ndarray,
    margin: np.ndarray,
    c_out: np.ndarray,
    cf: np.ndarray,
    dims: np.ndarray,
    cap: float,
    work: np.ndarray,
) -> int:
    """Rows, nominal decision and canonical fill of one step (module docstring).

    ``lay`` holds where ``k``, ``c``, ``A`` and ``Le`` start in ``flat`` and the number of
    disturbance entries; the tape's arguments are those of :func:`cbfkit.tape.run`, the fill's
    those of :func:`cbfkit.qp.kernels.fill`. ``k_in`` (the nominal to use instead of the
    symbolic one), ``w`` (the run-time disturbance) and ``margin`` (row tightenings) are empty
    when absent; the rows' offsets used, ``c + Le w - margin``, are written to ``c_out``.

    Returns:
        :data:`NOMINAL`, :data:`FILLED` / :data:`FILLED_CAPPED` (the canonical form holds the
        step), or :data:`OTHER` (a row not finite, or a void row violated: the general step
        decides and says why).
    """
    for j in range(x.shape[0]):
        if not math.isfinite(x[j]):
            return OTHER
    low = run(ops, regs, x, x_regs, out_regs, out_idx, flat, check)
    if low != low:
        return OTHER
    m, nr, q = dims[0], dims[1], lay[4]
    k = flat[lay[0] : lay[0] + m] if k_in.shape[0] == 0 else k_in
    for j in range(m):
        if not math.isfinite(k[j]):
            return OTHER
    c = flat[lay[1] : lay[1] + nr]
    A = flat[lay[2] : lay[2] + nr * m].reshape((nr, m))
    Le = flat[lay[3] : lay[3] + nr * q].reshape((nr, q))
    for i in range(nr):
        ci = c[i]
        for j in range(w.shape[0]):
            ci += Le[i, j] * w[j]
        if margin.shape[0] > 0:
            ci -= margin[i]
        c_out[i] = ci
    if check.shape[0] == 0 or k_in.shape[0] > 0 or w.shape[0] > 0 or margin.shape[0] > 0:
        low = np.inf  # the residuals at this step's nominal, from the rows used
        for i in range(nr):
            r = c_out[i]
            for j in range(m):
                r += A[i, j] * k[j]
            if r < low:
                low = r
        if low != low:
            return OTHER
    if low >= 0.0:
        inside = True
        for j in range(m):  # the bounds lead the fill's constants (kernels.CANON_CONST)
            if not (cf[j] <= k[j] <= cf[m + j]):
                inside = False
        if inside:
            return NOMINAL
    flags = kernels.fill(k, A, c_out, cf, dims, cap, work)
    return OTHER if flags & 1 else 1 + flags


#: The integer fields of :func:`solve_step`'s packed ``ip``, in order (``wo``: the offsets in
#: ``work`` of ``q, G, ub, h, lb, kb, cs, scalars``, the iteration limit, the iterations, and
#: where ``z`` starts in ``gfs``, whether the least-violation link runs, the offsets in
#: ``work`` of ``n`` and ``h_full``, and in ``gfs`` of its scratch and its ``info``;
#: ``cins`` and ``lviw``: the certificate's and the link's integer scratch).
INT_FIELDS = (
    "ops",
    "x_regs",
    "out_regs",
    "out_idx",
    "check",
    "lay",
    "dims",
    "wo",
    "giw",
    "act",
    "cins",
    "lviw",
)
#: The float fields of its packed ``fp``, in order (``cap``: one entry).
FLOAT_FIELDS = ("cf", "J0", "kc", "E", "cap", "lo", "hi", "H")


def pack_fields(arrays: list[np.ndarray], dtype: type) -> tuple[np.ndarray, list[slice]]:
    """``[start_0, end_0, start_1, ...]`` then the arrays (raveled), as one array; and each
    field's slice in it (for the caller's views)."""
    head = 2 * len(arrays)
    sizes = [a.size for a in arrays]
    starts = np.cumsum([head, *sizes[:-1]])
    out: np.ndarray = np.empty(head + sum(sizes), dtype=dtype)
    sl = []
    for f, (a, st) in enumerate(zip(arrays, starts, strict=True)):
        out[2 * f], out[2 * f + 1] = st, st + a.size
        out[st : st + a.size] = a.ravel()
        sl.append(slice(int(st), int(st + a.size)))
    return out, sl


@numba.njit(cache=True, nogil=True)
def solve_step(
    x: np.ndarray,
    k_in: np.ndarray,
    w: np.ndarray,
    margin: np.ndarray,
    ip: np.ndarray,
    fp: np.ndarray,
    regs: np.ndarray,
    flat: np.ndarray,
    c_out: np.ndarray,
    work: np.ndarray,
    gfs: np.ndarray,
    v: np.ndarray,
) -> int:
    """:func:`prestep`, then the dual active-set solve and :func:`~cbfkit.qp.kernels.
    certify_step` (module docstring).

    The fixed arguments come packed (:func:`pack_fields`: one argument costs more to pass
    than this step's arithmetic): ``ip`` holds :data:`INT_FIELDS`, ``fp`` :data:`FLOAT_FIELDS`;
    ``gfs`` is the solver's float scratch
    (:func:`~cbfkit.qp.backends.goldfarb_idnani.workspace`), then ``z`` (nz), the rows'
    multipliers (nr) and the certificate's float scratch (its integer one is the field ``cins``);
    ``v`` and the field ``act`` receive the certified answer.

    Returns:
        :func:`prestep`'s outcome when it is not FILLED, FILLED / FILLED_CAPPED when the answer
        was not certified here, else :data:`CERTIFIED` (:data:`INFEASIBLE` for a certified
        infeasible step) plus the number of active constraints.
    """
    ops = ip[ip[0] : ip[1]].reshape((-1, 4))
    x_regs = ip[ip[2] : ip[3]]
    out_regs = ip[ip[4] : ip[5]]
    out_idx = ip[ip[6] : ip[7]]
    check = ip[ip[8] : ip[9]]
    lay = ip[ip[10] : ip[11]]
    dims = ip[ip[12] : ip[13]]
    wo = ip[ip[14] : ip[15]]
    giw = ip[ip[16] : ip[17]]
    act = ip[ip[18] : ip[19]]
    cins = ip[ip[20] : ip[21]]
    lviw = ip[ip[22] : ip[23]]
    cf = fp[int(fp[0]) : int(fp[1])]
    J0 = fp[int(fp[2]) : int(fp[3])]
    kc = fp[int(fp[4]) : int(fp[5])]
    Ef = fp[int(fp[6]) : int(fp[7])]
    cap = fp[int(fp[8])]
    lo = fp[int(fp[10]) : int(fp[11])]
    hi = fp[int(fp[12]) : int(fp[13])]
    code = prestep(
        ops,
        regs,
        x,
        x_regs,
        out_regs,
        out_idx,
        flat,
        check,
        lay,
        k_in,
        w,
        margin,
        c_out,
        cf,
        dims,
        cap,
        work,
    )
    if code <= 0:
        return code
    m, nr, na = dims[0], dims[1], dims[2]
    nz = m + na
    q = work[wo[0] : wo[0] + nz]
    G = work[wo[1] : wo[1] + nr * nz].reshape((nr, nz))
    ub = work[wo[2] : wo[2] + nz]
    h = work[wo[3] : wo[3] + nr]
    lb = work[wo[4] : wo[4] + nz]
    kb = work[wo[5] : wo[5] + m]
    cs = work[wo[6] : wo[6] + na]
    scalars = work[wo[7] : wo[7] + 2]
    top = wo[10]
    z = gfs[top : top + nz]
    y = gfs[top + nz : top + nz + nr]
    k = flat[lay[0] : lay[0] + m] if k_in.shape[0] == 0 else k_in
    A = flat[lay[2] : lay[2] + nr * m].reshape((nr, m))
    Dinv = cf[3 * m : 4 * m]  # kernels.CANON_CONST: lb, ub, D, Dinv lead
    whiten = cf[cf.shape[0] - 1] != 0.0
    J0m = J0.reshape((nz, nz))
    it = gi_solve(J0m, q, G, h, lb, ub, wo[8], z, y, gfs[:top], giw)
    if it == GI_INFEASIBLE and wo[11] != 0:
        # the least-violation link in the same call (cbfkit.qp.least_violation)
        hh = work[wo[13] : wo[13] + nr] if scalars[1] != 0.0 else h
        info = gfs[wo[15] : wo[15] + 3]
        count = infeasible_step(
            q,
            G,
            hh,
            lb,
            ub,
            work[wo[12] : wo[12] + nr],
            kb,
            Dinv,
            scalars,
            whiten,
            J0m,
            fp[int(fp[14]) : int(fp[15])].reshape((nz, nz)),
            k,
            A,
            c_out,
            lo,
            hi,
            kc,
            dims,
            v,
            act,
            gfs[wo[14] : wo[15]],
            lviw,
            info,
        )
        if count < 0:
            return code
        wo[9] = int(info[2])
        return INFEASIBLE + count
    if it < 0:
        return code
    wo[9] = it
    count = kernels.certify_step(
        z,
        kb,
        cs,
        Dinv,
        scalars,
        whiten,
        k,
        A,
        c_out,
        kc,
        dims,
        Ef.reshape((nr, na)),
        ROUND_RTOL,
        v,
        act,
        gfs[top + nz + nr :],
        cins,
    )
    return code if count < 0 else CERTIFIED + count


class PlainStep:
    """:func:`prestep` (or :func:`solve_step`) bound to one filter's rows and QP solver.

    Attributes:
        c: The rows' offsets of the last step (``c + Le w - margin``), shape (nb,).
        solves: Whether a call also solves and certifies (the backend is compiled).
        v, iterations: The certified answer ``(u, a)`` and the solver's iterations, after a
            call that returned :data:`CERTIFIED` or more (``v`` is overwritten by the next call).
        NOMINAL, FILLED, FILLED_CAPPED, OTHER, CERTIFIED, INFEASIBLE: The outcomes (the
            module's constants).
    """

    NOMINAL, FILLED, FILLED_CAPPED, OTHER = NOMINAL, FILLED, FILLED_CAPPED, OTHER
    CERTIFIED, INFEASIBLE = CERTIFIED, INFEASIBLE

    def __init__(self, rows: CompiledRows, solver: QPSolver) -> None:
        canon = solver.canon
        if rows.tape is None or canon.nr != rows.nb:
            raise ValueError("a compiled step needs the rows' tape and no CLF rows")
        self._rows, self._canon = rows, canon
        self._lay = np.array(
            [rows.sl_k.start, rows.sl_c.start, rows.sl_A.start, rows.sl_Le.start, rows.qe],
            dtype=np.int64,
        )
        self.c = np.zeros(rows.nb)
        backend = solver.backend
        self.solves = False
        if isinstance(backend, GoldfarbIdnaniBackend):
            self.solves = True
            m, nr, na = canon.m, canon.nr, canon.na
            at = kernels.offsets(kernels.CANON_WORK, m, nr, na)
            names = ("q", "G", "ub", "h", "lb", "kb", "cs", "scalars")
            fs, giw = workspace(canon.nz, nr)
            cfs, cins = kernels.certify_scratch(nr, canon.nz)
            lv = solver._lv is not None  # the least-violation link applies (no aux columns)
            lfs, lviw = least_violation.scratch(canon.nz, nr)
            at_lv = fs.size + 2 * canon.nz + nr + cfs.size  # where its scratch starts in gfs
            wo = np.array(
                [at[f] for f in names]
                + [backend.max_iter, 0, fs.size, int(lv), at["n"], at["h_full"]]
                + [at_lv, at_lv + lfs.size],
                dtype=np.int64,
            )
            ints = [
                rows.tape.ops,  # type: ignore[union-attr]
                rows._x_regs,
                rows._out_regs,
                rows._var_idx,
                rows._check,
                self._lay,
                canon._dims,
                wo,
                giw,
                np.zeros(nr + m, dtype=np.int64),
                cins,
                lviw,
            ]
            ip, isl = pack_fields([np.asarray(a, dtype=np.int64) for a in ints], np.int64)
            K = solver.kkt
            floats = [
                canon._cf,
                backend.J0,
                K._kc,
                solver._E,
                np.array([H_CAP]),
                K.lo,
                K.hi,
                canon.H,
            ]
            fp, _ = pack_fields([np.asarray(a, dtype=np.float64) for a in floats], np.float64)
            self._wo = ip[isl[INT_FIELDS.index("wo")]]
            self._act = ip[isl[INT_FIELDS.index("act")]]
            self.v = np.empty(canon.nz)
            gfs = np.concatenate([fs, np.zeros(2 * canon.nz + nr), cfs, lfs, np.zeros(3)])
            self._info = gfs[at_lv + lfs.size :]
            self._solver = solver
            #: the fixed arguments of :func:`solve_step` after ``(x, k, w, margin)``
            self.args = (ip, fp, rows._regs, rows.flat, self.c, canon._work, gfs, self.v)

    @property
    def iterations(self) -> int:
        return int(self._wo[9])

    def active(self, code: int) -> tuple[int, ...]:
        """The certified answer's active constraints (encoded as in ``QPResult.active``)."""
        return tuple(self._act[: code - (INFEASIBLE if code >= INFEASIBLE else CERTIFIED)].tolist())

    def result(self, code: int, seconds: float) -> QPResult:
        """The QP result of a call that returned :data:`CERTIFIED` or more."""
        if code >= INFEASIBLE:
            reason = self._solver.compiled_infeasible_reason(float(self._info[0]))
            return self._solver.certified(
                self.v, self.active(code), self.iterations, seconds, Status.INFEASIBLE, reason
            )
        return self._solver.certified(self.v, self.active(code), self.iterations, seconds)

    def __call__(self, x: np.ndarray, k: np.ndarray, w: np.ndarray, margin: np.ndarray) -> int:
        """One step at the state ``x`` (float64, shape (n,)); ``k``, ``w`` and ``margin``
        float64 arrays, empty when absent. The canonical form's flags are set when it was
        filled."""
        r, cn = self._rows, self._canon
        if self.solves:
            code: int = solve_step(x, k, w, margin, *self.args)
        else:
            code = prestep(
                r.tape.ops,  # type: ignore[union-attr]
                r._regs,
                x,
                r._x_regs,
                r._out_regs,
                r._var_idx,
                r.flat,
                r._check,
                self._lay,
                k,
                w,
                margin,
                self.c,
                cn._cf,
                cn._dims,
                H_CAP,
                cn._work,
            )
        if code > 0:
            cn.any_void_bad = False
            cn.capped = code == FILLED_CAPPED or (code >= CERTIFIED and bool(cn.scalars[1] != 0.0))
        return code


def _sources() -> list[str]:
    from .. import tape
    from ..qp import kernels as k
    from ..qp import least_violation as lv
    from ..qp import verify
    from ..qp.backends import goldfarb_idnani as gi

    # verify: solve_step reads its ROUND_RTOL, which numba freezes into the compiled code
    return [__file__, tape.__file__, k.__file__, lv.__file__, gi.__file__, verify.__file__]


_jitcache.guard([prestep, solve_step], _sources())
