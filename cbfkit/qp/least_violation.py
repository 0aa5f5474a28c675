"""The least-violation link of a definite QP, compiled: an infeasible step in one call.

When the dual active-set backend (:mod:`cbfkit.qp.backends.goldfarb_idnani`) finds no point,
the step is INFEASIBLE only if that is certified, and its input must be the least-violating
one (:mod:`cbfkit.qp.pipeline`, step 3). For a QP with a positive definite Hessian and no
auxiliary columns, :func:`infeasible_step` does the whole link in one compiled call:

1. **Least violation.** In the canonical form (rows of unit norm), the QP with every row
   given a violation ``sigma_i >= 0`` priced at ``rho / 2 sigma_i^2`` is definite, and the
   same dual active-set solve answers it. For large ``rho`` its point minimises the summed
   squared violations first and the QP's cost second. Its point, then the same point with
   the bounds it nears taken as reached, then the QP re-solved with only the violations beyond
   the price's resolution relaxed, is accepted when it meets the least-squares optimality
   conditions to ``LSQ_RTOL`` of each column's terms (the test the pipeline applies to any
   phase-1 point), in the canonical units and in the rows' own; otherwise ``rho`` is raised and
   the solve repeated. The violated rows' violations are then made exact by their least squares
   (one residual, whatever the solution).
2. **Certificate.** The violations, in the rows' own units, give Farkas multipliers
   ``y_i = viol_i / n_i^2``; where a column has no bound on the side the combination points to,
   ``y`` is first projected onto the combinations that leave it at zero. The step is INFEASIBLE
   only when the margin of that certificate exceeds ``LV_RTOL`` of its terms.
3. **Answer.** Each row relaxed by exactly its violation, the least-violating point is polished
   and certified as the optimum of the relaxed QP (:func:`cbfkit.qp.kernels.certify_into`);
   where the polish cannot decide (more relaxed rows than inputs), the priced QP's own row
   multipliers, which are the relaxed QP's, certify it by its stationarity.

Any step that does not pass a check returns a failure code, and the pipeline's general chain
(which decides every case, more slowly) takes the step: this link only ever returns what the
chain would have certified.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .. import _jitcache
from . import kernels
from .backends.goldfarb_idnani import gi_solve
from .verify import ROUND_RTOL

__all__ = ["FEAS_RTOL", "LSQ_RTOL", "LV_RTOL", "infeasible_step", "scratch"]

#: The least-squares optimality conditions hold to this fraction of each column's terms.
LSQ_RTOL = 1e-9
#: The relaxed rows hold at the answer to this fraction of their terms (as in
#: :mod:`cbfkit.qp.verify`).
FEAS_RTOL = 1e-9
#: The Farkas margin above which the step is certified INFEASIBLE here (the pipeline looks for
#: a feasible optimum below it).
LV_RTOL = 1e-6
#: The first violation price, times ``max(1, |q|)`` (canonical units); raised at most
#: ``_TRIES - 1`` times, up to ``_RHO_MAX``.
_RHO0 = 1e9
_RHO_MAX = 1e15
_TRIES = 3

#: Failure codes (a certified INFEASIBLE answer returns its number of active constraints).
NO_SOLVE, NOT_LEAST, NO_CERTIFICATE, NOT_CERTIFIED = -1, -2, -3, -4

_jit = numba.njit(cache=True, nogil=True)


def scratch(nz: int, nr: int) -> tuple[np.ndarray, np.ndarray]:
    """The float and integer scratch of :func:`infeasible_step`."""
    n1 = nz + nr
    cf, ci = kernels.certify_scratch(nr, nz)
    size = n1 * n1 + 4 * n1 + nr * n1 + nr + (2 * n1 * n1 + 4 * n1 + 1) + 4 * nr + nz
    size += nr * nz + nz * nz + 3 * nz + cf.size
    return np.zeros(size), np.zeros(n1 + nr + 2 * n1 + nr + 2 * nz + ci.size, dtype=np.int64)


@_jit
def _farkas(
    A: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray, y: np.ndarray, feas: float
) -> float:
    """:func:`cbfkit.qp.verify.farkas_margin` (the same arithmetic, compiled)."""
    nr, m = A.shape
    anyp = False
    for i in range(nr):
        if y[i] < 0.0:
            return 0.0
        if y[i] > 0.0:
            anyp = True
    if not anyp:
        return 0.0
    total, size = 0.0, 0.0
    for i in range(nr):
        total += y[i] * c[i]
        size += y[i] * abs(c[i])
    for j in range(m):
        a, sz = 0.0, 0.0
        for i in range(nr):
            a += A[i, j] * y[i]
            sz += abs(A[i, j]) * y[i]
        if abs(a) <= 1e-12 * sz:
            continue
        top = a * hi[j] if a > 0.0 else a * lo[j]
        if not math.isfinite(top):
            return 0.0
        total += top
        size += abs(top)
    if not total < -feas * size:
        return 0.0
    return -total / size


@_jit
def _off_kkt(g: float, tol: float, at_lo: bool, at_hi: bool) -> bool:
    """Whether a variable's gradient ``g`` breaks the optimality conditions of a minimisation
    beyond ``tol``: nonzero where the variable is free, negative at its lower bound, positive
    at its upper one (a fixed variable, at both, takes any)."""
    if at_lo and at_hi:
        return False
    if at_lo:
        return g < -tol
    if at_hi:
        return g > tol
    return abs(g) > tol


@_jit
def _lsq_need(
    G: np.ndarray,
    h: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    x: np.ndarray,
    e: np.ndarray,
    nz: int,
    nr: int,
) -> float:
    """How far ``x`` is from the least-squares optimality conditions of ``min sum_i max(0,
    G_i x - h_i)^2`` over ``lb <= x <= ub``: the worst ratio of a column's gradient (with its
    sign at a bound) to ``LSQ_RTOL`` of its terms; ``<= 1`` when they hold. Writes the
    violations into ``e`` (a violation within the rounding of its row's terms is none: alone in
    a column it would need to be exactly zero)."""
    for i in range(nr):
        r, sc = -h[i], abs(h[i])
        for j in range(nz):
            r += G[i, j] * x[j]
            sc += abs(G[i, j] * x[j])
        e[i] = r if r > 8.0 * (nz + 1) * 2.220446049250313e-16 * sc else 0.0
    need = 0.0
    for j in range(nz):
        g, tol = 0.0, 0.0
        for i in range(nr):
            g += G[i, j] * e[i]
            tol += abs(G[i, j]) * e[i]
        tol *= LSQ_RTOL
        at_lo, at_hi = x[j] <= lb[j], x[j] >= ub[j]
        bad = 0.0
        if not at_lo and not at_hi:
            bad = abs(g)
        elif at_lo and not at_hi and g < 0.0:
            bad = -g
        elif at_hi and not at_lo and g > 0.0:
            bad = g
        if bad > tol:
            need = max(need, bad / max(tol, 1e-300))
    return need


@_jit
def _exact_violations(
    A: np.ndarray,
    c: np.ndarray,
    n: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    v0: np.ndarray,
    S: np.ndarray,
    ns: int,
    viol: np.ndarray,
    K: np.ndarray,
    t: np.ndarray,
    u: np.ndarray,
    keep: np.ndarray,
) -> None:
    """The violations of the rows ``S[:ns]`` (violated at ``v0``) made exact: the least squares
    of ``(A_i u + c_i) / n_i`` over the inputs ``v0`` leaves free (the others at their bound)
    has one residual, whatever the solution, and a point accurate only to the canonical form's
    rounding gives it to that rounding alone. Kept when it is not larger (its relaxed rows then
    hold at the least-violating point; the certificate that follows checks them)."""
    m = A.shape[1]
    nf = 0
    for j in range(m):
        if lo[j] < v0[j] < hi[j]:
            nf += 1
    if nf == 0:
        return
    F = keep  # scratch for the free indices' mask is not needed: recompute on the fly
    Km = K[: nf * nf].reshape((nf, nf))
    ia = 0
    for j in range(m):
        if not lo[j] < v0[j] < hi[j]:
            continue
        jb_i = 0
        for jb in range(m):
            if not lo[jb] < v0[jb] < hi[jb]:
                continue
            g = 0.0
            for w in range(ns):
                i = S[w]
                g += A[i, j] * A[i, jb] / (n[i] * n[i])
            Km[ia, jb_i] = g
            jb_i += 1
        r = 0.0
        for w in range(ns):
            i = S[w]
            b = c[i]
            for jb in range(m):
                if not lo[jb] < v0[jb] < hi[jb]:
                    b += A[i, jb] * v0[jb]
            r -= A[i, j] * b / (n[i] * n[i])
        t[ia] = r
        ia += 1
    kernels._cholesky_skip(Km, nf, F)
    for ia in range(nf):
        if not F[ia]:
            t[ia] = 0.0
    kernels._cho_solve(Km, nf, t)
    ia = 0
    for j in range(m):
        if lo[j] < v0[j] < hi[j]:
            u[j] = t[ia]
            ia += 1
        else:
            u[j] = v0[j]
    old, new = 0.0, 0.0
    for w in range(ns):
        i = S[w]
        r = c[i]
        for j in range(m):
            r += A[i, j] * u[j]
        new += (min(r, 0.0) / n[i]) ** 2
        old += (viol[i] / n[i]) ** 2
    if not new <= old:
        return
    for w in range(ns):
        i = S[w]
        r = c[i]
        for j in range(m):
            r += A[i, j] * u[j]
        viol[i] = max(-r, 0.0)


@_jit
def infeasible_step(
    q: np.ndarray,
    G: np.ndarray,
    h: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    n: np.ndarray,
    kb: np.ndarray,
    Dinv: np.ndarray,
    scalars: np.ndarray,
    whiten: bool,
    J0: np.ndarray,
    H: np.ndarray,
    k: np.ndarray,
    A: np.ndarray,
    c: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    kc: np.ndarray,
    dims: np.ndarray,
    v: np.ndarray,
    act: np.ndarray,
    fs: np.ndarray,
    iw: np.ndarray,
    info: np.ndarray,
) -> int:
    """The least-violation link (module docstring) of the canonical step ``q, G, h`` (``h``
    uncapped), ``lb, ub``, with row norms ``n``, centre ``kb``, ``Dinv`` and ``scalars`` of
    :class:`~cbfkit.qp.canonical.Canonical`, its Hessian ``H = L L^T`` and ``J0 = L^-T``; ``k,
    A, c, lo, hi``
    the step in the rows' units (no auxiliary columns); ``kc, dims`` the certificate's data.

    Writes the certified answer into ``v`` and ``act`` and ``[margin, rho, iterations]`` into
    ``info``.

    Returns:
        The number of active constraints of the certified INFEASIBLE answer, or a failure code
        (:data:`NO_SOLVE`, :data:`NOT_LEAST`, :data:`NO_CERTIFICATE`, :data:`NOT_CERTIFIED`).
    """
    nz, nr = q.shape[0], h.shape[0]
    m = nz
    n1 = nz + nr
    o = 0
    J1 = fs[o : o + n1 * n1].reshape((n1, n1))
    o += n1 * n1
    q1 = fs[o : o + n1]
    o += n1
    lb1 = fs[o : o + n1]
    o += n1
    ub1 = fs[o : o + n1]
    o += n1
    x1 = fs[o : o + n1]
    o += n1
    G1 = fs[o : o + nr * n1].reshape((nr, n1))
    o += nr * n1
    y1 = fs[o : o + nr]
    o += nr
    gsz = 2 * n1 * n1 + 4 * n1 + 1
    gfs = fs[o : o + gsz]
    o += gsz
    e = fs[o : o + nr]
    o += nr
    viol = fs[o : o + nr]
    o += nr
    y = fs[o : o + nr]
    o += nr
    c2 = fs[o : o + nr]
    o += nr
    v0 = fs[o : o + nz]
    o += nz
    N = fs[o : o + nr * nz]  # the projection's (|Z|, |S|) system, then its Gram matrix
    o += nr * nz
    K = fs[o : o + nz * nz]
    o += nz * nz
    t = fs[o : o + nz]
    o += nz
    a = fs[o : o + nz]
    o += nz
    asz = fs[o : o + nz]
    o += nz
    cfs = fs[o:]
    giw = iw[0 : n1 + nr + 2 * n1]
    oi = n1 + nr + 2 * n1
    S = iw[oi : oi + nr]
    Z = iw[oi + nr : oi + nr + nz]
    keep = iw[oi + nr + nz : oi + nr + 2 * nz].view(np.bool_)
    cins = iw[oi + nr + 2 * nz :]

    # --- 1. the least-violating point, by the priced violations --------------------------
    qn = 1.0
    for j in range(nz):
        qn = max(qn, abs(q[j]))
    rho = _RHO0 * qn
    for i in range(n1):
        for j in range(n1):
            J1[i, j] = 0.0
    for i in range(nz):
        for j in range(nz):
            J1[i, j] = J0[i, j]
    for i in range(nr):
        for j in range(nz):
            G1[i, j] = G[i, j]
        for j in range(nr):
            G1[i, nz + j] = -1.0 if i == j else 0.0
    for j in range(nz):
        q1[j] = q[j]
        lb1[j] = lb[j]
        ub1[j] = ub[j]
    for i in range(nr):
        q1[nz + i] = 0.0
        lb1[nz + i] = 0.0
        ub1[nz + i] = np.inf
    least = False
    its = 0
    for _try in range(_TRIES):
        for i in range(nr):
            J1[nz + i, nz + i] = 1.0 / math.sqrt(rho)
        it = gi_solve(J1, q1, G1, h, lb1, ub1, 10 * (nr + 2 * n1) + 10, x1, y1, gfs, giw)
        if it < 0:
            return NO_SOLVE
        its += it
        for j in range(nz):
            a[j] = x1[j]  # the priced point (scratch until step 2)
        # as solved (a bound the solve made active holds to rounding: exactly), then with the
        # bounds the priced point approaches (within about |q| / rho) taken as reached: the
        # least-squares point may sit on a bound that the priced one only nears
        # and last, the QP with each row relaxed by the priced point's violation, where that
        # violation is beyond the price's resolution (a row the least-squares point meets
        # comes out violated by O(|q| / rho): met exactly here)
        for variant in range(3):
            near = 1e-12 if variant != 1 else 1e2 * qn / rho
            for j in range(nz):
                x1[j] = a[j]
            if variant == 2:
                need = _lsq_need(G, h, lb, ub, x1, e, nz, nr)  # e at the priced point
                for i in range(nr):
                    viol[i] = h[i] + (e[i] if e[i] > 1e3 * qn / rho * max(1.0, abs(h[i])) else 0.0)
                if gi_solve(J0, q, G, viol, lb, ub, 10 * (nr + 2 * n1) + 10, x1, y1, gfs, giw) < 0:
                    break
            for j in range(nz):
                if x1[j] >= ub[j] - near * max(1.0, abs(ub[j])):
                    x1[j] = ub[j]
                elif x1[j] <= lb[j] + near * max(1.0, abs(lb[j])):
                    x1[j] = lb[j]
            need = _lsq_need(G, h, lb, ub, x1, e, nz, nr)
            if need <= 1.0:
                break
        if need <= 1.0:
            least = True
            break
        rho *= max(100.0, 10.0 * need)
        if rho > _RHO_MAX:
            break
    info[1] = rho
    info[2] = its
    if not least:
        return NOT_LEAST

    # --- 2. the certificate, in the rows' units -------------------------------------------
    if not kernels.original(x1[:nz], kb, x1[nz:nz], Dinv, scalars, whiten, v0):
        return NO_SOLVE
    for j in range(m):  # at the bounds exactly (the map back from a far centre rounds them)
        if x1[j] <= lb[j]:
            v0[j] = lo[j]
        elif x1[j] >= ub[j]:
            v0[j] = hi[j]
        v0[j] = min(max(v0[j], lo[j]), hi[j])
    eps = 2.220446049250313e-16
    ns = 0
    for i in range(nr):
        r = c[i]
        sc = abs(c[i])
        for j in range(m):
            r += A[i, j] * v0[j]
            sc += abs(A[i, j] * v0[j])
        viol[i] = max(-r, 0.0)
        noise = 8.0 * (m + 1) * eps * sc
        y[i] = viol[i] / (n[i] * n[i]) if viol[i] > noise else 0.0
        e[i] = noise / (n[i] * n[i])  # scratch: how far rounding may move y_i
        if y[i] > 0.0:
            S[ns] = i
            ns += 1
    if ns == 0:
        return NO_CERTIFICATE
    # least-violating in the rows' own units too (the map back from a centre far from the
    # answer can cost the point digits that the canonical test cannot see)
    for j in range(m):
        g, size = 0.0, 0.0
        for w in range(ns):
            i = S[w]
            g += A[i, j] * y[i]
            size += abs(A[i, j]) * y[i]
        # g is minus the gradient of the squared violations
        if _off_kkt(-g, LSQ_RTOL * size, v0[j] <= lo[j], v0[j] >= hi[j]):
            return NOT_LEAST
    met = True  # no row at its boundary beside the violated ones (they would bind the polish)
    for i in range(nr):
        if viol[i] == 0.0:
            r = c[i]
            sc = abs(c[i])
            for j in range(m):
                r += A[i, j] * v0[j]
                sc += abs(A[i, j] * v0[j])
            if r <= 1e-9 * sc:
                met = False
    if met:
        _exact_violations(A, c, n, lo, hi, v0, S, ns, viol, K, t, asz, keep)
        for w in range(ns):
            y[S[w]] = viol[S[w]] / (n[S[w]] * n[S[w]])
    # a row with a negligible share of the combination's terms only spoils it (y = 5e-20 on a
    # met row beside 6.5 on a violated void row points a column to its unbounded side)
    total = 0.0
    for w in range(ns):
        i = S[w]
        sc = abs(c[i])
        for j in range(m):
            sc += abs(A[i, j] * v0[j])
        c2[w] = y[i] * sc  # scratch: the row's share
        total += c2[w]
    kept = 0
    for w in range(ns):
        i = S[w]
        if c2[w] >= 1e-12 * total:
            S[kept] = i
            kept += 1
        else:
            y[i] = 0.0
    ns = kept
    margin = _farkas(A, c, lo, hi, y, 1e-9)
    # columns the combination must leave at zero: no bound on its side, or within what the
    # rounding of the violations may move it (a violation of 8e-13 known to 2e-14, beside
    # violations of 2, leaves the sign of a column's combination to rounding)
    nzc = 0
    for j in range(m):
        aj, sj, dj = 0.0, 0.0, 0.0
        for w in range(ns):
            i = S[w]
            aj += A[i, j] * y[i]
            sj += abs(A[i, j]) * y[i]
            dj += abs(A[i, j]) * e[i]
        a[j], asz[j] = aj, sj
        if (
            (aj > 0.0 and not math.isfinite(hi[j]))
            or (aj < 0.0 and not math.isfinite(lo[j]))
            or (aj != 0.0 and abs(aj) <= 1e-6 * sj + dj)
        ):
            Z[nzc] = j
            nzc += 1
    if nzc > 0:
        # w = y n on S, minus its part that moves the columns Z: w - N^T (N N^T)^+ N w, with
        # N = (A[S][:, Z] / n[S])^T
        Nm = N[: nzc * ns].reshape((nzc, ns))
        for zc in range(nzc):
            for w in range(ns):
                i = S[w]
                Nm[zc, w] = A[i, Z[zc]] / n[i]
        Km = K[: nzc * nzc].reshape((nzc, nzc))
        for z1 in range(nzc):
            for z2 in range(nzc):
                kk = 0.0
                for w in range(ns):
                    kk += Nm[z1, w] * Nm[z2, w]
                Km[z1, z2] = kk
        kernels._cholesky_skip(Km, nzc, keep)
        for w in range(ns):
            c2[w] = y[S[w]] * n[S[w]]  # scratch: the projected multipliers
        # twice: the second pass removes what rounding left of the first
        for _ in range(2):
            for z1 in range(nzc):
                tt = 0.0
                for w in range(ns):
                    tt += Nm[z1, w] * c2[w]
                t[z1] = tt if keep[z1] else 0.0
            kernels._cho_solve(Km, nzc, t)
            for w in range(ns):
                ww = c2[w]
                for zc in range(nzc):
                    ww -= Nm[zc, w] * t[zc]
                c2[w] = ww
        # any y >= 0 is a candidate (the margin decides): a rounding-sized negative left by
        # the projection (a violated void row beside a met row) is taken as zero
        for i in range(nr):
            e[i] = 0.0  # scratch: yp
        for w in range(ns):
            e[S[w]] = max(c2[w], 0.0) / n[S[w]]
        margin = max(margin, _farkas(A, c, lo, hi, e, 1e-9))
    info[0] = margin
    if not margin > LV_RTOL:
        return NO_CERTIFICATE

    # --- 3. the answer: the optimum of the QP with each row relaxed by its violation -------
    for i in range(nr):
        c2[i] = c[i] + viol[i]
    count = kernels.certify_into(k, A, c2, v0, kc, dims, v, act, cfs, cins)
    no_aux = np.empty((nr, 0))
    if count >= 0:
        # least-violating only if its relaxed rows hold to rounding: FEAS_RTOL of the terms
        # at a far input is no test (at u ~ 3e8 it is 12 in terms of 1.2e10, and a relaxed row
        # missed by 2.7 made the answer 3e-3 above the least violation)
        if not kernels.rows_hold(A, no_aux, c2, v, ROUND_RTOL):
            return NOT_CERTIFIED
        return count
    # a degenerate relaxed optimum (more relaxed rows than inputs: the polish cannot pick their
    # multipliers): the priced QP's own row multipliers y1 are the relaxed QP's at x1, and its
    # stationarity, each entry against its own terms, certifies that optimum
    for i in range(nr):
        if not y1[i] >= 0.0:
            return NOT_CERTIFIED
    for j in range(nz):
        g, size = q[j], abs(q[j])
        for jl in range(nz):
            g += H[j, jl] * x1[jl]
            size += abs(H[j, jl] * x1[jl])
        for i in range(nr):
            g += G[i, j] * y1[i]
            size += abs(G[i, j]) * y1[i]
        if _off_kkt(g, LSQ_RTOL * size, x1[j] <= lb[j], x1[j] >= ub[j]):
            return NOT_CERTIFIED
    if not kernels.rows_hold(A, no_aux, c2, v0, ROUND_RTOL):  # the relaxed rows, at v0
        return NOT_CERTIFIED
    count = 0
    for i in range(nr):
        if y1[i] > 0.0:
            act[count] = i
            count += 1
    for side in range(2):  # a fixed input (lb == ub) is listed once, at its lower bound
        for j in range(m):
            if (side == 0 and x1[j] <= lb[j]) or (side == 1 and x1[j] >= ub[j] > lb[j]):
                act[count] = nr + side * m + j
                count += 1
    for j in range(m):
        v[j] = v0[j]
    return count


def _sources() -> list[str]:
    from . import verify
    from .backends import goldfarb_idnani as gi

    # verify: ROUND_RTOL is frozen into the compiled code
    return [__file__, kernels.__file__, gi.__file__, verify.__file__]


_jitcache.guard([infeasible_step, _exact_violations], _sources())
