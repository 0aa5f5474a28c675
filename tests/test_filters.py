"""SafetyFilter against exact references: every solver, random QPs, infeasibility, slack,
disturbance models, batches, results, errors, parameters, and the Bolt filter of the paper.

Most problems are built on a *rows system* whose QP rows are chosen directly: with states
``y`` (m), ``a`` (nb x m), ``z`` (nb) and ``k`` (m), dynamics ``ydot = u`` (everything else
constant), barriers ``h_i = a_i . y + z_i`` (relative degree 1, ``alpha = 1``) and the nominal
``k``, the filter's rows at a state are ``A u + c >= 0`` with ``A = a`` and ``c = a y + z``.
Any ``(A, c, k)`` is one state away, and the filters are real ``SafetyFilter`` objects going
through derivation, code generation and the solver layer.

The references are written here: active-set enumeration of the QP (exact for these sizes),
its l1-slack and least-violating variants, and paper eqs. 26-33 for the Bolt filter.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import qpsolvers
import sympy as sp
from conftest import (
    BOLT,
    is_tested_backend,
    make_bolt_plant,
    qp_enumerate,
    require_slack,
    require_tested_backend,
)

import cbfkit
from cbfkit import Status

INF = math.inf
EXACT = ("closed_form", "interval")

# --- the solver fixture ----------------------------------------------------------------------

# Every QP backend: those cbfkit lists, every name qpsolvers finds installed, and the ones
# the documented solver names (so that a missing one shows up as a visible skip).
_DESIGN_BACKENDS = ("osqp", "clarabel", "proxqp", "daqp", "quadprog", "piqp")
BACKENDS = tuple(
    dict.fromkeys(
        [
            *_DESIGN_BACKENDS,
            *(s for s in cbfkit.solvers() if s != "auto" and s not in EXACT),
            *qpsolvers.available_solvers,
        ]
    )
)


def _require(name: str) -> None:
    """Skip (visibly) a solver that is not installed here.

    A solver qpsolvers finds installed must be usable through cbfkit (docs/contract.md: every
    qpsolvers name unchanged), so it is not skipped even if cbfkit does not list it.
    """
    if name in ("auto", *EXACT):
        return
    if name not in cbfkit.solvers() and name not in qpsolvers.available_solvers:
        pytest.skip(f"solver {name!r} is not installed (cbfkit.solvers() = {cbfkit.solvers()})")
    require_tested_backend(name)


@pytest.fixture(params=BACKENDS)
def solver(request) -> str:
    """Every QP backend, skipping those not installed."""
    _require(request.param)
    return request.param


@pytest.fixture(params=("interval", "auto", *BACKENDS))
def solver_1d(request) -> str:
    """Every solver that applies to one input (any number of rows, bounds)."""
    _require(request.param)
    return request.param


@pytest.fixture(params=("closed_form", "auto", *BACKENDS))
def solver_cf(request) -> str:
    """Every solver that applies to one barrier without bounds."""
    _require(request.param)
    return request.param


# --- exact references ------------------------------------------------------------------------


def _stack(A, c, lb, ub, extra=0):
    """Rows ``A u + c >= 0`` and finite bounds as ``G z <= h`` over ``z = (u, extra)``."""
    m = A.shape[1]
    eye = np.eye(m)
    fu, fl = np.isfinite(ub), np.isfinite(lb)
    G = np.vstack([-A, eye[fu], -eye[fl]])
    G = np.hstack([G, np.zeros((G.shape[0], extra))])
    h = np.concatenate([c, ub[fu], -lb[fl]])
    return G, h


def ref_qp(k, A, c, P, lb, ub):
    """The filter's QP: ``min (u-k)'P(u-k)  s.t.  A u + c >= 0,  lb <= u <= ub``.

    Returns ``(u, residuals of all constraints, multipliers)`` or None (infeasible); the
    constraints are ordered rows, finite upper bounds, finite lower bounds.
    """
    G, h = _stack(A, c, lb, ub)
    res = qp_enumerate(2.0 * P, -2.0 * P @ k, G, h)
    if res is None:
        return None
    u, lam = res
    return u, h - G @ u, lam


def ref_slack_qp(k, A, c, P, lb, ub, rho):
    """``min (u-k)'P(u-k) + rho'sigma  s.t.  A u + c + sigma >= 0, sigma >= 0, bounds``
    (slack on the rows with finite ``rho``). Returns ``(u, sigma)``."""
    nb, m = A.shape
    soft = [i for i in range(nb) if np.isfinite(rho[i])]
    ns = len(soft)
    G, h = _stack(A, c, lb, ub, extra=ns)
    for j, i in enumerate(soft):
        G[i, m + j] = -1.0
    G = np.vstack([G, np.hstack([np.zeros((ns, m)), -np.eye(ns)])])
    h = np.concatenate([h, np.zeros(ns)])
    H = np.zeros((m + ns, m + ns))
    H[:m, :m] = 2.0 * P
    q = np.concatenate([-2.0 * P @ k, np.asarray(rho, dtype=float)[soft]])
    z, _ = qp_enumerate(H, q, G, h)
    sigma = np.zeros(nb)
    sigma[soft] = z[m:]
    return z[:m], sigma


def _row_norms(A, P, metric):
    """``||A_i W||`` with ``W = P^-1/2`` (``metric="P"``) or ``sqrt(diag P)^-1``
    (``metric="diag"``): the distance from u to row i's half-space in that metric is
    ``max(0, -(A_i u + c_i)) / ||A_i W||``."""
    if metric == "diag":
        return np.linalg.norm(A / np.sqrt(np.diag(P)), axis=1)
    lam, V = np.linalg.eigh(P)
    return np.linalg.norm(A @ (V @ np.diag(lam**-0.5) @ V.T), axis=1)


def ref_least_violating(k, A, c, P, lb, ub, metric="P"):
    """The least-violating input within the bounds, preferred by the QP (cbfkit.qp.exact's
    module docstring: violations measured as distances in ``sqrt(diag P)``-scaled input
    coordinates, ``max(0, -(A_i u + c_i)) / ||A_i D^-1||``, "the same for every solver").

    Phase 1: the least summed squared violation over the box, by enumerating which rows are
    violated and which bounds bind (a convex piecewise quadratic: some configuration's
    least-squares point is a minimiser); its violation vector ``s*`` is unique (strict
    convexity of the sum of squares in the violations). Phase 2: the QP with every row relaxed
    by ``s*``, i.e. the minimiser of ``(u-k)'P(u-k)`` among the least-violating inputs.
    """
    m = A.shape[1]
    norms = _row_norms(A, P, metric)
    keep = norms > 0
    At = A[keep] / norms[keep, None]
    ct = c[keep] / norms[keep]
    best_u, best_f = np.clip(k, lb, ub), INF
    fixes = [[None, *(b for b in (lb[j], ub[j]) if np.isfinite(b))] for j in range(m)]
    for V in itertools.chain.from_iterable(
        itertools.combinations(range(At.shape[0]), r) for r in range(At.shape[0] + 1)
    ):
        V = list(V)
        for fix in itertools.product(*fixes):
            free = [j for j in range(m) if fix[j] is None]
            fixed = [j for j in range(m) if fix[j] is not None]
            u = np.array([k[j] if f is None else f for j, f in enumerate(fix)], dtype=float)
            if V and free:
                rhs = -(ct[V] + At[V][:, fixed] @ u[fixed])
                sol, *_ = np.linalg.lstsq(At[V][:, free], rhs, rcond=None)
                u[free] = sol
            if np.any(u < lb - 1e-12) or np.any(u > ub + 1e-12):
                continue
            f = float(np.sum(np.maximum(0.0, -(At @ u + ct)) ** 2))
            if f < best_f:
                best_u, best_f = u, f
    s_star = np.maximum(0.0, -(A @ best_u + c))
    res = ref_qp(k, A, c + s_star * (1.0 + 1e-12) + 1e-12, P, lb, ub)
    assert res is not None
    return res[0]


def _tol(*vectors) -> float:
    """Absolute tolerance: 1e-6 relative to the problem's scale (docs/contract.md)."""
    return 1e-6 * max(1.0, *(float(np.abs(v).max()) for v in vectors))


# --- the rows system -------------------------------------------------------------------------


def rows_system(m: int, nb: int):
    y = sp.symbols(f"y0:{m}", real=True)
    a = sp.symbols(f"a0:{nb * m}", real=True)
    z = sp.symbols(f"z0:{nb}", real=True)
    k = sp.symbols(f"k0:{m}", real=True)
    u = sp.symbols(f"u0:{m}", real=True)
    states = [*y, *a, *z, *k]
    g = sp.zeros(len(states), m)
    for j in range(m):
        g[j, j] = 1
    system = cbfkit.ControlAffineSystem(states, u, f=[0] * len(states), g=g)
    barriers = [
        cbfkit.Barrier(sum(a[i * m + j] * y[j] for j in range(m)) + z[i], alpha=1.0, name=f"r{i}")
        for i in range(nb)
    ]
    return system, barriers, list(k)


def rows_filter(m: int, nb: int, **kw) -> cbfkit.SafetyFilter:
    system, barriers, k = rows_system(m, nb)
    kw.setdefault("nominal", k)
    return cbfkit.SafetyFilter(system, barriers, **kw)


def rows_state(A, c, k, y=None) -> np.ndarray:
    """The state at which the rows system's filter has rows ``A u + c >= 0`` and nominal k."""
    A = np.asarray(A, dtype=float)
    y = np.zeros(A.shape[1]) if y is None else np.asarray(y, dtype=float)
    return np.concatenate([y, A.ravel(), np.asarray(c, dtype=float) - A @ y, k])


def random_problem(rng, m, nb, scale=1.5):
    return rng.normal(size=(nb, m)), scale * rng.normal(size=nb), scale * rng.normal(size=m)


P2 = np.array([[2.0, 0.6], [0.6, 1.0]])
CONFIGS = {
    # m, nb, weight, bounds
    "m2-nb3-P-box": (2, 3, P2, (np.array([-2.0, -1.5]), np.array([2.0, 1.0]))),
    "m3-nb2-I-halfbox": (3, 2, None, (np.array([-2.0, -INF, -1.0]), np.array([INF, 1.0, 1.5]))),
    "m2-nb4-diag-nobounds": (2, 4, np.diag([3.0, 0.5]), None),
}


def _names(m, nb, lb, ub):
    """Constraint labels in ref_qp's order: rows, finite upper bounds, finite lower bounds."""
    return (
        [f"r{i}" for i in range(nb)]
        + [f"u_max[u{j}]" for j in range(m) if np.isfinite(ub[j])]
        + [f"u_min[u{j}]" for j in range(m) if np.isfinite(lb[j])]
    )


# --- random QPs against the reference --------------------------------------------------------


@pytest.mark.parametrize("config", CONFIGS)
def test_random_qps_match_active_set_reference(solver, config):
    m, nb, P, bounds = CONFIGS[config]
    flt = rows_filter(m, nb, weight=P, solver=solver, input_bounds=bounds)
    Pm = np.eye(m) if P is None else P
    lb, ub = (np.full(m, -INF), np.full(m, INF)) if bounds is None else bounds
    names = _names(m, nb, lb, ub)
    rng = np.random.default_rng(11)
    counts = {Status.NOMINAL: 0, Status.FILTERED: 0, "infeasible": 0}
    for _ in range(40):
        A, c, k = random_problem(rng, m, nb)
        x = rows_state(A, c, k)
        ref = ref_qp(k, A, c, Pm, lb, ub)
        if ref is None:
            with pytest.raises(cbfkit.InfeasibleError):
                flt.solve(x)
            counts["infeasible"] += 1
            continue
        u_ref, resid, lam = ref
        res = flt.solve(x)
        counts[res.status] += 1
        np.testing.assert_allclose(res.u, u_ref, rtol=0, atol=_tol(k, u_ref, u_ref - k))
        assert np.all(A @ res.u + c >= -_tol(c)), A @ res.u + c
        assert np.all(lb - res.u <= _tol(lb)) and np.all(res.u - ub <= _tol(ub)), (
            res.u - lb,
            ub - res.u,
        )
        nominal_ok = np.all(A @ k + c >= 0) and np.all(lb <= k) and np.all(k <= ub)
        if nominal_ok:
            assert res.status is Status.NOMINAL and np.array_equal(res.u, k)
            assert res.active == ()
        else:
            assert res.status is Status.FILTERED
            # names of the active constraints: every one with a positive multiplier, and only
            # those (nearly) binding at the optimum
            strong = {names[i] for i in np.flatnonzero(lam > 1e-6)}
            weak = {names[i] for i in np.flatnonzero(resid <= 1e-4 * (1 + np.abs(u_ref).max()))}
            assert strong <= set(res.active) <= weak, (res.active, strong, weak)
        assert np.array_equal(res.u_nominal, k)
    assert counts[Status.NOMINAL] >= 1 and counts[Status.FILTERED] >= 10, counts


def test_one_input_every_solver_matches_reference(solver_1d):
    bounds = (np.array([-2.0]), np.array([1.5]))
    flt = rows_filter(1, 3, solver=solver_1d, input_bounds=bounds, weight=2.5)
    rng = np.random.default_rng(12)
    n_filtered = 0
    for _ in range(60):
        A, c, k = random_problem(rng, 1, 3)
        x = rows_state(A, c, k)
        ref = ref_qp(k, A, c, 2.5 * np.eye(1), *bounds)
        if ref is None:
            with pytest.raises(cbfkit.InfeasibleError):
                flt.solve(x)
            continue
        res = flt.solve(x)
        np.testing.assert_allclose(res.u, ref[0], rtol=0, atol=_tol(k, ref[0]))
        n_filtered += res.status is Status.FILTERED
        assert _same(solver_1d)(flt(x), res.u)
    assert n_filtered >= 10


def test_closed_form_every_solver_matches_reference(solver_cf):
    P = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, -0.2], [0.0, -0.2, 0.5]])
    flt = rows_filter(3, 1, solver=solver_cf, weight=P)
    rng = np.random.default_rng(13)
    n_filtered = 0
    for _ in range(40):
        A, c, k = random_problem(rng, 3, 1)
        x = rows_state(A, c, k)
        u_ref = ref_qp(k, A, c, P, np.full(3, -INF), np.full(3, INF))[0]
        res = flt.solve(x)
        np.testing.assert_allclose(res.u, u_ref, rtol=0, atol=_tol(k, u_ref))
        if A[0] @ k + c[0] < 0:
            n_filtered += 1
            assert res.status is Status.FILTERED and res.active == ("r0",)
            assert A[0] @ res.u + c[0] == pytest.approx(0.0, abs=_tol(c, k))
        else:
            assert res.status is Status.NOMINAL and np.array_equal(res.u, k)
    assert n_filtered >= 10


def test_auto_picks_exact_where_it_applies():
    assert rows_filter(1, 3).solver == "interval"
    assert rows_filter(3, 1).solver == "closed_form"
    picked = rows_filter(2, 2).solver
    assert picked in cbfkit.solvers() and picked not in ("auto", *EXACT)
    # bounds rule out closed_form
    picked = rows_filter(3, 1, input_bounds=(-1.0, 1.0)).solver
    assert picked in cbfkit.solvers() and picked not in ("auto", *EXACT)


# --- infeasibility ---------------------------------------------------------------------------

# m = 2: rows u0 + u1 >= 3 and -u0 >= 0 (u0 <= 0) with u1 <= 1: infeasible
A_INF2 = np.array([[1.0, 1.0], [-1.0, 0.0], [0.0, 1.0]])
C_INF2 = np.array([-3.0, 0.0, 5.0])
BOUNDS_INF2 = (np.array([-4.0, -4.0]), np.array([4.0, 1.0]))


def test_infeasible_raises_with_qp_state_and_input(solver):
    PD = np.diag([2.0, 0.5])
    flt = rows_filter(2, 3, solver=solver, input_bounds=BOUNDS_INF2, weight=PD)
    k = np.array([0.5, -0.25])
    x = rows_state(A_INF2, C_INF2, k)
    assert ref_qp(k, A_INF2, C_INF2, PD, *BOUNDS_INF2) is None
    with pytest.raises(cbfkit.InfeasibleError, match="no input satisfies") as info:
        flt.solve(x)
    exc = info.value
    msg = str(exc)
    # the message names the fixes
    assert "slack=" in msg and "on_infeasible='status'" in msg and "input bounds" in msg
    qp = exc.qp
    np.testing.assert_array_equal(qp["G_qp"], -A_INF2)
    np.testing.assert_array_equal(qp["h_qp"], C_INF2)
    np.testing.assert_array_equal(qp["lb"], BOUNDS_INF2[0])
    np.testing.assert_array_equal(qp["ub"], BOUNDS_INF2[1])
    np.testing.assert_allclose(qp["P_qp"], 2 * PD)
    np.testing.assert_allclose(qp["q_qp"], -2 * PD @ k)
    np.testing.assert_array_equal(exc.x, x)
    u_lv = ref_least_violating(k, A_INF2, C_INF2, PD, *BOUNDS_INF2)
    np.testing.assert_allclose(exc.u, u_lv, atol=_tol(u_lv, k))
    # and InfeasibleError is a CBFKitError
    assert isinstance(exc, cbfkit.CBFKitError)


def test_infeasible_raises_one_input(solver_1d):
    bounds = (np.array([-3.0]), np.array([3.0]))
    flt = rows_filter(1, 2, solver=solver_1d, input_bounds=bounds, weight=2.0)
    A, c, k = np.array([[1.0], [-2.0]]), np.array([-2.0, 0.0]), np.array([2.5])  # u >= 2, u <= 0
    x = rows_state(A, c, k)
    with pytest.raises(cbfkit.InfeasibleError, match="Fix: enable slack=penalty") as info:
        flt.solve(x)
    exc = info.value
    assert "on_infeasible='status'" in str(exc)
    np.testing.assert_array_equal(exc.qp["G_qp"], -A)
    np.testing.assert_array_equal(exc.qp["h_qp"], c)
    np.testing.assert_allclose(exc.qp["P_qp"], [[4.0]])
    np.testing.assert_allclose(exc.qp["q_qp"], [-10.0])
    np.testing.assert_array_equal(exc.x, x)
    # the least-violating input: the midpoint of the two thresholds 2 and 0
    assert exc.u.shape == (1,) and exc.u[0] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(cbfkit.InfeasibleError):
        flt(x)


@pytest.mark.parametrize("P", [np.diag([2.0, 0.5]), P2], ids=["diagonal-weight", "coupled-weight"])
def test_infeasible_status_least_violating_within_bounds(solver, P):
    """Violations are measured in ``sqrt(diag P)``-scaled input coordinates (cbfkit.qp.exact's
    definition), for a diagonal and for a coupled weight alike."""
    flt = rows_filter(
        2, 3, solver=solver, input_bounds=BOUNDS_INF2, weight=P, on_infeasible="status"
    )
    rng = np.random.default_rng(14)
    n = 0
    for _ in range(200):
        A, c, k = random_problem(rng, 2, 3, scale=2.5)
        if ref_qp(k, A, c, P, *BOUNDS_INF2) is not None:
            continue
        n += 1
        res = flt.solve(rows_state(A, c, k))
        assert res.status is Status.INFEASIBLE
        assert str(res.status) == "INFEASIBLE" and not res.status.ok
        assert np.array_equal(res.u_nominal, k)
        u_lv = ref_least_violating(k, A, c, P, *BOUNDS_INF2, metric="diag")
        assert np.all(np.isfinite(res.u))
        assert np.all(BOUNDS_INF2[0] <= res.u) and np.all(res.u <= BOUNDS_INF2[1])
        np.testing.assert_allclose(res.u, u_lv, atol=_tol(u_lv, k))
        if n == 5:
            break
    assert n == 5


def test_infeasible_one_input_same_for_every_solver(solver_1d):
    """m = 1: the least-violating input is the minimiser of the summed squared distances to
    the violated half-lines within the bounds (cbfkit.qp.exact), for every solver."""
    bounds = (np.array([-3.0]), np.array([3.0]))
    flt = rows_filter(1, 3, solver=solver_1d, input_bounds=bounds, on_infeasible="status")
    cases = [
        # rows u >= 2, u <= 0 (and a far one): the midpoint 1
        (np.array([[1.0], [-1.0], [1.0]]), np.array([-2.0, 0.0, 10.0]), 1.0),
        # u >= 2, u >= 4, u <= 0: the mean of the violated thresholds at the optimum, 2
        (np.array([[1.0], [2.0], [-0.5]]), np.array([-2.0, -8.0, 0.0]), 2.0),
        # u >= 5 is beyond the upper bound 3 alone: the bound
        (np.array([[1.0], [1.0], [-1.0]]), np.array([-5.0, 0.0, 10.0]), 3.0),
    ]
    for A, c, expected in cases:
        for k0 in (-2.5, 0.7, 2.9):
            res = flt.solve(rows_state(A, c, [k0]))
            assert res.status is Status.INFEASIBLE
            assert res.u[0] == pytest.approx(expected, abs=_tol(expected, k0))
            assert np.array_equal(res.u_nominal, [k0])  # never the nominal in disguise


def test_void_violated_row_is_infeasible(solver_1d):
    """A row no input can move (A_i = 0) and violated: infeasible whatever the input."""
    flt = rows_filter(1, 2, solver=solver_1d, input_bounds=(-1.0, 1.0))
    x = rows_state([[0.0], [1.0]], [-1.0, 0.5], [0.25])
    with pytest.raises(cbfkit.InfeasibleError):
        flt.solve(x)
    flt = rows_filter(1, 2, solver=solver_1d, input_bounds=(-1.0, 1.0), on_infeasible="status")
    res = flt.solve(x)
    assert res.status is Status.INFEASIBLE
    # the other row u >= -0.5 holds at k: nothing else to correct
    assert res.u[0] == pytest.approx(0.25, abs=1e-6)


# --- slack -----------------------------------------------------------------------------------


@pytest.fixture(params=("auto", *BACKENDS))
def solver_slack(request) -> str:
    """Solvers for the m = 1 slack tests (auto = interval)."""
    _require(request.param)
    require_slack(request.param)
    return request.param


@pytest.mark.parametrize("m", [1, 2])
def test_exact_penalty_gives_hard_answer_and_zero_slack(solver_slack, m):
    bounds = (np.full(m, -2.0), np.full(m, 2.0))
    if m == 2 and solver_slack == "auto":
        pytest.skip("auto = a QP backend for m = 2 (covered by the backends)")
    hard = rows_filter(m, 2, solver=solver_slack, input_bounds=bounds)
    soft = rows_filter(m, 2, solver=solver_slack, input_bounds=bounds, slack=1e4)
    rng = np.random.default_rng(15)
    n = 0
    for _ in range(40):
        A, c, k = random_problem(rng, m, 2)
        x = rows_state(A, c, k)
        if ref_qp(k, A, c, np.eye(m), *bounds) is None:
            continue
        r_hard, r_soft = hard.solve(x), soft.solve(x)
        np.testing.assert_allclose(r_soft.u, r_hard.u, atol=_tol(k, r_hard.u))
        np.testing.assert_allclose(r_soft.slack, 0.0, atol=_tol(c))
        assert r_soft.slack.shape == (2,)
        # a step that needed no slack does not say RELAXED
        assert r_soft.status is r_hard.status, (r_soft.status, r_hard.status, r_soft.slack)
        n += r_hard.status is Status.FILTERED
    assert n >= 10


@pytest.mark.parametrize("m", [1, 2])
def test_small_penalty_relaxes_with_slack_equal_to_violation(solver_slack, m):
    if m == 2 and solver_slack == "auto":
        pytest.skip("auto = a QP backend for m = 2 (covered by the backends)")
    bounds = (np.full(m, -3.0), np.full(m, 3.0))
    rho = [0.3, INF]  # row 0 soft, row 1 hard
    flt = rows_filter(m, 2, solver=solver_slack, input_bounds=bounds, slack=rho)
    rng = np.random.default_rng(16)
    n_relaxed = 0
    for _ in range(40):
        A, c, k = random_problem(rng, m, 2)
        if ref_qp(k, A[1:], c[1:], np.eye(m), *bounds) is None:
            continue  # the hard row alone is infeasible
        res = flt.solve(rows_state(A, c, k))
        u_ref, sigma_ref = ref_slack_qp(k, A, c, np.eye(m), *bounds, rho)
        np.testing.assert_allclose(res.u, u_ref, atol=_tol(k, u_ref))
        np.testing.assert_allclose(res.slack, sigma_ref, atol=_tol(c, k))
        # the slack is the row's violation at u, and only the soft row has one
        viol = np.maximum(0.0, -(A @ res.u + c))
        assert res.slack[0] == pytest.approx(viol[0], abs=_tol(c, k))
        assert res.slack[1] == 0.0 and viol[1] <= _tol(c, k)
        if sigma_ref[0] > 1e-3:
            n_relaxed += 1
            assert res.status is Status.RELAXED and res.slack[0] > 0
            assert "r0" in res.active  # the relaxed row binds: A_0 u + c_0 + slack_0 = 0
        elif sigma_ref[0] <= 1e-12:  # no slack needed: not RELAXED
            in_bounds = np.all(bounds[0] <= k) and np.all(k <= bounds[1])
            if np.all(A @ k + c >= 0) and in_bounds:
                assert res.status is Status.NOMINAL and np.array_equal(res.u, k)
            else:
                assert res.status is Status.FILTERED, (res.status, res.slack)
    assert n_relaxed >= 10


def test_slack_makes_an_infeasible_state_feasible(solver):
    require_slack(solver)
    hard = rows_filter(2, 3, solver=solver, input_bounds=BOUNDS_INF2, weight=P2)
    soft = rows_filter(2, 3, solver=solver, input_bounds=BOUNDS_INF2, weight=P2, slack=10.0)
    k = np.array([0.5, -0.25])
    x = rows_state(A_INF2, C_INF2, k)
    with pytest.raises(cbfkit.InfeasibleError):
        hard.solve(x)
    res = soft.solve(x)
    assert res.status is Status.RELAXED and res.slack.max() > 0
    u_ref, sigma_ref = ref_slack_qp(k, A_INF2, C_INF2, P2, *BOUNDS_INF2, [10.0] * 3)
    np.testing.assert_allclose(res.u, u_ref, atol=_tol(k, u_ref))
    np.testing.assert_allclose(res.slack, sigma_ref, atol=_tol(C_INF2))
    assert np.all(A_INF2 @ res.u + C_INF2 + res.slack >= -_tol(C_INF2))


def test_slack_infeasible_one_input_interval():
    """The exact path with slack: rows u >= 2 and u <= 0, both soft."""
    flt = rows_filter(1, 2, solver="interval", slack=[1.0, 3.0])
    res = flt.solve(rows_state([[1.0], [-1.0]], [-2.0, 0.0], [1.0]))
    # min (u-1)^2 + 1 max(0, 2-u) + 3 max(0, u): on (0, 2) stationary at u = 1 + (1 - 3)/2 = 0
    assert res.status is Status.RELAXED
    assert res.u[0] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(res.slack, [2.0, 0.0], atol=1e-12)


# --- disturbance models ----------------------------------------------------------------------


def bolt_filter(bolt_plant, bolt_symbols, **kw):
    (x1, x2, _, x4), _, _, (_, _, _, _, k2, _) = bolt_symbols
    F_m = k2 * (x1 - x2)
    barriers = [
        cbfkit.Barrier(F_m >= 10e3, alpha=[10, 20], name="F_min"),
        cbfkit.Barrier(F_m <= 100e3, alpha=[10, 20], name="F_max"),
    ]
    kw.setdefault("nominal", sp.Min(sp.Max(10e3 + 300e3 * x4, 10e3), 100e3))
    return cbfkit.SafetyFilter(bolt_plant, barriers, **kw)


def quasi_static(bolt_symbols) -> cbfkit.Estimated:
    """The paper's quasi-static wave-force estimate (``x3' = 0``)."""
    (x1, x2, x3, _), _, _, (_, k1, d1, _, k2, _) = bolt_symbols
    return cbfkit.Estimated(k1 * x1 + d1 * x3 + k2 * (x1 - x2))


def bolt_states(rng, n):
    """States with F_m spread over [0, 1.1 F_max] and velocities that make both rows bind."""
    X = np.empty((n, 4))
    X[:, 0] = rng.normal(0.0, 1.0, n)
    X[:, 1] = X[:, 0] - rng.uniform(0.0, 110e3, n) / 500e3
    X[:, 2] = rng.normal(0.0, 0.8, n)
    X[:, 3] = rng.normal(0.0, 0.3, n)
    return X


def test_bounded_disturbance_margin(bolt_plant, bolt_symbols):
    """Bounded(w_max): each row's offset is the nominal (w = 0) one minus |Le_psi| w_max, and
    for Bolt ``Le_psi = +-k2/m1`` (paper eq. 30, L_h B_i2)."""
    w_max = 2.0e5
    plain = bolt_filter(bolt_plant, bolt_symbols, solver="interval")
    robust = bolt_filter(
        bolt_plant, bolt_symbols, solver="interval", disturbance=cbfkit.Bounded(w_max)
    )
    margin = 500e3 / 221e3 * w_max  # |k2/m1| w_max, by hand
    for x in bolt_states(np.random.default_rng(17), 5):
        G0, h0 = plain.constraints(x)
        G1, h1 = robust.constraints(x)
        np.testing.assert_array_equal(G1, G0)
        np.testing.assert_allclose(h1, h0 - margin, rtol=1e-12, atol=1e-9 * abs(h0).max())


def test_bounded_margin_takes_absolute_values():
    """Two disturbances entering with opposite signs: margin = |e1| w1 + |e2| w2."""
    x, u, w1, w2 = sp.symbols("x u w1 w2", real=True)
    system = cbfkit.ControlAffineSystem([x], [u], f=[0], g=[1], disturbances=[w1, w2], e=[[-2, 3]])
    flt = cbfkit.SafetyFilter(
        system, cbfkit.Barrier(x >= 0, alpha=4.0), nominal=0, disturbance=cbfkit.Bounded([0.5, 1.0])
    )
    G, h = flt.constraints([1.5])
    np.testing.assert_array_equal(G, [[-1.0]])
    assert h[0] == pytest.approx(4.0 * 1.5 - (2 * 0.5 + 3 * 1.0))
    # the filter enforces the robust row: u >= -2, nominal 0 unaffected; at x = 0.5: u >= 2
    assert flt(np.array([1.5]))[0] == 0.0
    assert flt(np.array([0.5]))[0] == pytest.approx(2.0)


def test_estimated_known_and_none_models(bolt_plant, bolt_symbols):
    p = {"m1": 221e3, "k1": 1225e3, "d1": 5e3, "k2": 500e3}

    def phi(x):  # the quasi-static wave-force estimate, x3' = 0
        return p["k1"] * x[0] + p["d1"] * x[2] + p["k2"] * (x[0] - x[1])

    symbolic = bolt_filter(
        bolt_plant, bolt_symbols, solver="interval", disturbance=quasi_static(bolt_symbols)
    )
    seen_t = []

    def estimate(t, x):
        seen_t.append(t)
        return [phi(x)]

    from_callable = bolt_filter(
        bolt_plant, bolt_symbols, solver="interval", disturbance=cbfkit.Estimated(estimate)
    )
    known = bolt_filter(bolt_plant, bolt_symbols, solver="interval", disturbance="known")
    none = bolt_filter(bolt_plant, bolt_symbols, solver="interval")
    assert known.disturbance_known and not symbolic.disturbance_known
    for x in bolt_states(np.random.default_rng(18), 8):
        w = phi(x)
        G0, h0 = none.constraints(x)
        le = np.array([1.0, -1.0]) * p["k2"] / p["m1"]  # Le_psi of F_min, F_max
        for flt, kw in ((symbolic, {}), (from_callable, {"t": 2.5}), (known, {"w": [w]})):
            G, h = flt.constraints(x, **kw)
            np.testing.assert_array_equal(G, G0)
            np.testing.assert_allclose(h, h0 + le * w, rtol=1e-10, atol=1e-6)
        u = symbolic.solve(x).u
        np.testing.assert_allclose(from_callable.solve(x, t=2.5).u, u, rtol=1e-10)
        np.testing.assert_allclose(known.solve(x, w=[w]).u, u, rtol=1e-10)
        np.testing.assert_allclose(known(x, w=[w]), u, rtol=1e-10)
        # None is w = 0
        np.testing.assert_allclose(none.solve(x).u, known.solve(x, w=[0.0]).u, rtol=1e-14)
    assert seen_t and set(seen_t) == {2.5}


def test_known_disturbance_requires_w(bolt_plant, bolt_symbols):
    flt = bolt_filter(bolt_plant, bolt_symbols, solver="interval", disturbance="known")
    x = np.array([0.0, -0.1, 0.0, 0.0])
    with pytest.raises(cbfkit.DimensionError, match=r"disturbance='known': pass w"):
        flt.solve(x)
    with pytest.raises(cbfkit.DimensionError, match="pass w"):
        flt(x)
    with pytest.raises(cbfkit.DimensionError, match="pass w"):
        flt.constraints(x)
    with pytest.raises(cbfkit.DimensionError, match="w must have shape"):
        flt.solve(x, w=[1.0, 2.0])
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(
            cbfkit.DimensionError, match=r"disturbance is not finite: w = \[(nan|-?inf)\]"
        ):
            flt.solve(x, w=[bad])
    estimated = bolt_filter(
        bolt_plant,
        bolt_symbols,
        solver="daqp",
        disturbance=cbfkit.Estimated(lambda t, x: [np.nan]),
    )
    with pytest.raises(cbfkit.DimensionError, match="disturbance is not finite"):
        estimated.solve(x)


def test_w_for_a_filter_that_does_not_use_it_is_an_error(bolt_plant, bolt_symbols):
    """A measured w passed to a filter whose model ignores it is refused, not dropped."""
    x = np.array([0.0, -0.1, 0.0, 0.0])
    for model in (None, quasi_static(bolt_symbols), cbfkit.Bounded(1e5)):
        flt = bolt_filter(bolt_plant, bolt_symbols, solver="interval", disturbance=model)
        for call in (flt.solve, flt, flt.constraints):
            with pytest.raises(
                cbfkit.DimensionError, match=r"w = \[1\.0\] was passed.*disturbance='known'"
            ):
                call(x, w=[1.0])
        with pytest.raises(cbfkit.DimensionError, match="was passed"):
            flt.solve_batch(np.array([x, x]), w=[1.0])
        assert flt.solve(x).status.ok  # without w: fine
    estimated = bolt_filter(
        bolt_plant, bolt_symbols, solver="daqp", disturbance=cbfkit.Estimated(lambda t, x: [0.0])
    )
    with pytest.raises(cbfkit.DimensionError, match="was passed"):
        estimated.solve(x, w=[1.0])


def test_disturbance_before_input_is_rejected():
    x1, x2, u, w = sp.symbols("x1 x2 u w", real=True)
    system = cbfkit.ControlAffineSystem(
        [x1, x2], [u], f=[x2, 0], g=[0, 1], disturbances=[w], e=[1, 0]
    )
    barrier = cbfkit.Barrier(x1 >= 0, alpha=[1, 1], name="wall")
    for model in ("known", cbfkit.Bounded(1.0), cbfkit.Estimated(x1)):
        with pytest.raises(cbfkit.BarrierError, match=r"'wall'.*before the input does"):
            cbfkit.SafetyFilter(system, barrier, nominal=0, disturbance=model)
    # w = 0 assumed: fine
    cbfkit.SafetyFilter(system, barrier, nominal=0)


def test_bad_disturbance_model():
    system, barriers, k = rows_system(1, 1)
    with pytest.raises(cbfkit.ParameterError, match="'known'"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, disturbance="knwon")
    x, u, w = sp.symbols("x u w", real=True)
    with_w = cbfkit.ControlAffineSystem([x], [u], f=[0], g=[1], disturbances=[w], e=[1])
    with pytest.raises(cbfkit.ParameterError, match=">= 0"):
        cbfkit.SafetyFilter(
            with_w, cbfkit.Barrier(x >= 0), nominal=0, disturbance=cbfkit.Bounded(-1.0)
        )
    with pytest.raises(cbfkit.DimensionError, match="1 disturbance"):
        cbfkit.SafetyFilter(
            with_w, cbfkit.Barrier(x >= 0), nominal=0, disturbance=cbfkit.Estimated([x, x])
        )


# --- the Bolt filter against paper eqs. 26-33 ------------------------------------------------


def bolt_reference(x, w=None, w_max=0.0):
    """Paper eqs. 21-33 written out for the linear design model, with g = -e_4/m2.

    ``xdot = A x + B u + E w``; ``B_{i1} = c_i'x + d_i`` (eqs. 23-24); since ``L_g B_{i1} = 0``,
    ``B_{i2} = c_i'A x + gamma1 B_{i1}`` (eq. 26) is linear with gradient ``q_i = A'c_i +
    gamma1 c_i``; eq. 30 gives ``L_f0 B_{i2} = q_i'(A x + B kappa0)``, ``L_g B_{i2} = q_i'B``,
    ``L_h B_{i2} = q_i'E``; eqs. 31-33 the admissible set and its boundary; u = kappa0 + u~.
    ``w`` defaults to the quasi-static estimate; ``w_max`` takes the worst case instead.

    Returns:
        ``(u, kappa0, [(end, L_g B_i2) for i in (l, u)])``, the ends in terms of u.
    """
    m1, k1, d1, m2, k2, d2 = 221e3, 1225e3, 5e3, 3e3, 500e3, 0.5e3
    F_min, F_max, b, gamma1, gamma2 = 10e3, 100e3, 300e3, 10.0, 20.0
    A = np.array(
        [
            [0, 0, 1, 0],
            [0, 0, 0, 1],
            [-(k1 + k2) / m1, k2 / m1, -d1 / m1, 0],
            [k2 / m2, -k2 / m2, 0, -d2 / m2],
        ]
    )
    B = np.array([0, 0, 0, -1 / m2])  # the corrected sign: m2 x4' = F_m - F_g - d2 x4
    E = np.array([0, 0, 1 / m1, 0])
    kappa0 = min(max(F_min + b * x[3], F_min), F_max)  # eq. 21
    if w is None:
        w = d1 * x[2] + k1 * x[0] + k2 * (x[0] - x[1])  # quasi-static: x3' = 0
    u_tilde = 0.0
    bounds = []
    for c_i, d_i in ((np.array([-k2, k2, 0, 0]), F_min), (np.array([k2, -k2, 0, 0]), -F_max)):
        B1 = c_i @ x + d_i
        assert abs(c_i @ B) == 0.0 and abs(c_i @ E) == 0.0
        q_i = A.T @ c_i + gamma1 * c_i
        B2 = q_i @ x + gamma1 * d_i  # = c_i'A x + gamma1 (c_i'x + d_i)
        assert B2 == pytest.approx(c_i @ (A @ x) + gamma1 * B1, rel=1e-12, abs=1e-6)
        Lf0 = q_i @ (A @ x + B * kappa0)
        Lg = q_i @ B
        Lh = q_i @ E
        disturbance = Lh * w if w_max == 0.0 else abs(Lh) * w_max
        boundary = (-gamma2 * B2 - Lf0 - disturbance) / Lg  # eq. 33
        zero_admissible = Lf0 + disturbance <= -gamma2 * B2  # 0 in U_i (eq. 31)
        bounds.append((kappa0 + boundary, Lg))  # the end of the half-line in u = kappa0 + u~
        if not zero_admissible:
            u_tilde = boundary  # eq. 32
    return kappa0 + u_tilde, kappa0, bounds


def test_bolt_filter_matches_paper_eqs_26_to_33(bolt_plant, bolt_symbols, solver_1d):
    flt = bolt_filter(
        bolt_plant, bolt_symbols, solver=solver_1d, disturbance=quasi_static(bolt_symbols)
    )
    X = bolt_states(np.random.default_rng(19), 100)
    seen = {"F_min": 0, "F_max": 0, (): 0}
    for x in X:
        u_ref, k_ref, bounds = bolt_reference(x)
        res = flt.solve(x)
        assert res.u_nominal[0] == pytest.approx(k_ref, rel=1e-14)
        assert res.u[0] == pytest.approx(u_ref, rel=1e-6, abs=1e-3)
        # the two half-lines of eq. 31: F_min gives u >= (L_g B_l2 < 0), F_max u <= (> 0)
        (lo, lg_l), (hi, lg_u) = bounds
        assert lg_l < 0 < lg_u and lo < hi
        if u_ref == k_ref:
            assert res.status is Status.NOMINAL and res.u[0] == res.u_nominal[0]
            seen[()] += 1
        else:
            assert res.status is Status.FILTERED
            name = "F_min" if u_ref == lo else "F_max"
            assert res.active == (name,)
            seen[name] += 1
        assert _same(solver_1d)(flt(x), res.u)
    assert min(seen.values()) >= 5, seen


def test_bolt_bounded_matches_paper_worst_case(bolt_plant, bolt_symbols):
    flt = bolt_filter(bolt_plant, bolt_symbols, solver="interval", disturbance=cbfkit.Bounded(3e4))
    for x in bolt_states(np.random.default_rng(20), 30):
        u_ref, *_ = bolt_reference(x, w_max=3e4)
        assert flt(x)[0] == pytest.approx(u_ref, rel=1e-9, abs=1e-6)


def test_bolt_known_w_matches_paper(bolt_plant, bolt_symbols, solver):
    flt = bolt_filter(bolt_plant, bolt_symbols, solver=solver, disturbance="known")
    rng = np.random.default_rng(21)
    for x in bolt_states(rng, 10):
        w = float(rng.normal(0.0, 3e5))
        u_ref, *_ = bolt_reference(x, w=w)
        assert flt.solve(x, w=[w]).u[0] == pytest.approx(u_ref, rel=1e-6, abs=1e-3)


# --- batches ---------------------------------------------------------------------------------


def _loop(flt, X, **kw):
    out = [flt.solve(x, **kw) for x in X]
    return np.array([r.u for r in out]), np.array([r.status for r in out], dtype=object)


@pytest.mark.parametrize(
    "m, nb, solver, kw",
    [
        (1, 3, "interval", {"input_bounds": (-2.0, 2.0)}),
        (1, 3, "interval", {"input_bounds": (-2.0, 2.0), "slack": 0.5}),
        (3, 1, "closed_form", {"weight": np.diag([1.0, 2.0, 0.5])}),
        (2, 3, "backend", {"input_bounds": BOUNDS_INF2, "weight": P2}),
    ],
    ids=["interval", "interval-slack", "closed_form", "backend"],
)
def test_solve_batch_equals_loop_including_infeasible(m, nb, solver, kw):
    rng = np.random.default_rng(22)
    rows = [random_problem(rng, m, nb) for _ in range(40)]
    X = np.array([rows_state(*r) for r in rows])
    if solver == "closed_form":
        X[3] = rows_state(np.zeros((1, m)), [-1.0], np.ones(m))  # a = 0, c < 0: infeasible
    names = [solver]
    if solver == "backend":
        names = [s for s in cbfkit.solvers() if s not in ("auto", *EXACT) and is_tested_backend(s)]
    for name in names:
        flt = rows_filter(m, nb, solver=name, on_infeasible="status", **kw)
        U_loop, S_loop = _loop(flt, X)
        U, S = flt.solve_batch(X, return_status=True)
        assert U.shape == (len(X), m) and S.shape == (len(X),)
        np.testing.assert_allclose(U, U_loop, rtol=1e-12, atol=1e-12)
        assert list(S) == list(S_loop), name
        np.testing.assert_array_equal(flt.solve_batch(X), U)
        assert Status.INFEASIBLE in list(S) or "slack" in kw, name
        assert Status.FILTERED in list(S) or Status.RELAXED in list(S)
        # raising mode: the first infeasible state's index is named
        strict = rows_filter(m, nb, solver=name, **kw)
        bad = [i for i, s in enumerate(S) if s is Status.INFEASIBLE]
        if bad:
            with pytest.raises(cbfkit.InfeasibleError, match=rf"batch index {bad[0]}:"):
                strict.solve_batch(X)
        # feasible rows alone: the same inputs
        ok = [i for i, s in enumerate(S) if s is not Status.INFEASIBLE]
        np.testing.assert_allclose(strict.solve_batch(X[ok]), U[ok], rtol=1e-12, atol=1e-12)


def test_solve_batch_bolt_every_solver(bolt_plant, bolt_symbols, solver_1d):
    flt = bolt_filter(
        bolt_plant, bolt_symbols, solver=solver_1d, disturbance=quasi_static(bolt_symbols)
    )
    X = bolt_states(np.random.default_rng(23), 50)
    U_loop, S_loop = _loop(flt, X)
    U, S = flt.solve_batch(X, return_status=True)
    np.testing.assert_allclose(U, U_loop, rtol=1e-12)
    assert list(S) == list(S_loop)


def test_solve_batch_with_overrides_and_callable_nominal():
    flt = rows_filter(1, 2, solver="interval", input_bounds=(-1.0, 1.0), on_infeasible="status")
    rng = np.random.default_rng(24)
    X = np.array([rows_state(*random_problem(rng, 1, 2, scale=0.5)) for _ in range(20)])
    K = rng.normal(size=(20, 1))
    U = flt.solve_batch(X, u_nominal=K)
    np.testing.assert_allclose(U, [flt.solve(x, u_nominal=k).u for x, k in zip(X, K, strict=True)])

    def nominal(t, x):
        return [math.sin(t) + x[-1]]

    flt_c = rows_filter(
        1, 2, solver="interval", input_bounds=(-1.0, 1.0), nominal=nominal, on_infeasible="status"
    )
    U = flt_c.solve_batch(X, t=0.3)
    np.testing.assert_allclose(U, [flt_c.solve(x, t=0.3).u for x in X])


def test_solve_batch_shape_error():
    flt = rows_filter(1, 2)
    with pytest.raises(cbfkit.DimensionError, match=r"X must have shape \(N, 6\)"):
        flt.solve_batch(np.zeros((3, 4)))


# --- results ---------------------------------------------------------------------------------


def _check_nominal_exact(name, m):
    flt = rows_filter(m, 2, solver=name, input_bounds=(-5.0, 5.0))
    rng = np.random.default_rng(25)
    for _ in range(10):
        A = rng.normal(size=(2, m))
        k = rng.uniform(-1.0, 1.0, size=m) * np.pi  # within the bounds, not round numbers
        c = -A @ k + rng.uniform(0.01, 1.0, size=2)  # every row holds at k
        res = flt.solve(rows_state(A, c, k))
        assert res.status is Status.NOMINAL
        assert np.all(res.u == res.u_nominal) and np.all(res.u == k)
        assert res.active == () and np.all(res.slack == 0) and res.iterations == 0
        assert np.all(flt(rows_state(A, c, k)) == k)
        # u_nominal overridden for one call
        k_other = k + 0.001
        if np.all(A @ k_other + c >= 0):
            res = flt.solve(rows_state(A, c, k), u_nominal=k_other)
            assert res.status is Status.NOMINAL and np.all(res.u == k_other)


def test_nominal_exact_when_no_constraint_active_1d(solver_1d):
    """``u == u_nominal`` exactly (``==``) with status NOMINAL, for every solver."""
    _check_nominal_exact(solver_1d, 1)


def test_nominal_exact_when_no_constraint_active(solver):
    _check_nominal_exact(solver, 2)


def _bolt_ends_by_hand(x):
    """The two half-lines of the Bolt filter with the quasi-static estimate, from
    ``F'' = k2 (x3' - x4')`` (the floater term vanishes when ``x3' = 0``):
    ``u >= F - d2 x4 - m2 (g1 + g2)(x3 - x4) - (m2/k2) g1 g2 (F - F_min)`` and
    ``u <= F - d2 x4 - m2 (g1 + g2)(x3 - x4) + (m2/k2) g1 g2 (F_max - F)``."""
    F = 500e3 * (x[0] - x[1])
    common = F - 0.5e3 * x[3] - 3e3 * 30.0 * (x[2] - x[3])
    return common - 3e3 / 500e3 * 200.0 * (F - 10e3), common + 3e3 / 500e3 * 200.0 * (100e3 - F)


def test_filter_result_fields(bolt_plant, bolt_symbols, solver_1d):
    flt = bolt_filter(
        bolt_plant,
        bolt_symbols,
        solver=solver_1d,
        input_bounds=(0.0, 5e4),
        disturbance=quasi_static(bolt_symbols),
    )
    assert flt.psi_names == ("F_min.psi0", "F_min.psi1", "F_max.psi0", "F_max.psi1")
    cases = [
        # (x1, x2, x3, x4), expected u, status, active
        ((0.3, 0.2, 0.2, -0.1), 10e3, Status.NOMINAL, ()),  # F = 50 kN, inside
        ((0.3, 0.12, 1.0, 0.2), 29.9e3, Status.FILTERED, ("F_max",)),  # F = 90 kN rising
        ((0.3, 0.28, -0.3, 0.0), 37e3, Status.FILTERED, ("F_min",)),  # F = 10 kN falling
        ((0.3, 0.2, 0.5, 0.5), 5e4, Status.FILTERED, ("u_max[F_g]",)),  # k = 100 kN > u_max
    ]
    for x, u_expected, status, active in cases:
        x = np.array(x)
        lo, hi = _bolt_ends_by_hand(x)
        _, k_ref, ((lo_ref, _), (hi_ref, _)) = bolt_reference(x)
        assert lo == pytest.approx(lo_ref, rel=1e-12) and hi == pytest.approx(hi_ref, rel=1e-12)
        res = flt.solve(x)
        assert isinstance(res, cbfkit.FilterResult)
        assert res.u.shape == (1,) and res.u_nominal.shape == (1,)
        assert res.slack.shape == (2,) and np.all(res.slack == 0.0)
        assert res.psi.shape == (4,)
        assert isinstance(res.active, tuple) and isinstance(res.iterations, int)
        assert isinstance(res.solve_time, float) and res.solve_time >= 0.0
        assert res.u[0] == pytest.approx(u_expected, rel=1e-6)
        assert res.u_nominal[0] == k_ref
        assert res.status is status and str(res.status) == status.name
        assert res.active == active
        F = 500e3 * (x[0] - x[1])
        Fdot = 500e3 * (x[2] - x[3])
        # psi: the barrier values h at the state, then psi_1 = L_f h + gamma1 h
        np.testing.assert_allclose(
            res.psi,
            [F - 10e3, Fdot + 10 * (F - 10e3), 100e3 - F, -Fdot + 10 * (100e3 - F)],
            rtol=1e-12,
            atol=1e-9,
        )


def test_psi_and_active_names_rows_system(solver):
    bounds = (np.array([-1.0, -1.0]), np.array([1.0, 0.5]))
    flt = rows_filter(2, 3, solver=solver, input_bounds=bounds)
    assert flt.psi_names == ("r0.psi0", "r1.psi0", "r2.psi0")
    y = np.array([0.7, -0.4])
    A = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    c = np.array([-0.5, 5.0, 5.0])  # r0: u0 >= 0.5; k = (0, 2): u1 clipped to 0.5
    x = rows_state(A, c, [0.0, 2.0], y=y)
    res = flt.solve(x)
    np.testing.assert_allclose(res.psi, c, atol=1e-15)  # h_i = a_i . y + z_i = c_i
    np.testing.assert_allclose(res.u, [0.5, 0.5], atol=1e-6)
    assert set(res.active) == {"r0", "u_max[u1]"}
    assert res.status is Status.FILTERED and str(res.status) == "FILTERED"


@pytest.mark.parametrize("on_infeasible", ["raise", "status"])
def test_call_equals_solve_u(solver_1d, bolt_plant, bolt_symbols, on_infeasible):
    flt = bolt_filter(
        bolt_plant,
        bolt_symbols,
        solver=solver_1d,
        input_bounds=(0.0, 2e5),
        on_infeasible=on_infeasible,
    )
    same = _same(solver_1d)
    n_infeasible = 0
    for x in bolt_states(np.random.default_rng(26), 20):
        try:
            res = flt.solve(x)
        except cbfkit.InfeasibleError as exc:
            n_infeasible += 1
            with pytest.raises(cbfkit.InfeasibleError):
                flt(x)
            assert np.all(exc.u >= 0.0) and np.all(exc.u <= 2e5)
            continue
        n_infeasible += res.status is Status.INFEASIBLE
        u = flt(x)
        assert isinstance(u, np.ndarray) and u.shape == (1,)
        assert same(u, res.u), (u, res.u)
        assert same(flt(list(x)), u)  # a list is a state too
    assert n_infeasible >= 2


def _same(solver: str):
    """``flt(x)`` against ``flt.solve(x).u``: bit for bit for the exact solvers; a QP backend
    re-solving the same QP from its warm start may differ in the last digits."""
    if solver in ("auto", *EXACT):
        return np.array_equal
    return lambda a, b: bool(np.allclose(a, b, rtol=1e-9, atol=0.0))


def test_constraints_are_the_rows(solver):
    flt = rows_filter(2, 3, solver=solver)
    rng = np.random.default_rng(27)
    A, c, k = random_problem(rng, 2, 3)
    G_qp, h_qp = flt.constraints(rows_state(A, c, k))
    assert G_qp.shape == (3, 2) and h_qp.shape == (3,)
    np.testing.assert_array_equal(G_qp, -A)
    np.testing.assert_allclose(h_qp, c, rtol=1e-15)


# --- errors ----------------------------------------------------------------------------------


BAD_STATES = ([0.0, 0.0, 0.0], np.zeros((4, 1)), np.zeros(5))


@pytest.mark.parametrize("name", ["interval", "daqp"])
def test_state_shape_errors(bolt_plant, bolt_symbols, name):
    _require(name)
    flt = bolt_filter(bolt_plant, bolt_symbols, solver=name)
    for bad in BAD_STATES:
        with pytest.raises(cbfkit.DimensionError, match=r"shape \(4,\)"):
            flt.solve(bad)
        with pytest.raises(cbfkit.DimensionError, match=r"shape \(4,\)"):
            flt.constraints(bad)
    with pytest.raises(cbfkit.DimensionError, match="4 numbers"):
        flt.solve(["a", "b", "c", "d"])
    with pytest.raises(cbfkit.DimensionError, match=r"u_nominal must have shape \(1,\)"):
        flt.solve(np.zeros(4), u_nominal=[1.0, 2.0])


@pytest.mark.parametrize("name", ["interval", "daqp"])
@pytest.mark.parametrize("bad", BAD_STATES, ids=["short", "column", "long"])
def test_call_state_shape_errors(bolt_plant, bolt_symbols, name, bad):
    """``flt(x)`` checks the state like ``flt.solve(x)`` (also on the exact fast path)."""
    _require(name)
    flt = bolt_filter(bolt_plant, bolt_symbols, solver=name)
    with pytest.raises(cbfkit.DimensionError, match=r"shape \(4,\)"):
        flt(bad)


@pytest.mark.parametrize("name", ["interval", "daqp"])
def test_nan_state_names_the_state(bolt_plant, bolt_symbols, name):
    _require(name)
    flt = bolt_filter(bolt_plant, bolt_symbols, solver=name)
    x = np.array([0.1, 0.0, np.nan, 0.0])
    for call in (flt.solve, flt, flt.constraints):
        with pytest.raises(cbfkit.DimensionError, match=r"non-finite entries \['x3'\]"):
            call(x)
    with pytest.raises(cbfkit.DimensionError, match=r"non-finite entries \['x3'\]"):
        flt.solve_batch(np.array([np.zeros(4), x]))


@pytest.mark.parametrize("name", ["interval", "daqp"])
def test_nan_in_a_state_the_rows_do_not_use(name):
    """A NaN state is an error even where the rows happen not to depend on that entry."""
    _require(name)
    x1, x2, u = sp.symbols("x1 x2 u", real=True)
    system = cbfkit.ControlAffineSystem([x1, x2], [u], f=[0, x1], g=[1, 0])
    flt = cbfkit.SafetyFilter(system, cbfkit.Barrier(x1 >= 0), nominal=0, solver=name)
    with pytest.raises(cbfkit.DimensionError, match=r"non-finite entries \['x2'\]"):
        flt.solve([1.0, np.nan])
    with pytest.raises(cbfkit.DimensionError, match=r"non-finite entries \['x2'\]"):
        flt([1.0, np.inf])


@pytest.mark.parametrize(
    "expr, x",
    [
        ("x1*x2 - 1", [1e200, 1e200]),  # overflows to inf
        ("x1**3 - 1", [1e200, 0.0]),  # overflow in a power
        ("1 - 1/x1", [0.0, 0.0]),  # singular
    ],
    ids=["product-overflow", "power-overflow", "singular"],
)
def test_non_finite_rows(expr, x):
    x1, x2, u = sp.symbols("x1 x2 u", real=True)
    system = cbfkit.ControlAffineSystem([x1, x2], [u], f=[0, 0], g=[1, 1])
    h = sp.sympify(expr, locals={"x1": x1, "x2": x2})
    flt = cbfkit.SafetyFilter(system, cbfkit.Barrier(h, alpha=1.0), nominal=0, solver="interval")
    with pytest.raises(cbfkit.DimensionError, match="rows are not finite"):
        flt.solve(x)
    with pytest.raises(cbfkit.DimensionError, match="rows are not finite"):
        flt(x)
    with pytest.raises(cbfkit.DimensionError, match=r"rows are not finite.*batch index 0"):
        flt.solve_batch(np.array([x]))


def test_weight_errors():
    system, barriers, k = rows_system(2, 1)
    with pytest.raises(cbfkit.ParameterError, match="symmetric"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, weight=[[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(cbfkit.ParameterError, match="positive definite"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, weight=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(cbfkit.ParameterError, match="positive"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, weight=-1.0)
    with pytest.raises(cbfkit.ParameterError, match="finite"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, weight=[[np.inf, 0], [0, 1.0]])
    with pytest.raises(cbfkit.DimensionError, match=r"weight must have shape \(2, 2\)"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, weight=np.eye(3))


def test_bounds_errors():
    system, barriers, k = rows_system(2, 1)
    with pytest.raises(cbfkit.ParameterError, match="u_min <= u_max"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, input_bounds=([0.0, 1.0], [1.0, 0.5]))
    with pytest.raises(cbfkit.ParameterError, match="no NaN"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, input_bounds=(np.nan, 1.0))
    with pytest.raises(cbfkit.DimensionError, match="pair"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, input_bounds=(0.0, 1.0, 2.0))
    with pytest.raises(cbfkit.DimensionError, match=r"u_max must have shape \(2,\)"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, input_bounds=(0.0, [1.0, 2.0, 3.0]))


def test_slack_errors():
    system, barriers, k = rows_system(1, 2)
    for bad in (0.0, -1.0, np.nan, [1.0, 0.0]):
        with pytest.raises(cbfkit.ParameterError, match=r"slack penalties must be > 0"):
            cbfkit.SafetyFilter(system, barriers, nominal=k, slack=bad)
    with pytest.raises(cbfkit.DimensionError, match=r"slack must have shape \(2,\)"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, slack=[1.0, 2.0, 3.0])


def test_unknown_solver_lists_installed():
    system, barriers, k = rows_system(2, 2)
    with pytest.raises(cbfkit.SolverNotFound, match="unknown solver 'nosuch'") as info:
        cbfkit.SafetyFilter(system, barriers, nominal=k, solver="nosuch")
    msg = str(info.value)
    installed = [s for s in cbfkit.solvers() if s not in ("auto", *EXACT)]
    assert "Installed solvers" in msg and all(repr(s) in msg for s in installed)
    assert "pip install" in msg
    assert isinstance(info.value, ImportError)
    with pytest.raises(cbfkit.SolverNotFound, match="did you mean 'clarabel'"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, solver="clarabl")


def test_exact_solvers_that_do_not_apply():
    system, barriers, k = rows_system(2, 2)
    with pytest.raises(cbfkit.SolverNotFound, match=r"needs exactly one barrier.*2 barrier"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, solver="closed_form")
    with pytest.raises(cbfkit.SolverNotFound, match="and input bounds"):
        cbfkit.SafetyFilter(
            system, barriers[:1], nominal=k, solver="closed_form", input_bounds=(-1.0, 1.0)
        )
    with pytest.raises(cbfkit.SolverNotFound, match=r"'interval' needs one input; .* has 2"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, solver="interval")


def test_barrier_errors():
    system, barriers, k = rows_system(1, 2)
    twin = cbfkit.Barrier(barriers[1].h, name="r0")
    with pytest.raises(cbfkit.BarrierError, match=r"distinct.*\['r0'\]"):
        cbfkit.SafetyFilter(system, [barriers[0], twin], nominal=k)
    with pytest.raises(cbfkit.BarrierError, match="at least one barrier"):
        cbfkit.SafetyFilter(system, [], nominal=k)
    with pytest.raises(cbfkit.BarrierError, match=r"cbfkit.Barrier"):
        cbfkit.SafetyFilter(system, [barriers[0].h], nominal=k)
    x1, x2, u = sp.symbols("x1 x2 u", real=True)
    uncontrolled = cbfkit.ControlAffineSystem([x1, x2], [u], f=[x1, 0], g=[0, 1])
    with pytest.raises(cbfkit.RelativeDegreeError, match=r"'x1 >= 0'.*no relative degree"):
        cbfkit.SafetyFilter(uncontrolled, cbfkit.Barrier(x1 >= 0), nominal=0)


def test_constructor_argument_errors():
    system, barriers, k = rows_system(1, 1)
    with pytest.raises(cbfkit.ParameterError, match="on_infeasible must be 'raise' or 'status'"):
        cbfkit.SafetyFilter(system, barriers, nominal=k, on_infeasible="statsu")
    with pytest.raises(cbfkit.DimensionError, match=r"nominal has 2 entries.*1 input"):
        cbfkit.SafetyFilter(system, barriers, nominal=[k[0], k[0]])
    stranger = sp.Symbol("kappa", real=True)
    with pytest.raises(cbfkit.SymbolError, match=r"nominal law.*\['kappa'\]"):
        cbfkit.SafetyFilter(system, barriers, nominal=k[0] + stranger)
    with pytest.raises(cbfkit.SymbolError, match=r"nominal law.*input"):
        cbfkit.SafetyFilter(system, barriers, nominal=system.inputs[0])
    with pytest.raises(TypeError, match="ControlAffineSystem"):
        cbfkit.SafetyFilter("plant", barriers, nominal=k)
    flt = cbfkit.SafetyFilter(system, barriers, nominal=lambda t, x: [1.0, 2.0])
    with pytest.raises(cbfkit.DimensionError, match=r"nominal\(t, x\) must have shape \(1,\)"):
        flt.solve(np.zeros(system.n))


# --- parameters ------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", ["interval", "daqp"])  # daqp: the rows on the tape
def test_params_override_and_update_change_rows_without_rederiving(
    bolt_symbols, bolt_plant, solver
):
    *_, (_, _, _, m2, k2, _) = bolt_symbols
    new = {m2: 4e3, k2: 400e3}
    rebuilt_plant = make_bolt_plant(bolt_symbols, {**BOLT, "m2": 4e3, "k2": 400e3})
    reference = bolt_filter(rebuilt_plant, bolt_symbols, solver=solver)
    overridden = bolt_filter(bolt_plant, bolt_symbols, solver=solver, params=new)
    by_name = bolt_filter(bolt_plant, bolt_symbols, solver=solver, params={"m2": 4e3, "k2": 400e3})
    updated = bolt_filter(bolt_plant, bolt_symbols, solver=solver)
    default = bolt_filter(bolt_plant, bolt_symbols, solver=solver)
    rows_before, fn_before = updated.rows, updated._rows.fn
    updated.update_params(new)
    assert updated.rows is rows_before and updated._rows.fn is fn_before  # nothing re-derived
    assert updated.params[k2] == 400e3 and overridden.params[m2] == 4e3
    assert bolt_plant.params[k2] == 500e3  # the plant is not changed
    changed = 0
    for x in bolt_states(np.random.default_rng(28), 10):
        G_ref, h_ref = reference.constraints(x)
        for flt in (overridden, by_name, updated):
            G, h = flt.constraints(x)
            np.testing.assert_allclose(G, G_ref, rtol=1e-12)
            np.testing.assert_allclose(h, h_ref, rtol=1e-12, atol=1e-9 * abs(h_ref).max())
            np.testing.assert_allclose(flt.solve(x).psi, reference.solve(x).psi, rtol=1e-12)
            assert flt(x)[0] == pytest.approx(reference(x)[0], rel=1e-12)
        changed += not np.allclose(default.constraints(x)[1], h_ref)
    assert changed == 10


def test_unknown_parameter_override_is_an_error(bolt_plant, bolt_symbols):
    flt = bolt_filter(bolt_plant, bolt_symbols, solver="interval")
    with pytest.raises(cbfkit.ParameterError, match=r"unknown parameter\(s\) \['k_2'\]"):
        flt.update_params({"k_2": 1.0})
    with pytest.raises(cbfkit.ParameterError, match="finite"):
        flt.update_params({"k2": math.inf})
    # the same typo at construction is an error too, not silently ignored
    with pytest.raises(cbfkit.ParameterError, match="k_2"):
        bolt_filter(bolt_plant, bolt_symbols, solver="interval", params={"k_2": 1.0})


# --- scaling edge: rows far on the safe side (the canonical QP caps them) ---------------------

# A wedge away from k = 0: |u2| <= 5e-5 u1 - 1e-3, i.e. u1 >= 20, apex (20, 0), the optimum. k
# violates its rows by 1e-3 only, so the correction is 2e4 times that violation: rows more than
# 1e4 violations away are capped (cbfkit.qp.H_CAP), at u1 ~ 10.
WEDGE = ([[5e-5, 1.0], [5e-5, -1.0]], [-1e-3, -1e-3])


@pytest.mark.parametrize(
    "A, c, want",
    [
        # an active row and a row 1e9 away: the far row is capped, stays inactive
        ([[1.0, 0.0], [0.0, -1.0]], [-1.0, 1e9], [1.0, 0.0]),
        # the wedge and a far row u1 <= 40: capped near u1 <= 10, the capped QP has no
        # solution, so the QP as it is must be solved
        ([*WEDGE[0], [-1.0, 0.0]], [*WEDGE[1], 40.0], [20.0, 0.0]),
        # the wedge and a far row u2 + 0.3 u1 <= 1e5: capped, and near its cap at the answer,
        # so the QP is solved as it is
        ([*WEDGE[0], [-0.3, -1.0]], [*WEDGE[1], 1e5], [20.0, 0.0]),
    ],
    ids=["far-row", "wedge-capped-infeasible", "wedge-near-cap"],
)
# on the ill-conditioned wedge some backends wrongly claim infeasibility; the claim is checked,
# refuted, and the reference answers, with a CBFKitWarning: expected here
@pytest.mark.filterwarnings("ignore::cbfkit.CBFKitWarning")
def test_rows_far_on_the_safe_side(solver, A, c, want):
    A, c, k = np.array(A), np.array(c), np.zeros(2)
    flt = rows_filter(2, len(c), solver=solver)
    res = flt.solve(rows_state(A, c, k))
    assert res.status is Status.FILTERED
    # the wedge's apex is ill-conditioned (its rows are 5e-5 from parallel): 1e-5 relative
    np.testing.assert_allclose(res.u, want, rtol=0, atol=1e-5 * max(1.0, np.abs(want).max()))


@pytest.mark.parametrize("bounds", [(-np.inf, np.inf), (-1.5, 2.0)], ids=["free", "bounded"])
def test_interval_batch_matches_per_state_solve(bounds):
    """The vectorised interval solve against the per-state one, on rows of both signs, rows
    no input moves (a = 0 with c of either sign) and infeasible intersections."""
    from cbfkit.qp import IntervalSolver, Layout

    rng = np.random.default_rng(31)
    N, nb = 400, 3
    A = rng.normal(size=(nb, N))
    A[rng.random((nb, N)) < 0.15] = 0.0
    C = rng.normal(size=(nb, N))
    K = 2.0 * rng.normal(size=N)
    solver = IntervalSolver(Layout(np.eye(1), np.array([bounds[0]]), np.array([bounds[1]]), nb, ()))
    U, feasible = solver.solve_batch(K, A, C)
    assert 0 < np.count_nonzero(~feasible) < N  # both kinds of states occur
    assert np.any((A == 0.0) & (C < 0.0)) and np.any((A == 0.0) & (C >= 0.0))
    for i in range(N):
        u, _, ok, _ = solver.solve_floats(float(K[i]), A[:, i].tolist(), C[:, i].tolist())
        assert bool(feasible[i]) == ok, i
        if ok:
            assert U[i] == pytest.approx(u, rel=1e-14, abs=1e-14), i
            assert np.all(A[:, i] * U[i] + C[:, i] >= -1e-12)
