"""cbfkit's compiled dual active-set backend and the one-call filter step built on it."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import qp_enumerate
from qp_cases import rows_filter, rows_state

import cbfkit
from cbfkit.errors import SolverNotFound
from cbfkit.qp import registry
from cbfkit.qp.backends import make
from cbfkit.qp.backends.base import CLAIMS_INFEASIBLE, FAILED, LIMIT, SOLVED
from cbfkit.qp.backends.goldfarb_idnani import (
    GI_INFEASIBLE,
    GI_LIMIT,
    GI_NONFINITE,
    gi_solve,
    workspace,
)


def _as_rows(G, h, lb, ub):
    """The bounds as rows, for the enumeration reference."""
    n = G.shape[1]
    rows, rhs = [G], [h]
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1.0
        if np.isfinite(ub[j]):
            rows.append(e[None])
            rhs.append([ub[j]])
        if np.isfinite(lb[j]):
            rows.append(-e[None])
            rhs.append([-lb[j]])
    return np.vstack(rows), np.concatenate(rhs)


def _solve(H, q, G, h, lb, ub, max_iter=1000):
    J0 = np.ascontiguousarray(np.linalg.inv(np.linalg.cholesky(H)).T)
    fs, iw = workspace(H.shape[0], G.shape[0])
    x, y = np.empty(H.shape[0]), np.empty(G.shape[0])
    code = gi_solve(J0, q, G, h, lb, ub, max_iter, x, y, fs, iw)
    return code, x, y


def _random_qp(rng, k):
    n = int(rng.integers(1, 5))
    nr = int(rng.integers(1, 8))
    B = rng.normal(size=(n, n))
    H = B @ B.T + 0.2 * np.eye(n) if k % 2 else 2.0 * np.eye(n)
    q = 3.0 * rng.normal(size=n)
    G = rng.normal(size=(nr, n))
    G /= np.linalg.norm(G, axis=1)[:, None]
    if nr > 1 and k % 5 == 0:
        G[1] = G[0]  # duplicated row
    if nr > 1 and k % 7 == 0:
        G[1] = -G[0]  # opposed rows
    h = 0.3 * rng.normal(size=nr) + 0.3
    lb = np.where(rng.random(n) < 0.5, -2.0 * rng.random(n), -np.inf)
    ub = np.where(rng.random(n) < 0.5, 2.0 * rng.random(n), np.inf)
    if k % 11 == 0:
        lb[0] = ub[0] = 0.3  # a fixed variable: both bounds active
    return H, q, G, h, lb, ub


def test_kernel_matches_active_set_enumeration():
    rng = np.random.default_rng(7)
    solved = infeasible = 0
    for k in range(400):
        H, q, G, h, lb, ub = _random_qp(rng, k)
        code, x, y = _solve(H, q, G, h, lb, ub)
        ref = qp_enumerate(H, q, *_as_rows(G, h, lb, ub))
        if ref is None:
            assert code == GI_INFEASIBLE, (k, code)
            infeasible += 1
            continue
        z_ref, _ = ref
        assert code >= 0, (k, code)
        assert np.abs(x - z_ref).max() <= 1e-9 * (1.0 + np.abs(z_ref).max()), k
        # the rows' multipliers satisfy stationarity with the bounds' (from the residual)
        assert np.all(y >= 0.0)
        assert np.all(y[G @ x - h < -1e-9] == 0.0)
        solved += 1
    assert solved >= 200 and infeasible >= 20


def test_kernel_reports_limit_and_nonfinite_data():
    H = 2.0 * np.eye(2)
    q = np.array([-4.0, -4.0])
    G = np.array([[1.0, 0.0], [0.0, 1.0]])
    h = np.array([0.5, 0.5])
    lb, ub = np.full(2, -np.inf), np.full(2, np.inf)
    assert _solve(H, q, G, h, lb, ub)[0] == 2  # two rows become active, one iteration each
    assert _solve(H, q, G, h, lb, ub, max_iter=1)[0] == GI_LIMIT
    assert _solve(H, q, G, np.array([0.5, np.nan]), lb, ub)[0] == GI_NONFINITE
    assert _solve(H, np.array([np.inf, 0.0]), G, h, lb, ub)[0] == GI_NONFINITE


def test_backend_outcomes_and_options():
    H = 2.0 * np.eye(2)
    G = np.array([[1.0, 0.0], [-1.0, 0.0]])
    lb, ub = np.full(2, -np.inf), np.full(2, np.inf)
    b = make("goldfarb_idnani", H, 2)
    # z1 <= -1 and z1 >= -2 from the unconstrained minimum 0: row 0 active, 2 z1 + y0 = 0
    z, y, outcome, _raw, it, _dt = b.attempt(np.zeros(2), G, np.array([-1.0, 2.0]), lb, ub)
    assert outcome == SOLVED and it == 1 and np.allclose(z, [-1.0, 0.0])
    assert np.allclose(y, [2.0, 0.0])
    # z1 <= -1 and z1 >= 1: no point
    att = b.attempt(np.zeros(2), G, np.array([-1.0, -1.0]), lb, ub)
    assert att[2] == CLAIMS_INFEASIBLE and att[3] == "infeasible (no step)"
    sol = b.solve(np.zeros(2), G, np.array([-1.0, -1.0]), lb, ub)
    assert sol.status == "infeasible"  # certified by the least violation, like any backend
    limited = make("goldfarb_idnani", H, 2, {"max_iter": 1})
    q = np.array([-4.0, -4.0])
    G2 = np.eye(2)
    assert limited.attempt(q, G2, np.array([0.5, 0.5]), lb, ub)[2] == LIMIT
    assert b.attempt(q, G2, np.array([0.5, np.nan]), lb, ub)[2] == FAILED
    with pytest.raises(ValueError, match=r"max_iter = -1\. It is a non-negative integer"):
        make("goldfarb_idnani", H, 2, {"max_iter": -1})
    with pytest.raises(ValueError, match=r"needs a positive definite Hessian.*'daqp'"):
        make("goldfarb_idnani", np.diag([2.0, 0.0]), 2)


def test_auto_picks_it_without_slack_and_another_backend_with_slack():
    bounds = (np.full(2, -2.0), np.full(2, 2.0))
    assert rows_filter(2, 3, solver="auto", input_bounds=bounds).solver == "goldfarb_idnani"
    soft = rows_filter(2, 3, solver="auto", input_bounds=bounds, slack=10.0)
    assert soft.solver == registry.AUTO_ORDER[1] and not registry.info(soft.solver).definite
    with pytest.raises(SolverNotFound, match=r"needs a positive definite Hessian.*l1 slack"):
        rows_filter(2, 3, solver="goldfarb_idnani", input_bounds=bounds, slack=10.0)


def test_one_call_step_equals_the_pipeline_chain():
    """The compiled step (rows, fill, solve, certificate in one call) returns what the chain
    of :class:`cbfkit.qp.pipeline.QPSolver` returns, state by state, and is the path taken."""
    bounds = (np.full(3, -1.0), np.full(3, 1.5))
    P = np.diag([1.0, 4.0, 0.25])
    kw = {"input_bounds": bounds, "weight": P, "on_infeasible": "status"}
    one = rows_filter(3, 5, solver="goldfarb_idnani", **kw)
    chain = rows_filter(3, 5, solver="goldfarb_idnani", **kw)
    assert one._plain.solves
    chain._plain.solves = False  # prestep only: the chain solves and certifies
    rng = np.random.default_rng(3)
    seen = {s: 0 for s in cbfkit.Status}
    for _ in range(300):
        A = rng.normal(size=(5, 3))
        c = rng.normal(size=5) + 1.5
        k = rng.normal(size=3)
        x = rows_state(A, c, k)
        r1 = one.solve(x)
        r2 = chain.solve(x) if r1.status.ok else None
        seen[r1.status] += 1
        if r2 is None:
            continue
        assert r1.status == r2.status
        np.testing.assert_array_equal(r1.u, r2.u)
        assert r1.active == r2.active
        if r1.status is cbfkit.Status.FILTERED:
            assert r1.iterations >= 1
            assert (A @ r1.u + c).min() >= -1e-9 * (np.abs(c) + np.abs(A) @ np.abs(r1.u)).max()
    assert seen[cbfkit.Status.FILTERED] >= 100 and seen[cbfkit.Status.NOMINAL] >= 5
    # a u_nominal override and a margin take the same one-call path
    A, c, k = rng.normal(size=(5, 3)), np.abs(rng.normal(size=5)), np.zeros(3)
    x = rows_state(A, c, k)
    kn = np.array([3.0, -3.0, 0.5])
    mg = np.full(5, 0.1)
    r1, r2 = one.solve(x, kn, margin=mg), chain.solve(x, kn, margin=mg)
    np.testing.assert_array_equal(r1.u, r2.u)
    assert r1.status == r2.status


@pytest.mark.parametrize("bounded", [True, False])
def test_compiled_least_violation_equals_the_general_phase(bounded):
    """An infeasible step certified by the compiled link (cbfkit.qp.least_violation, in the
    same call as the solve) gives the general least-violation phase's answer, status and
    reason; with unbounded inputs the Farkas multipliers need the projection."""
    kw = {"on_infeasible": "status", "weight": np.diag([1.0, 2.0, 0.5])}
    if bounded:
        kw["input_bounds"] = (np.full(3, -1.0), np.full(3, 1.0))
    one = rows_filter(3, 5, solver="goldfarb_idnani", **kw)
    chain = rows_filter(3, 5, solver="goldfarb_idnani", **kw)
    chain._one_call = None
    chain._plain.solves = False
    chain._solver._lv = None  # the general phase: BVLS, Farkas in numpy, relaxed re-solve
    rng = np.random.default_rng(11 + bounded)
    linked = infeasible = 0
    for _ in range(200):
        A = rng.normal(size=(5, 3))
        if not bounded:  # opposed rows: infeasible without bounds
            A[1] = -A[0] * rng.uniform(0.5, 2.0)
        c = rng.normal(size=5) - 1.0
        x = rows_state(A, c, rng.normal(size=3))
        one._one_call._info[1] = 0.0
        r1, r2 = one.solve(x), chain.solve(x)
        assert r1.status == r2.status, (r1, r2)
        if r1.status is not cbfkit.Status.INFEASIBLE:
            continue
        infeasible += 1
        linked += one._one_call._info[1] > 0.0 and r1.iterations > 0
        assert np.abs(r1.u - r2.u).max() <= 1e-8 * max(1.0, np.abs(r2.u).max())
        assert "Farkas certificate" in r1.message
        if bounded:
            assert np.all(r1.u >= -1.0) and np.all(r1.u <= 1.0)
    assert infeasible >= 30 and linked >= 0.5 * infeasible


def test_the_one_call_certificate_refuses_wrong_answers():
    """The certificate inside the one-call step (kernels.certify_step) given the solver's
    answer scaled, zeroed, stale or not finite: it refuses it, or returns the exact optimum
    (its polish is a function of the step and the active set), never another point."""
    from cbfkit.qp import kernels
    from cbfkit.qp.verify import ROUND_RTOL

    bounds = (np.full(3, -2.0), np.full(3, 2.0))
    flt = rows_filter(3, 4, solver="goldfarb_idnani", input_bounds=bounds, on_infeasible="status")
    sol = flt._solver
    cn, K = sol.canon, sol.kkt
    fs, ins = kernels.certify_scratch(4, 3)
    fs = np.concatenate([np.zeros(3), fs])
    rng = np.random.default_rng(5)
    previous = None
    refused = exact = 0
    for _ in range(150):
        A, c, k = rng.normal(size=(4, 3)), rng.normal(size=4), 2.0 * rng.normal(size=3)
        res = flt.solve(rows_state(A, c, k))
        if res.status is not cbfkit.Status.FILTERED:
            continue
        cn.fill(k, A, c)
        z = (res.u - cn.kb) * cn.D / cn.s  # the canonical answer
        faults = [1.5 * z, np.zeros(3), z + 0.3, np.full(3, np.nan)]
        if previous is not None:
            faults.append(previous)
        previous = z
        for bad in faults:
            v, act = np.empty(3), np.zeros(7, dtype=np.int64)
            count = kernels.certify_step(
                bad,
                cn.kb,
                cn.cs,
                cn.Dinv,
                cn.scalars,
                cn.whiten,
                k,
                A,
                c,
                K._kc,
                K._dims,
                sol._E,
                ROUND_RTOL,
                v,
                act,
                fs,
                ins,
            )
            if count < 0:
                refused += 1
                continue
            exact += 1
            assert np.abs(v - res.u).max() <= 1e-12 * max(1.0, np.abs(res.u).max())
    assert refused >= 100 and exact >= 1


def test_auto_passes_over_a_hessian_it_cannot_factor():
    from cbfkit.qp.problem import Layout
    from cbfkit.qp.solver import make_solver

    P = np.array([[1.0, 1.0], [1.0, 1.0]])  # singular: no Cholesky factor
    layout = Layout(P, np.full(2, -1.0), np.full(2, 1.0), 2, ())
    assert make_solver("auto", layout).name == registry.AUTO_ORDER[1]
    with pytest.raises(ValueError, match=r"could not be factored"):
        make_solver("goldfarb_idnani", layout)


def test_violated_void_row_is_certified_infeasible():
    """Long profile: a row no input moves (0 >= 1) beside two satisfiable rows, tiny weight and
    no bounds; the general phase had no phase-1 backend for this solver and said FAILED."""
    from qp_cases import make_case

    case = make_case(
        [[-3.0, -3.0], [0.0, 0.0], [-3.0, -3.0]],
        [-3.0, -1.0, -2.0],
        [-3.0, -3.0],
        P=[[1e-6, 0.0], [0.0, 1e-6]],
    )
    for solver in ("goldfarb_idnani", "daqp"):
        res = case.filter(solver).solve(case.state())
        assert res.status is cbfkit.Status.INFEASIBLE, (solver, res)
        assert "Farkas certificate (margin 1 of its terms)" in res.message
        np.testing.assert_allclose(res.u, [-3.0, -3.0])  # the nominal meets the movable rows


def test_least_violating_point_on_a_bound_the_priced_point_only_nears():
    """Long profile (solve_batch): u >= 2 with u <= 0.5 and k = -1.5e10, no lower bound. The
    priced QP's point stays 2e-9 inside the bound (canonical units), and the map back from the
    centre at -1.5e10 rounded it to 0.49999809: not least-violating by 2.5e-6 relative."""
    from qp_cases import make_case, problems, reference

    from cbfkit.qp.backends import NATIVE

    case = make_case([[1.0]], [-2.0], [-1.5e10], lo=-np.inf, hi=0.5)
    # every native backend: the general phase's phase-1 point had the same rounding
    for solver in (s for s in NATIVE if s in cbfkit.solvers()):
        res = case.build(solver).solve(case.state())
        assert res.status is cbfkit.Status.INFEASIBLE, solver
        assert res.u.tolist() == [0.5], solver
        assert problems(case, res, reference(case)) == [], solver


def test_void_row_beside_rows_the_least_squares_point_meets():
    """Long profile (solve_batch): 0 >= 1 beside two rows the nominal violates but an input
    meets. The priced QP leaves those rows violated by O(|q| / rho); the link re-solves the QP
    with only the violations beyond that resolution relaxed and certifies the void row's
    contradiction in the same call."""
    from qp_cases import make_case, problems, reference

    case = make_case(
        [[1.7e-6, 1.7e-6], [1.7e-3, 1.7e-3], [0.0, 0.0], [0.0, 0.0]],
        [-1e-6, 2999.999, 1.0, -1.0],
        [-2.0, 1.0],
    )
    flt = case.build("goldfarb_idnani")
    res = flt.solve(case.state())
    assert res.status is cbfkit.Status.INFEASIBLE
    assert problems(case, res, reference(case)) == []
    # the compiled link decided it (a fresh filter: its price was 0 before)
    assert flt._solver._lv[3][1] > 0.0


def _metric_parallel_case():
    """Weights 1e6 / 1e-6 / 1e-6: two independent rows nearly parallel in the QP's metric."""
    from qp_cases import make_case

    rows = [[-3.0, -3.0, 1.7], [-3.0, -0.5, -3.0], [-3.0, -3.0, 1.7], [-3.0, -3.0, 1.7]]
    return make_case(
        rows,
        [2.0, 0.3, 2.0, 2.0],
        [1.7, -3.0, -3.0],
        P=np.diag([1e6, 1e-6, 1e-6]),
        lo=[-1.0, -0.5, -1.0],
        hi=[1.0, 0.5, 1.0],
    )


def test_rows_nearly_parallel_in_the_metric_are_certified():
    """Long profile: weights 1e6 / 1e-6 / 1e-6 make two independent rows nearly parallel in
    the QP's metric (both move u3 almost only). The solver's answer was exact, but the polish
    solved the rows' Gram matrix (condition squared, 1e12), skipped one row as dependent and
    refused the answer: FAILED on a feasible QP. It orthogonalises the rows now."""
    from qp_cases import problems, reference

    case = _metric_parallel_case()
    res = case.build("goldfarb_idnani").solve(case.state())
    assert res.status is cbfkit.Status.FILTERED
    assert problems(case, res, reference(case)) == []


def test_a_definite_qp_another_backend_cannot_certify_is_answered_by_the_exact_solver():
    """Long profile: on the weights 1e6 / 1e-6 / 1e-6 case DAQP claims infeasibility and its
    chain certified nothing (FAILED on a feasible QP). Its least-violation phase now answers it
    (the exact iteration no longer stalls on a step of one ulp); with that link taken away, the
    last links include cbfkit's exact dual active-set solver on the same canonical data,
    verified like any answer, with the one-time warning that another solver answered."""
    from qp_cases import problems, reference

    case = _metric_parallel_case()
    ref = reference(case)
    with warnings.catch_warnings():
        warnings.simplefilter("error", cbfkit.CBFKitWarning)
        res = case.build("daqp").solve(case.state())
    assert res.status is cbfkit.Status.FILTERED
    assert problems(case, res, ref) == []
    flt = case.build("daqp")
    flt._solver._least_violation = lambda *args: None  # the chain finds nothing
    with pytest.warns(
        cbfkit.CBFKitWarning, match=r"'daqp' gave no verified answer.*answered by goldfarb_idnani"
    ):
        res = flt.solve(case.state())
    assert res.status is cbfkit.Status.FILTERED
    assert problems(case, res, ref) == []
