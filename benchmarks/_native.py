"""Bare native solvers: the anchor of the backend overhead (target: within 1.5x).

Each ``bare(name, H, qps, options)`` builds the solver's own persistent object once, the way a
user writing directly against that solver's Python API would, with the *same settings* as
cbfkit's backend (``Backend.options``), and returns ``(step, pool)``: ``step(*pool[i])`` updates
the object with QP ``i`` and solves it, returning ``z``. Everything that only rearranges the
data into the solver's own layout (stacked bounds, CSC values, infinities clipped) is done
once, outside the timed call, so the bare figure is update + solve and nothing else.

The canonical QP (:mod:`cbfkit.qp.backends`): ``min 0.5 z'Hz + q'z  s.t.  G z <= h,
lb <= z <= ub``; ``qps`` is a list of ``(q, G, h, lb, ub)``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

QP = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
Bare = tuple[Callable[..., np.ndarray], list[tuple[Any, ...]]]

_OSQP_INF = 1e30


def _upper_csc(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The dense upper triangle of H in CSC (explicit zeros kept): (data, indices, indptr)."""
    nz = H.shape[0]
    rows = [np.arange(j + 1) for j in range(nz)]
    data = np.concatenate([H[r, j] for j, r in enumerate(rows)])
    ind = np.concatenate(rows).astype(np.int64)
    ptr = np.concatenate([[0], np.cumsum([r.size for r in rows])]).astype(np.int64)
    return data, ind, ptr


def bare_daqp(H: np.ndarray, qps: Sequence[QP], options: Mapping[str, Any]) -> Bare:
    import daqp

    nz, nc = H.shape[0], qps[0][1].shape[0]
    pool = []
    for q, G, h, lb, ub in qps:
        bu = np.concatenate([ub, h])
        bl = np.concatenate([lb, np.full(nc, -np.inf)])
        pool.append((q, G, bu, bl))
    model = daqp.Model()
    model.settings = dict(options)
    q, G, bu, bl = pool[0]
    model.setup(np.array(H), q, G, bu, bl, np.zeros(nz + nc, dtype=np.intc))
    model.solve()

    def step(q: np.ndarray, G: np.ndarray, bu: np.ndarray, bl: np.ndarray) -> np.ndarray:
        model.update(f=q, A=G, bupper=bu, blower=bl)
        return model.solve()[0]

    return step, pool


def _osqp_data(H: np.ndarray, qps: Sequence[QP]) -> tuple[Any, Any, list[tuple[Any, ...]]]:
    from scipy import sparse

    nz, nc = H.shape[0], qps[0][1].shape[0]
    Pd, Pi, Pp = _upper_csc(H)
    P = sparse.csc_matrix((Pd, Pi, Pp), shape=(nz, nz))
    per = nc + 1
    Ai = np.concatenate([np.concatenate([np.arange(nc), [nc + j]]) for j in range(nz)])
    Ap = np.arange(nz + 1) * per
    pool = []
    for q, G, h, lb, ub in qps:
        Ax = np.ones((nz, per))
        Ax[:, :nc] = G.T
        lo = np.concatenate([np.full(nc, -_OSQP_INF), np.maximum(lb, -_OSQP_INF)])
        up = np.concatenate([np.minimum(h, _OSQP_INF), np.minimum(ub, _OSQP_INF)])
        pool.append((q.copy(), lo, up, Ax.ravel()))
    A = sparse.csc_matrix((pool[0][3].copy(), Ai, Ap), shape=(nc + nz, nz))
    return P, A, pool


def bare_osqp(H: np.ndarray, qps: Sequence[QP], options: Mapping[str, Any]) -> Bare:
    """OSQP through its public ``update``/``solve`` (``algebra="builtin"``, same settings)."""
    import osqp

    P, A, pool = _osqp_data(H, qps)
    prob = osqp.OSQP(algebra="builtin")
    q, lo, up, _ = pool[0]
    prob.setup(P, q, A, lo, up, **dict(options))
    prob.solve(raise_error=False)

    def step(q: np.ndarray, lo: np.ndarray, up: np.ndarray, Ax: np.ndarray) -> np.ndarray:
        prob.update(q=q, l=lo, u=up, Ax=Ax)
        return prob.solve(raise_error=False).x

    return step, pool


def bare_osqp_pybind(H: np.ndarray, qps: Sequence[QP], options: Mapping[str, Any]) -> Bare:
    """OSQP through the extension object under the wrapper (what cbfkit's backend calls)."""
    import osqp

    P, A, pool = _osqp_data(H, qps)
    prob = osqp.OSQP(algebra="builtin")
    q, lo, up, _ = pool[0]
    prob.setup(P, q, A, lo, up, **dict(options))
    s = prob._solver  # the layer under the public wrapper, as cbfkit's backend uses
    s.solve()

    def step(q: np.ndarray, lo: np.ndarray, up: np.ndarray, Ax: np.ndarray) -> np.ndarray:
        s.update_data_vec(q=q, l=lo, u=up)
        s.update_data_mat(P_x=None, P_i=None, A_x=Ax, A_i=None)
        s.solve()
        return s.solution.x

    return step, pool


def bare_clarabel(H: np.ndarray, qps: Sequence[QP], options: Mapping[str, Any]) -> Bare:
    """Clarabel ``DefaultSolver`` updated in place; only the finite bounds are rows."""
    import clarabel
    from scipy import sparse

    nz, nc = H.shape[0], qps[0][1].shape[0]
    fu = np.isfinite(qps[0][4])
    fl = np.isfinite(qps[0][3])
    Pd, Pi, Pp = _upper_csc(H)
    P = sparse.csc_matrix((Pd, Pi, Pp), shape=(nz, nz))
    rows_u = nc + np.cumsum(fu) - 1
    rows_l = nc + int(fu.sum()) + np.cumsum(fl) - 1
    nrow = nc + int(fu.sum()) + int(fl.sum())
    ind, ptr, sign = [], [0], []
    for j in range(nz):
        col = list(range(nc))
        sg = [0.0] * nc
        if fu[j]:
            col.append(int(rows_u[j]))
            sg.append(1.0)
        if fl[j]:
            col.append(int(rows_l[j]))
            sg.append(-1.0)
        ind += col
        sign.append(sg)
        ptr.append(len(ind))
    pool = []
    for q, G, h, lb, ub in qps:
        vals = []
        for j in range(nz):
            v = list(G[:, j])
            if fu[j]:
                v.append(1.0)
            if fl[j]:
                v.append(-1.0)
            vals += v
        b = np.concatenate([h, ub[fu], -lb[fl]])
        pool.append((q.copy(), np.array(vals), b))
    A = sparse.csc_matrix(
        (pool[0][1].copy(), np.array(ind, dtype=np.int64), np.array(ptr, dtype=np.int64)),
        shape=(nrow, nz),
    )
    settings = clarabel.DefaultSettings()
    for k, v in options.items():
        setattr(settings, k, v)
    q, _, b = pool[0]
    solver = clarabel.DefaultSolver(P, q, A, b, [clarabel.NonnegativeConeT(nrow)], settings)
    solver.solve()

    def step(q: np.ndarray, Ax: np.ndarray, b: np.ndarray) -> np.ndarray:
        solver.update(q=q, A=Ax, b=b)
        return np.array(solver.solve().x)

    return step, pool


def bare_proxqp(H: np.ndarray, qps: Sequence[QP], options: Mapping[str, Any]) -> Bare:
    from proxsuite import proxqp

    nz, nc = H.shape[0], qps[0][1].shape[0]
    qp = proxqp.dense.QP(nz, 0, nc, True)
    for k, v in options.items():
        if k == "initial_guess" and isinstance(v, str):
            v = proxqp.InitialGuess.__members__[v]
        setattr(qp.settings, k, v)
    q, G, h, lb, ub = qps[0]
    qp.init(H, q, None, None, G, np.full(nc, -np.inf), h, lb, ub)
    qp.solve()

    def step(q: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray):
        qp.update(g=q, C=G, u=h, l_box=lb, u_box=ub)
        qp.solve()
        return np.array(qp.results.x)

    return step, [tuple(x) for x in qps]


def bare_piqp(H: np.ndarray, qps: Sequence[QP], options: Mapping[str, Any]) -> Bare:
    import piqp

    s = piqp.DenseSolver()
    for k, v in options.items():
        setattr(s.settings, k, v)
    q, G, h, lb, ub = qps[0]
    s.setup(np.asfortranarray(H), q, None, None, G, None, h, lb, ub)
    s.solve()

    def step(q: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray):
        s.update(c=q, G=G, h_u=h, x_l=lb, x_u=ub)
        s.solve()
        return np.array(s.result.x)

    return step, [tuple(x) for x in qps]


def bare_quadprog(H: np.ndarray, qps: Sequence[QP], options: Mapping[str, Any]) -> Bare:
    """``quadprog.solve_qp`` (no persistent object: Goldfarb-Idnani from scratch each call)."""
    import quadprog

    nz = H.shape[0]
    eye = np.eye(nz)
    pool = []
    for q, G, h, lb, ub in qps:
        fu, fl = np.isfinite(ub), np.isfinite(lb)
        C = np.vstack([-G, eye[fl], -eye[fu]]).T.copy()
        b = np.concatenate([-h, lb[fl], -ub[fu]])
        pool.append((-q, C, b))
    Hc = np.array(H, dtype=float)

    def step(a: np.ndarray, C: np.ndarray, b: np.ndarray) -> np.ndarray:
        return quadprog.solve_qp(Hc, a, C, b, 0)[0]

    return step, pool


def bare_goldfarb_idnani(H: np.ndarray, qps: Sequence[QP], options: Mapping[str, Any]) -> Bare:
    """cbfkit's compiled dual active-set kernel called directly (``J0 = L^-T`` once)."""
    from cbfkit.qp.backends.goldfarb_idnani import gi_solve, workspace

    nz, nc = H.shape[0], qps[0][1].shape[0]
    J0 = np.ascontiguousarray(np.linalg.inv(np.linalg.cholesky(H)).T)
    fs, iw = workspace(nz, nc)
    y = np.empty(nc)
    limit = int(options.get("max_iter", 0)) or 5 * (nc + 2 * nz) + 10

    def step(q: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray):
        z = np.empty(nz)
        gi_solve(J0, q, G, h, lb, ub, limit, z, y, fs, iw)
        return z

    return step, [tuple(p) for p in qps]


BARE: dict[str, Callable[[np.ndarray, Sequence[QP], Mapping[str, Any]], Bare]] = {
    "goldfarb_idnani": bare_goldfarb_idnani,
    "daqp": bare_daqp,
    "osqp": bare_osqp,
    "clarabel": bare_clarabel,
    "proxqp": bare_proxqp,
    "piqp": bare_piqp,
    "quadprog": bare_quadprog,
}


#: Each solver's own defaults, for the settings table: everything at the solver's default but
#: the verbosity (and Clarabel's presolve, which forbids the in-place updates used here).
OWN_DEFAULTS: dict[str, dict[str, Any]] = {
    "goldfarb_idnani": {},
    "daqp": {},
    "osqp": {"verbose": False},
    "clarabel": {"verbose": False, "presolve_enable": False},
    "proxqp": {"verbose": False},
    "piqp": {"verbose": False},
}


@contextlib.contextmanager
def quiet_c_stdout() -> Iterator[None]:
    """Send file descriptor 1 to /dev/null (bare OSQP with polishing prints from C)."""
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
