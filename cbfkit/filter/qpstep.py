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
"""

from __future__ import annotations

import numba
import numpy as np

from ..qp import kernels
from ..qp.canonical import H_CAP, Canonical
from ..tape import run
from .rows import CompiledRows

__all__ = ["FILLED", "FILLED_CAPPED", "NOMINAL", "OTHER", "PlainStep", "prestep"]

#: Outcomes of :func:`prestep` (FILLED_CAPPED: filled, with a row capped, ``Canonical.capped``).
OTHER, NOMINAL, FILLED, FILLED_CAPPED = -1, 0, 1, 3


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
    low = run(ops, regs, x, x_regs, out_regs, out_idx, flat, check)
    if low != low:
        return OTHER
    m, nr, q = dims[0], dims[1], lay[4]
    k = flat[lay[0] : lay[0] + m] if k_in.shape[0] == 0 else k_in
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


class PlainStep:
    """:func:`prestep` bound to one filter's rows and canonical form.

    Attributes:
        c: The rows' offsets of the last step (``c + Le w - margin``), shape (nb,).
        NOMINAL, FILLED, FILLED_CAPPED, OTHER: The outcomes (the module's constants).
    """

    NOMINAL, FILLED, FILLED_CAPPED, OTHER = NOMINAL, FILLED, FILLED_CAPPED, OTHER

    def __init__(self, rows: CompiledRows, canon: Canonical) -> None:
        if rows.tape is None or canon.nr != rows.nb:
            raise ValueError("a compiled step needs the rows' tape and no CLF rows")
        self._rows, self._canon = rows, canon
        self._lay = np.array(
            [rows.sl_k.start, rows.sl_c.start, rows.sl_A.start, rows.sl_Le.start, rows.qe],
            dtype=np.int64,
        )
        self.c = np.zeros(rows.nb)

    def __call__(self, x: np.ndarray, k: np.ndarray, w: np.ndarray, margin: np.ndarray) -> int:
        """:func:`prestep` at the state ``x`` (float64, shape (n,)); ``k``, ``w`` and
        ``margin`` float64 arrays, empty when absent. The canonical form's flags are set when
        it was filled."""
        r, cn = self._rows, self._canon
        code: int = prestep(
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
            cn.capped = code == FILLED_CAPPED
        return code
