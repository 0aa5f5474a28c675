"""The compiled per-step arithmetic of the QP pipeline: canonical fill and fast certificate.

A filter's QP is small (a few inputs, tens of rows), so the same arithmetic written as numpy
calls is dominated by the cost of each call on arrays of a few entries: tens of calls per
step, several times the native solve. Written as loops and compiled with numba (cached on
disk, so a process pays the compilation once per installation), the step's

- :func:`fill`: the canonical QP of one step (the transformation is documented in
  :mod:`cbfkit.qp.canonical`),
- :func:`original`: a canonical answer back in the rows' units, and
- :func:`certify_fast`: the exact polish of a candidate on its active set and the KKT check
  (the certificate is documented in :mod:`cbfkit.qp.verify`), and :func:`certify_canonical`,
  both in one call,

cost less than the native solve. The rare steps whose candidate is not clean (degenerate
active sets, a wrong set to repair, infeasibility) go on to the general iteration in numpy.

Data are passed packed, because numba's dispatch costs per argument: each filter's fixed data
are one float vector laid out by :func:`pack`, the step's outputs one float workspace whose
named views (:func:`views`) the Python side reads. The order of the fields is the one of
:data:`CANON_CONST`, :data:`CANON_WORK` and :data:`KKT_CONST`, unpacked in the same order at
the top of each kernel.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import numba
import numpy as np

__all__ = [
    "CANON_CONST",
    "CANON_WORK",
    "KKT_CONST",
    "NONFINITE",
    "NOT_CLEAN",
    "NOT_HELD",
    "all_finite",
    "certify_canonical",
    "certify_fast",
    "certify_into",
    "certify_scratch",
    "certify_step",
    "fill",
    "offsets",
    "original",
    "pack",
    "rows_hold",
    "views",
]

Sizes = Callable[[int, int, int], int]

#: Fixed data of the canonical fill, in order: name -> size from (m, nr, na).
CANON_CONST: dict[str, Sizes] = {
    "lb": lambda m, nr, na: m,
    "ub": lambda m, nr, na: m,
    "D": lambda m, nr, na: m,
    "Dinv": lambda m, nr, na: m,
    "P": lambda m, nr, na: m * m,
    "E": lambda m, nr, na: nr * na,
    "weighted": lambda m, nr, na: na,  # 1.0 for a weighted column, 0.0 for a linear one
    "sqrtW": lambda m, nr, na: na,
    "first": lambda m, nr, na: na,  # the row that sets a linear column's scale
    "first_coef": lambda m, nr, na: na,
    "cost": lambda m, nr, na: na,
    "lower": lambda m, nr, na: na,
    "row_has_aux": lambda m, nr, na: nr,  # 1.0 where a column enters the row
    "flags": lambda m, nr, na: 2,  # has_bounds, whiten
}

#: Outputs of the canonical fill, in order (``G`` is (nr, m + na), row-major). ``ub, h`` and
#: ``lb, none`` are adjacent: ``[ub; h]`` and ``[lb; -inf]`` are the stacked bounds of solvers
#: that take the box and the rows as one constraint vector (DAQP), without a copy.
CANON_WORK: dict[str, Sizes] = {
    "q": lambda m, nr, na: m + na,
    "G": lambda m, nr, na: nr * (m + na),
    "ub": lambda m, nr, na: m + na,
    "h": lambda m, nr, na: nr,
    "lb": lambda m, nr, na: m + na,
    "none": lambda m, nr, na: nr,  # -inf: the rows' lower bounds
    "kb": lambda m, nr, na: m,
    "n": lambda m, nr, na: nr,
    "void": lambda m, nr, na: nr,  # 1.0: a row no variable moves
    "void_bad": lambda m, nr, na: nr,  # 1.0: such a row, violated
    "h_full": lambda m, nr, na: nr,
    "cs": lambda m, nr, na: na,
    "scalars": lambda m, nr, na: 2,  # s, capped (1.0 when a row was capped)
}

#: Fixed data of the certificate (variables ``v = (u, a)``, ``nv = m + na``), in order.
KKT_CONST: dict[str, Sizes] = {
    "Q": lambda m, nr, na: (m + na) ** 2,
    "S": lambda m, nr, na: m + na,
    "cost": lambda m, nr, na: na,
    "lo": lambda m, nr, na: m + na,
    "hi": lambda m, nr, na: m + na,
    "E": lambda m, nr, na: nr * na,
    "tols": lambda m, nr, na: 3,  # ACTIVE_RTOL, FEAS_RTOL, DUAL_RTOL
}

#: Failure codes of :func:`certify_fast` (a certified answer returns its count, >= 0), and of
#: :func:`certify_step` (NOT_HELD: certified, but a row misses zero by more than rounding).
NONFINITE, NOT_CLEAN, NOT_HELD = -1, -2, -3


def pack(
    fields: Mapping[str, Sizes], m: int, nr: int, na: int, values: Mapping[str, object]
) -> np.ndarray:
    """One float vector holding ``values`` in the order of ``fields`` (each raveled)."""
    parts = []
    for name, size in fields.items():
        a = np.asarray(values[name], dtype=np.float64).ravel()
        if a.size != size(m, nr, na):
            raise ValueError(f"{name}: {a.size} entries, expected {size(m, nr, na)}")
        parts.append(a)
    return np.concatenate(parts) if parts else np.zeros(0)


def offsets(fields: Mapping[str, Sizes], m: int, nr: int, na: int) -> dict[str, int]:
    """Where each field of ``fields`` starts in its packed vector."""
    out, o = {}, 0
    for name, size in fields.items():
        out[name] = o
        o += size(m, nr, na)
    return out


def views(
    buf: np.ndarray, fields: Mapping[str, Sizes], m: int, nr: int, na: int
) -> dict[str, np.ndarray]:
    """Named views into ``buf`` laid out as ``fields`` (1-D each)."""
    start = offsets(fields, m, nr, na)
    return {name: buf[start[name] : start[name] + f(m, nr, na)] for name, f in fields.items()}


_jit = numba.njit(cache=True, nogil=True)


@_jit
def fill(
    k: np.ndarray,
    A: np.ndarray,
    c: np.ndarray,
    cf: np.ndarray,
    dims: np.ndarray,
    cap: float,
    work: np.ndarray,
) -> int:
    """The canonical QP of the step ``(k, A, c)`` into ``work`` (:data:`CANON_WORK`).

    Returns:
        Flags: ``1`` when a row no variable moves is violated (the step is infeasible), ``2``
        when a row far on the safe side was capped at ``cap``.
    """
    m, nr, na = dims[0], dims[1], dims[2]
    nz = m + na
    o = 0
    lb = cf[o : o + m]
    o += m
    ub = cf[o : o + m]
    o += m
    D = cf[o : o + m]
    o += m
    Dinv = cf[o : o + m]
    o += m
    P = cf[o : o + m * m].reshape((m, m))
    o += m * m
    E = cf[o : o + nr * na].reshape((nr, na))
    o += nr * na
    weighted = cf[o : o + na]
    o += na
    sqrtW = cf[o : o + na]
    o += na
    first = cf[o : o + na]
    o += na
    first_coef = cf[o : o + na]
    o += na
    cost = cf[o : o + na]
    o += na
    lower = cf[o : o + na]
    o += na
    row_has_aux = cf[o : o + nr]
    o += nr
    has_bounds = cf[o] != 0.0
    whiten = cf[o + 1] != 0.0

    o = 0
    q = work[o : o + nz]
    o += nz
    G = work[o : o + nr * nz].reshape((nr, nz))
    o += nr * nz
    zub = work[o : o + nz]
    o += nz
    h = work[o : o + nr]
    o += nr
    zlb = work[o : o + nz]
    o += nz + nr
    kb = work[o : o + m]
    o += m
    n = work[o : o + nr]
    o += nr
    void = work[o : o + nr]
    o += nr
    void_bad = work[o : o + nr]
    o += nr
    h_full = work[o : o + nr]
    o += nr
    cs = work[o : o + na]
    o += na
    scalars = work[o : o + 2]

    for j in range(m):
        kj = k[j]
        if has_bounds:
            kj = min(max(kj, lb[j]), ub[j])
        kb[j] = kj
    # row norms in whitened coordinates and signed distances of kb [row units / norm]
    smax = 0.0
    for i in range(nr):
        nn = 0.0
        d = c[i]
        for j in range(m):
            a = A[i, j]
            ad = a * Dinv[j] if whiten else a
            nn += ad * ad
            d += a * kb[j]
        nn = math.sqrt(nn)
        vd = 0.0
        if nn == 0.0:
            nn = 1.0
            if row_has_aux[i] == 0.0:
                vd = 1.0
                d = min(d, 0.0)
        void[i] = vd
        void_bad[i] = 1.0 if (vd == 1.0 and d < 0.0) else 0.0
        n[i] = nn
        d /= nn
        if -d > smax:
            smax = -d
        # void rows enter the QP as 0 <= 0 (their violation is fixed, whatever the input)
        h[i] = 0.0 if vd == 1.0 else d
    s = smax
    if has_bounds and not s > 0.0:
        pull = 0.0
        width = -1.0
        for j in range(m):
            dk = k[j] - kb[j]
            if whiten:
                dk *= D[j]
            pull = max(pull, abs(dk))
            wj = (ub[j] - lb[j]) * D[j]
            if math.isfinite(wj) and wj > width:
                width = wj
        s = min(pull, width) if width >= 0.0 else pull
    if not (s > 0.0 and math.isfinite(s)):
        s = 1.0
    inv_s = 1.0 / s
    for i in range(nr):
        ni = n[i]
        for j in range(m):
            if void[i] == 1.0:
                G[i, j] = 0.0
            else:
                a = A[i, j] * Dinv[j] if whiten else A[i, j]
                G[i, j] = -a / ni
        h[i] *= inv_s
    for j in range(m):
        if has_bounds:
            dj = D[j] if whiten else 1.0
            zlb[j] = (lb[j] - kb[j]) * dj * inv_s
            zub[j] = (ub[j] - kb[j]) * dj * inv_s
            # the nominal's pull: q_u = (2/s) D^-1 P (kb - k)
            t = 0.0
            for jl in range(m):
                t += P[j, jl] * (kb[jl] - k[jl])
            q[j] = 2.0 * inv_s * Dinv[j] * t
        else:
            zlb[j] = -np.inf
            zub[j] = np.inf
            q[j] = 0.0
    for jj in range(na):
        if weighted[jj] != 0.0:
            csj = 1.0 / sqrtW[jj]
        else:
            csj = n[int(first[jj])] / first_coef[jj]
        cs[jj] = csj
        for i in range(nr):
            G[i, m + jj] = -(E[i, jj] * csj) / n[i]
        q[m + jj] = cost[jj] * csj * inv_s
        zlb[m + jj] = lower[jj] / (s * csj)
        zub[m + jj] = np.inf
    capped = 0.0
    for i in range(nr):
        if h[i] > cap:
            capped = 1.0
    if capped != 0.0:
        for i in range(nr):
            h_full[i] = h[i]
            h[i] = min(h[i], cap)
    scalars[0] = s
    scalars[1] = capped
    bad = 0
    for i in range(nr):
        if void_bad[i] != 0.0:
            bad = 1
    return bad + (2 if capped != 0.0 else 0)


@_jit
def original(
    z: np.ndarray,
    kb: np.ndarray,
    cs: np.ndarray,
    Dinv: np.ndarray,
    scalars: np.ndarray,
    whiten: bool,
    v: np.ndarray,
) -> bool:
    """``v = (u, a)`` in the rows' units from the canonical ``z`` (``scalars[0]`` the scale
    ``s`` of :data:`CANON_WORK`); False if not finite."""
    m, na = kb.shape[0], cs.shape[0]
    s = scalars[0]
    fin = True
    for j in range(m):
        zj = z[j] * s
        if whiten:
            zj *= Dinv[j]
        v[j] = zj + kb[j]
        fin = fin and math.isfinite(v[j])
    for jj in range(na):
        v[m + jj] = z[m + jj] * (s * cs[jj])
        fin = fin and math.isfinite(v[m + jj])
    return fin


@_jit
def _cholesky(A: np.ndarray, n: int) -> bool:
    """Lower Cholesky factor of ``A[:n, :n]`` in place; False unless clearly positive
    definite (a pivot below 1e-13 of its diagonal entry: the caller's general path decides)."""
    for j in range(n):
        s = A[j, j]
        for t in range(j):
            s -= A[j, t] * A[j, t]
        if not s > 1e-13 * abs(A[j, j]):
            return False
        d = math.sqrt(s)
        A[j, j] = d
        for i in range(j + 1, n):
            t2 = A[i, j]
            for t in range(j):
                t2 -= A[i, t] * A[j, t]
            A[i, j] = t2 / d
    return True


@_jit
def _cholesky_skip(A: np.ndarray, n: int, keep: np.ndarray) -> None:
    """Lower Cholesky factor of ``A[:n, :n]`` in place, skipping each pivot that depends on the
    earlier ones (below 1e-10 of its diagonal entry): its row and column of the factor become
    those of the identity and ``keep[j]`` is False. A system solved with it gives 0 for the
    skipped unknowns when their right-hand side is 0 (the dependent rows' multipliers)."""
    for j in range(n):
        s = A[j, j]
        for t in range(j):
            s -= A[j, t] * A[j, t]
        if not s > 1e-10 * abs(A[j, j]):
            keep[j] = False
            for t in range(j):
                A[j, t] = 0.0
            for i in range(j + 1, n):
                A[i, j] = 0.0
            A[j, j] = 1.0
            continue
        keep[j] = True
        d = math.sqrt(s)
        A[j, j] = d
        for i in range(j + 1, n):
            t2 = A[i, j]
            for t in range(j):
                t2 -= A[i, t] * A[j, t]
            A[i, j] = t2 / d


@_jit
def _cho_solve(L: np.ndarray, n: int, b: np.ndarray) -> None:
    """Solve ``L L^T x = b`` in place (``L`` from :func:`_cholesky`)."""
    for i in range(n):
        t = b[i]
        for j in range(i):
            t -= L[i, j] * b[j]
        b[i] = t / L[i, i]
    for i in range(n - 1, -1, -1):
        t = b[i]
        for j in range(i + 1, n):
            t -= L[j, i] * b[j]
        b[i] = t / L[i, i]


@_jit
def _solve_on_set(
    M: np.ndarray,
    S: np.ndarray,
    c: np.ndarray,
    F: np.ndarray,
    nf: int,
    W: np.ndarray,
    nw: int,
    QF: np.ndarray,
    g0: np.ndarray,
    start: np.ndarray,
    v: np.ndarray,
    scratch: np.ndarray,
    keep: np.ndarray,
) -> np.ndarray:
    """The KKT solve with rows ``W[:nw]`` as equalities, the free variables ``F[:nf]`` moved
    from ``start`` (``QF``: the Cholesky factor of the whitened reduced Hessian, ``g0`` the
    whitened gradient at ``start``); writes ``v``, returns the rows' multipliers (0 for a row
    that depends on the others, ``keep`` False), a view of ``scratch`` (:func:`_set_scratch`
    floats).

    By orthogonalisation, not by the rows' Gram matrix: the whitened rows are made orthonormal
    (modified Gram-Schmidt, twice), the rows' equations give the step in their span, the
    reduced Newton step in their nullspace (a basis completed from the unit vectors) gives the
    rest, and the multipliers come from the triangular factor. Rows nearly parallel in the
    QP's metric (a weight of 1e6 beside 1e-6 makes two independent rows so) keep the digits
    that the Gram matrix, whose condition is the square of theirs, loses.
    """
    nv = start.shape[0]
    for j in range(nv):
        v[j] = start[j]
    o = 0
    lam = scratch[o : o + nw]
    o += nw
    B = scratch[o : o + nf * nf].reshape((nf, nf))  # orthonormal rows: the rows' span, then Z
    o += nf * nf
    R = scratch[o : o + nw * nw].reshape((nw, nw))
    o += nw * nw
    pos = scratch[o : o + nw]  # where each kept row's vector is in B (-1: dependent)
    o += nw
    d = scratch[o : o + nf]
    o += nf
    gr = scratch[o : o + nf]
    o += nf
    t = scratch[o : o + nf]
    o += nf
    Hf = scratch[o : o + nf * nf].reshape((nf, nf))
    o += nf * nf
    K = scratch[o : o + nf * nf].reshape((nf, nf))
    for w in range(nw):
        lam[w] = 0.0
        pos[w] = -1.0  # rows after the basis is complete depend on the others
        keep[w] = False
        for w2 in range(nw):
            R[w, w2] = 0.0
    # the whitened reduced Hessian L L^T
    for ia in range(nf):
        for ib in range(nf):
            h = 0.0
            for kq in range(min(ia, ib) + 1):
                h += QF[ia, kq] * QF[ib, kq]
            Hf[ia, ib] = h
    # orthonormal basis of the rows' span (R: the rows' coordinates in it), then of the rest
    nb = 0
    nspan = 0
    for w in range(nw + nf):
        for ia in range(nf):
            if w < nw:
                B[nb, ia] = M[W[w], F[ia]] * S[F[ia]]
            else:
                B[nb, ia] = 1.0 if ia == w - nw else 0.0
        norm0 = 0.0
        for ia in range(nf):
            norm0 += B[nb, ia] * B[nb, ia]
        norm0 = math.sqrt(norm0)
        for _pass in range(2):  # twice: orthogonal to rounding
            for b in range(nb):
                dot = 0.0
                for ia in range(nf):
                    dot += B[b, ia] * B[nb, ia]
                if w < nw and b < nspan:
                    R[b, w] += dot
                for ia in range(nf):
                    B[nb, ia] -= dot * B[b, ia]
        norm = 0.0
        for ia in range(nf):
            norm += B[nb, ia] * B[nb, ia]
        norm = math.sqrt(norm)
        independent = norm0 > 0.0 and norm > 1e-10 * norm0
        if w < nw:
            keep[w] = independent
            pos[w] = nb if independent else -1.0
        if not independent:
            continue
        for ia in range(nf):
            B[nb, ia] /= norm
        if w < nw:
            R[nb, w] = norm
        nb += 1
        if w < nw:
            nspan = nb
        if nb == nf:
            break
    # the step in the rows' span: the kept rows' equations, lower triangular in that basis
    for ia in range(nf):
        d[ia] = 0.0
    for w in range(nw):
        if pos[w] < 0.0:
            continue
        b = int(pos[w])
        i = W[w]
        rw = -c[i]
        for j in range(nv):
            rw -= M[i, j] * start[j]
        for b2 in range(b):
            rw -= R[b2, w] * t[b2]
        t[b] = rw / R[b, w]
    for b in range(nspan):
        for ia in range(nf):
            d[ia] += t[b] * B[b, ia]
    # the reduced Newton step in the nullspace: Z^T H Z t = -Z^T (g0 + H d)
    nz = nb - nspan
    for ia in range(nf):
        g = g0[ia]
        for ib in range(nf):
            g += Hf[ia, ib] * d[ib]
        gr[ia] = g
    if nz > 0:
        for a in range(nz):
            tz = 0.0
            for ia in range(nf):
                tz += B[nspan + a, ia] * gr[ia]
            t[a] = -tz
            for b in range(nz):
                kk = 0.0
                for ia in range(nf):
                    hz = 0.0
                    for ib in range(nf):
                        hz += Hf[ia, ib] * B[nspan + b, ib]
                    kk += B[nspan + a, ia] * hz
                K[a, b] = kk
        if _cholesky(K, nz):
            _cho_solve(K, nz, t)
            for a in range(nz):
                for ia in range(nf):
                    d[ia] += t[a] * B[nspan + a, ia]
    # the multipliers: H d + g0 = Mw^T lam, i.e. R lam = B_span (H d + g0), back substitution
    for ia in range(nf):
        g = g0[ia]
        for ib in range(nf):
            g += Hf[ia, ib] * d[ib]
        gr[ia] = g
    for w in range(nw - 1, -1, -1):
        if pos[w] < 0.0:
            continue
        b = int(pos[w])
        beta = 0.0
        for ia in range(nf):
            beta += B[b, ia] * gr[ia]
        for w2 in range(w + 1, nw):
            if pos[w2] >= 0.0:
                beta -= R[b, w2] * lam[w2]
        lam[w] = beta / R[b, w]
    for ia in range(nf):
        ja = F[ia]
        v[ja] += S[ja] * d[ia]
    return lam


def _set_scratch(nr: int, nv: int) -> int:
    """Floats :func:`_solve_on_set` uses for ``nr`` rows and ``nv`` variables."""
    return 2 * nr + nr * nr + 3 * nv * nv + 3 * nv


def certify_scratch(nr: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """The float and integer scratch of :func:`certify_into` for ``nr`` rows, ``nv`` variables."""
    return (
        np.empty(2 * nr * nv + 4 * nv * nv + nr * nr + 8 * nv + 6 * nr + 8),
        np.empty(2 * nr + 2 * nv, dtype=np.int64),
    )


@_jit
def certify_fast(
    k: np.ndarray,
    A: np.ndarray,
    c: np.ndarray,
    v0: np.ndarray,
    kc: np.ndarray,
    dims: np.ndarray,
    v: np.ndarray,
    act: np.ndarray,
) -> int:
    """The exact optimum on the active set of the candidate ``v0``, if it is a KKT point.

    Writes the optimum into ``v`` and the active constraints, sorted, into ``act[:count]``:
    ``i < nr`` for row i, ``nr + j`` for input j at its lower bound, ``nr + m + j`` at its upper
    bound (the encoding of :attr:`cbfkit.qp.result.QPResult.active`; auxiliary columns at a
    bound are not listed).

    Returns:
        ``count >= 0`` when certified; :data:`NONFINITE` (``v0`` not finite) or
        :data:`NOT_CLEAN` (a singular or ill-conditioned system, a wrong active set, or a check
        that failed: the general iteration of :class:`cbfkit.qp.verify.KKT` decides).
    """
    nr, nv = dims[1], dims[0] + dims[2]
    fs = np.empty(2 * nr * nv + 4 * nv * nv + nr * nr + 8 * nv + 6 * nr + 8)
    ins = np.empty(2 * nr + 2 * nv, dtype=np.int64)
    return certify_into(k, A, c, v0, kc, dims, v, act, fs, ins)


@_jit
def certify_into(
    k: np.ndarray,
    A: np.ndarray,
    c: np.ndarray,
    v0: np.ndarray,
    kc: np.ndarray,
    dims: np.ndarray,
    v: np.ndarray,
    act: np.ndarray,
    fs: np.ndarray,
    ins: np.ndarray,
) -> int:
    """:func:`certify_fast` with the caller's scratch (:func:`certify_scratch`)."""
    m, nr, na = dims[0], dims[1], dims[2]
    nv = m + na
    o = 0
    Q = kc[o : o + nv * nv].reshape((nv, nv))
    o += nv * nv
    S = kc[o : o + nv]
    o += nv
    cost = kc[o : o + na]
    o += na
    lo = kc[o : o + nv]
    o += nv
    hi = kc[o : o + nv]
    o += nv
    E = kc[o : o + nr * na].reshape((nr, na))
    o += nr * na
    active_rtol, feas_rtol, dual_rtol = kc[o], kc[o + 1], kc[o + 2]

    for j in range(nv):
        if not math.isfinite(v0[j]):
            return NONFINITE
    # one float and one integer scratch for every array below (allocations cost more than
    # the arithmetic at these sizes)
    fo = 0
    # M = [A E]; f = (-2 P k, cost)
    M = fs[fo : fo + nr * nv].reshape((nr, nv))
    fo += nr * nv
    for i in range(nr):
        for j in range(m):
            M[i, j] = A[i, j]
        for jj in range(na):
            M[i, m + jj] = E[i, jj]
    f = fs[fo : fo + nv]
    fo += nv
    for j in range(m):
        t = 0.0
        for jl in range(m):
            t -= Q[j, jl] * k[jl]
        f[j] = t
    for jj in range(na):
        f[m + jj] = cost[jj]
    # the candidate's active set
    for j in range(nv):
        v[j] = min(max(v0[j], lo[j]), hi[j])
    nw = 0
    W = ins[0:nr]
    for i in range(nr):
        r = c[i]
        sc = abs(c[i])
        for j in range(nv):
            t = M[i, j] * v[j]
            r += t
            sc += abs(M[i, j]) * abs(v[j])
        if r <= active_rtol * sc:
            W[nw] = i
            nw += 1
    # the solve on that set starts from the projected nominal (auxiliary columns from 0), not
    # from the candidate: the answer is then a function of the step and the set alone, the
    # same whatever state the backend was in, with the correction's digits kept
    nf = 0
    F = ins[nr : nr + nv]
    at = ins[nr + nv : nr + 2 * nv]  # 1: at the lower bound, 2: at the upper bound
    at[:] = 0
    keep = ins[nr + 2 * nv : 2 * nr + 2 * nv].view(np.bool_)
    for j in range(nv):
        vs = max(active_rtol * abs(v[j]), 1e-300)
        if v[j] - lo[j] <= vs:
            at[j] = 1
            v[j] = lo[j]
        elif hi[j] - v[j] <= vs:
            at[j] = 2
            v[j] = hi[j]
        else:
            F[nf] = j
            nf += 1
            v[j] = min(max(k[j] if j < m else 0.0, lo[j]), hi[j])
    # whitened reduced Hessian (unit diagonal) and its Cholesky factor
    QF = fs[fo : fo + nf * nf].reshape((nf, nf))
    fo += nf * nf
    for ia in range(nf):
        for ib in range(nf):
            QF[ia, ib] = S[F[ia]] * Q[F[ia], F[ib]] * S[F[ib]]
    if not _cholesky(QF, nf):
        return NOT_CLEAN
    g0 = fs[fo : fo + nf]
    fo += nf
    for ia in range(nf):
        ja = F[ia]
        t = f[ja]
        for j in range(nv):
            t += Q[ja, j] * v[j]
        g0[ia] = t * S[ja]
    start = fs[fo : fo + nv]
    fo += nv
    start[:] = v
    r = fs[fo : fo + nr]
    fo += nr
    sc = fs[fo : fo + nr]
    fo += nr
    g = fs[fo : fo + nv]
    fo += nv
    scratch = fs[fo:]
    # the exact solve on W; a row with a negative multiplier at a degenerate point (more
    # active rows than the point needs) is dropped and the solve repeated, at most nw times
    for _rep in range(nw + 1):
        lam = _solve_on_set(M, S, c, F, nf, W, nw, QF, g0, start, v, scratch, keep)
        for ia in range(nf):
            ja = F[ia]
            if not math.isfinite(v[ja]) or v[ja] < lo[ja] or v[ja] > hi[ja]:
                return NOT_CLEAN
        # feasibility in the rows' units, each row against its own terms
        for i in range(nr):
            ri = c[i]
            si = abs(c[i])
            for j in range(nv):
                t = M[i, j] * v[j]
                ri += t
                si += abs(t)
            r[i] = ri
            sc[i] = si
            if ri / max(si, 1e-300) < -feas_rtol:
                return NOT_CLEAN
        # multipliers, in whitened gradient units
        gs = 0.0
        for j in range(nv):
            t = 0.0
            for jl in range(nv):
                t += Q[j, jl] * v[jl]
            gs = max(gs, abs(S[j] * t), abs(S[j] * f[j]))
            g[j] = t + f[j]
        tol = dual_rtol * max(gs, 1e-300)
        worst, wi = -tol, -1
        for w in range(nw):
            i = W[w]
            nm = 0.0
            for j in range(nv):
                nm = max(nm, abs(M[i, j] * S[j]))
            if lam[w] * nm < worst:
                worst, wi = lam[w] * nm, w
        if wi >= 0:
            if nw == 1:
                return NOT_CLEAN
            for w in range(wi, nw - 1):
                W[w] = W[w + 1]
            nw -= 1
            continue
        for w in range(nw):
            i = W[w]
            for j in range(nv):
                g[j] -= M[i, j] * lam[w]
            if r[i] - 1e-9 * sc[i] > 0.0:
                return NOT_CLEAN  # an imposed row left its boundary: the solve was not exact
        for j in range(nv):
            gj = g[j] * S[j]
            if at[j] == 1 and gj < -tol:
                return NOT_CLEAN
            if at[j] == 2 and -gj < -tol:
                return NOT_CLEAN
        count = 0
        for w in range(nw):
            act[count] = W[w]
            count += 1
        for side in range(1, 3):
            for j in range(m):
                if at[j] == side:
                    act[count] = nr + (side - 1) * m + j
                    count += 1
        return count
    return NOT_CLEAN


@_jit
def all_finite(z: np.ndarray) -> bool:
    """Whether every entry of the 1-D ``z`` is finite."""
    for j in range(z.shape[0]):
        if not math.isfinite(z[j]):
            return False
    return True


@_jit
def certify_canonical(
    z: np.ndarray,
    kb: np.ndarray,
    cs: np.ndarray,
    Dinv: np.ndarray,
    scalars: np.ndarray,
    whiten: bool,
    k: np.ndarray,
    A: np.ndarray,
    c: np.ndarray,
    kc: np.ndarray,
    dims: np.ndarray,
    v: np.ndarray,
    act: np.ndarray,
) -> int:
    """:func:`original` then :func:`certify_fast`: a canonical answer ``z`` certified in the
    rows' units in one call (the same return codes as :func:`certify_fast`)."""
    v0 = np.empty(v.shape[0])
    if not original(z, kb, cs, Dinv, scalars, whiten, v0):
        return NONFINITE
    return certify_fast(k, A, c, v0, kc, dims, v, act)


@_jit
def rows_hold(A: np.ndarray, E: np.ndarray, c: np.ndarray, v: np.ndarray, rtol: float) -> bool:
    """Whether every row ``A_i u + E_i a + c_i`` (``v = (u, a)``) is ``>= -rtol`` times its
    own terms ``|c_i| + sum_j |M_ij v_j|``."""
    nr, m = A.shape
    na = E.shape[1]
    for i in range(nr):
        r = c[i]
        sc = abs(c[i])
        for j in range(m):
            t = A[i, j] * v[j]
            r += t
            sc += abs(t)
        for j in range(na):
            t = E[i, j] * v[m + j]
            r += t
            sc += abs(t)
        if r < -rtol * sc:
            return False
    return True


@_jit
def certify_step(
    z: np.ndarray,
    kb: np.ndarray,
    cs: np.ndarray,
    Dinv: np.ndarray,
    scalars: np.ndarray,
    whiten: bool,
    k: np.ndarray,
    A: np.ndarray,
    c: np.ndarray,
    kc: np.ndarray,
    dims: np.ndarray,
    E: np.ndarray,
    round_rtol: float,
    v: np.ndarray,
    act: np.ndarray,
    fs: np.ndarray,
    ins: np.ndarray,
) -> int:
    """:func:`certify_canonical`, then every row checked to ``round_rtol`` of its terms at the
    certified optimum (:func:`rows_hold`): the whole verification of a FILTERED step, with the
    caller's scratch (``fs``: ``nv`` floats more than :func:`certify_scratch`'s)."""
    nv = v.shape[0]
    v0 = fs[:nv]
    if not original(z, kb, cs, Dinv, scalars, whiten, v0):
        return NONFINITE
    count = certify_into(k, A, c, v0, kc, dims, v, act, fs[nv:], ins)
    if count >= 0 and not rows_hold(A, E, c, v, round_rtol):
        return NOT_HELD
    return count
