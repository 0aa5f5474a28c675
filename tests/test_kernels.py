"""The compiled per-step arithmetic (cbfkit.qp.kernels, cbfkit.filter.qpstep) against numpy
references of what it documents, exact enumeration, and the general step."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import qp_enumerate
from qp_cases import rows_filter, rows_state

import cbfkit
from cbfkit.qp.canonical import H_CAP, Canonical
from cbfkit.qp.problem import Layout, slack_columns
from cbfkit.qp.verify import KKT, infeasibility_certified


def _layout(rng, m, nr, bounds, whiten, slack):
    P = np.diag(rng.uniform(0.2, 5.0, m)) if whiten else np.eye(m)
    lb = -rng.uniform(0.5, 3.0, m) if bounds else np.full(m, -np.inf)
    ub = rng.uniform(0.5, 3.0, m) if bounds else np.full(m, np.inf)
    cols = slack_columns(np.where(rng.random(nr) < 0.5, 10.0, np.inf), [f"r{i}" for i in range(nr)])
    return Layout(P, lb, ub, nr, cols if slack else ())


def _fill_reference(L: Layout, k, A, c):
    """The canonical form as cbfkit.qp.canonical documents it, in plain numpy."""
    m = L.m
    D = np.sqrt(np.diag(L.P))
    kb = np.clip(k, L.lb, L.ub)
    AD = A / D
    n = np.linalg.norm(AD, axis=1)
    dist = A @ kb + c
    void = (n == 0) & ~L.row_has_aux
    n = np.where(n == 0, 1.0, n)
    dist = np.where(void, np.minimum(dist, 0.0), dist) / n
    s = -min(dist.min(), 0.0)
    if L.has_bounds and not s > 0:
        width = (L.ub - L.lb) * D
        s = min(np.abs((k - kb) * D).max(), width[np.isfinite(width)].max())
    s = s if s > 0 and math.isfinite(s) else 1.0
    G = np.zeros((L.nr, m + L.na))
    G[:, :m] = np.where(void[:, None], 0.0, -AD / n[:, None])
    h = np.where(void, 0.0, dist) / s
    q = np.zeros(m + L.na)
    if L.has_bounds:
        q[:m] = 2.0 / s * (L.P @ (kb - k)) / D
    lb = np.concatenate([(L.lb - kb) * D / s, np.zeros(L.na)])
    ub = np.concatenate([(L.ub - kb) * D / s, np.full(L.na, np.inf)])
    for j, col in enumerate(L.columns):
        cs = 1 / math.sqrt(col.weight) if col.weight > 0 else n[col.rows[0]] / abs(col.coef[0])
        G[:, m + j] = -L.E[:, j] * cs / n
        q[m + j] = col.cost * cs / s
        lb[m + j] = col.lower / (s * cs)
    return {
        "q": q,
        "G": G,
        "h": np.minimum(h, H_CAP),
        "h_full": h,
        "lb": lb,
        "ub": ub,
        "s": s,
        "kb": kb,
    }


@pytest.mark.parametrize("bounds", [False, True])
@pytest.mark.parametrize("whiten", [False, True])
@pytest.mark.parametrize("slack", [False, True])
def test_canonical_fill_matches_its_documented_transformation(bounds, whiten, slack):
    rng = np.random.default_rng([bounds, whiten, slack])
    for trial in range(60):
        m, nr = int(rng.integers(1, 4)), int(rng.integers(1, 6))
        L = _layout(rng, m, nr, bounds, whiten, slack)
        cn = Canonical(L)
        A = rng.normal(size=(nr, m)) * 10.0 ** rng.integers(-3, 4, (nr, 1))
        if trial % 7 == 0:
            A[0] = 0.0  # a row no input moves
        c = rng.normal(size=nr) * 10.0 ** rng.integers(-2, 7, nr)
        k = rng.normal(size=m) * 10.0 ** rng.integers(0, 3)
        cn.fill(k, A, c)
        ref = _fill_reference(L, k, A, c)
        for name in ("q", "G", "h", "lb", "ub", "kb"):
            np.testing.assert_allclose(getattr(cn, name), ref[name], rtol=1e-13, atol=1e-300)
        assert cn.s == pytest.approx(ref["s"], rel=1e-14)
        assert cn.capped == bool((ref["h_full"] > H_CAP).any())
        np.testing.assert_array_equal(cn.upper, np.concatenate([cn.ub, cn.h]))
        np.testing.assert_array_equal(cn.lower[: cn.nz], cn.lb)
        assert np.all(cn.lower[cn.nz :] == -np.inf)


def _random_qp(rng, m, nr):
    P = np.diag(rng.uniform(0.5, 3.0, m))
    L = Layout(P, -rng.uniform(0.5, 2.0, m), rng.uniform(0.5, 2.0, m), nr, ())
    A = rng.normal(size=(nr, m))
    c = rng.normal(size=nr) + 0.5
    k = rng.normal(size=m) * 2.0
    return L, A, c, k


def _exact(L: Layout, A, c, k):
    """The optimum by enumeration over rows and bounds (``G u <= h`` form)."""
    m = L.m
    G = np.vstack([-A, np.eye(m), -np.eye(m)])
    h = np.concatenate([c, L.ub, -L.lb])
    sol = qp_enumerate(2.0 * L.P, -2.0 * L.P @ k, G, h)
    return None if sol is None else sol[0]


def test_fast_certificate_is_the_exact_optimum_and_independent_of_the_candidate():
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(300):
        m, nr = int(rng.integers(1, 4)), int(rng.integers(1, 5))
        L, A, c, k = _random_qp(rng, m, nr)
        u_star = _exact(L, A, c, k)
        if u_star is None:
            continue
        kkt = KKT(L.P, L.lb, L.ub, L.E, L.weight, L.cost, L.lower)
        a = kkt.certify(k, A, c, u_star)
        b = kkt.certify(k, A, c, u_star + 1e-9 * rng.normal(size=m))  # a perturbed candidate
        assert a is not None and b is not None
        np.testing.assert_allclose(a.v, u_star, rtol=1e-9, atol=1e-9)
        if a.active == b.active:
            np.testing.assert_array_equal(a.v, b.v)  # the same set: the same bits
        checked += 1
    assert checked > 200


def test_fast_certificate_rejects_a_wrong_candidate_set():
    # min (u - 2)^2 s.t. u <= 1: the optimum is u = 1 with the row active; a candidate at the
    # nominal (row violated) or deep inside (row inactive, multiplier would be negative) is
    # repaired by the general iteration, never certified as is
    L = Layout(np.eye(1), np.array([-10.0]), np.array([10.0]), 1, ())
    kkt = KKT(L.P, L.lb, L.ub, L.E, L.weight, L.cost, L.lower)
    A, c, k = np.array([[-1.0]]), np.array([1.0]), np.array([2.0])
    for v0 in ([2.0], [0.0], [1.0]):
        cert = kkt.certify(k, A, c, np.array(v0))
        assert cert is not None and cert.v[0] == 1.0 and cert.active == (0,)
    assert kkt.certify(k, A, c, np.array([np.nan])) is None


def test_farkas_certificate():
    M = np.array([[1.0], [-1.0]])  # u >= 1 and u <= 0
    c = np.array([-1.0, 0.0])
    lo, hi = np.array([-np.inf]), np.array([np.inf])
    assert infeasibility_certified(M, c, lo, hi, np.array([1.0, 1.0]))
    assert not infeasibility_certified(M, c, lo, hi, np.array([1.0, 0.5]))  # a != 0, unbounded
    assert not infeasibility_certified(M, c, lo, hi, np.array([0.0, 0.0]))
    assert not infeasibility_certified(M, c, lo, hi, np.array([-1.0, 1.0]))
    # feasible rows: no y certifies
    c_ok = np.array([-1.0, 2.0])
    rng = np.random.default_rng(3)
    assert not any(infeasibility_certified(M, c_ok, lo, hi, rng.random(2)) for _ in range(100))
    # with bounds: u >= 1 inside [-1, 0.5] is infeasible, by the row alone
    assert infeasibility_certified(M[:1], c[:1], np.array([-1.0]), np.array([0.5]), np.ones(1))
    # infeasible only to rounding: not certified
    assert not infeasibility_certified(M, np.array([-1.0, 1.0 - 1e-15]), lo, hi, np.ones(2))


def _general(flt, *args, **kw):
    plain, flt._plain = flt._plain, None
    try:
        return flt.solve(*args, **kw)
    finally:
        flt._plain = plain


@pytest.mark.parametrize("solver", ["daqp", "clarabel"])
def test_compiled_step_equals_the_general_step(solver):
    m, nb = 2, 4
    rng = np.random.default_rng(8)
    flt = rows_filter(m, nb, solver=solver, input_bounds=(-2.0, 2.0), on_infeasible="status")
    assert flt._plain is not None
    statuses = set()
    for trial in range(150):
        A = rng.normal(size=(nb, m))
        c = rng.normal(size=nb)
        state = rows_state(A, c, rng.normal(size=m) * 2)
        kw = {}
        if trial % 3 == 1:
            kw["u_nominal"] = rng.normal(size=m)
        if trial % 4 == 2:
            kw["margin"] = rng.uniform(0, 0.5, nb)
        a = flt.solve(state, **kw)
        b = _general(flt, state, **kw)
        assert a.status == b.status
        if a.status is cbfkit.Status.INFEASIBLE:
            # the least-violating point is found by the persistent phase-1 backend, warm from
            # its previous step: the same to its accuracy, not to the bit
            np.testing.assert_allclose(a.u, b.u, rtol=1e-9, atol=1e-9)
        else:
            np.testing.assert_array_equal(a.u, b.u)
            assert a.active == b.active
        np.testing.assert_array_equal(a.u_nominal, b.u_nominal)
        statuses.add(a.status)
    assert {cbfkit.Status.NOMINAL, cbfkit.Status.FILTERED, cbfkit.Status.INFEASIBLE} <= statuses


def test_compiled_step_with_a_known_disturbance_equals_the_general_step():
    import sympy as sp

    p1, p2 = sp.symbols("p1 p2", real=True)
    u1, u2 = sp.symbols("u1 u2", real=True)
    w = sp.Symbol("w", real=True)
    system = cbfkit.ControlAffineSystem(
        [p1, p2], [u1, u2], f=[0, 0], g=[[1, 0], [0, 1]], disturbances=[w], e=[[1], [0.5]]
    )
    flt = cbfkit.SafetyFilter(
        system,
        [cbfkit.Barrier(1 - p1**2 - p2**2, alpha=1.0, name="disc")],
        nominal=[1 - p1, 2 - p2],
        solver="daqp",
        disturbance="known",
        input_bounds=(-3.0, 3.0),
    )
    assert flt._plain is not None
    rng = np.random.default_rng(4)
    seen = set()
    for _ in range(100):
        state = rng.uniform(-0.7, 0.7, 2)
        wv = rng.normal(size=1)
        a = flt.solve(state, w=wv)
        b = _general(flt, state, w=wv)
        assert a.status == b.status
        np.testing.assert_array_equal(a.u, b.u)
        seen.add(a.status)
    assert cbfkit.Status.FILTERED in seen
    with pytest.raises(cbfkit.DimensionError, match="pass w"):
        flt.solve(np.zeros(2))
