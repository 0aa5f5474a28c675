"""Regression tests of "no silent wrong answer": one test (or a few) per minimal case of items
1-11, named after the item, through the public API (``cbfkit.SafetyFilter``, ``cbfkit.simulate``,
the symbolic constructors).

The exact reference and the checks are in ``qp_cases`` (rows filters whose QP is set directly;
exact active-set solutions re-solved in rational arithmetic; safety judged in each row's own
units). The native-solver faults of items 4 and 9 are injected with ``qp_cases.inject``.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import sympy as sp
from conftest import is_tested_backend, require_slack
from qp_cases import (
    OK,
    alarm,
    fault_problems,
    inject,
    make_case,
    problems,
    reference,
    rows_filter,
    solve_case,
)

import cbfkit
from cbfkit import Status

INF = math.inf
# generic backends outside conftest.TESTED_GENERIC only with CBFKIT_TEST_GENERIC=all (slow ones,
# e.g. the JAX-based qpax, would make the suite take many minutes wherever they are installed)
QP_BACKENDS = tuple(
    s for s in cbfkit.solvers() if s not in ("closed_form", "interval") and is_tested_backend(s)
)
NATIVE = tuple(s for s in ("daqp", "osqp", "clarabel", "proxqp", "piqp") if s in cbfkit.solvers())
ALL = tuple(
    s for s in cbfkit.solvers() if s in ("auto", "closed_form", "interval") or is_tested_backend(s)
)


@pytest.fixture(autouse=True)
def _quiet_fallback_warnings():
    with warnings.catch_warnings(), alarm(120, "a regression test"):
        warnings.simplefilter("ignore", cbfkit.CBFKitWarning)
        yield


def _assert_right(case, res, ref=None):
    found = problems(case, res, ref)
    assert not found, "\n".join(found)


# --- item 1: a large nominal input ------------------------------------------------------------


@pytest.mark.parametrize("k", [1e8, 1e10, 1e12, -1e12])
@pytest.mark.parametrize("solver", QP_BACKENDS)
def test_item1_huge_nominal_is_never_unsafe(solver, k):
    """Two inputs, bounds +-5, one barrier u1 + u2 <= 1, a nominal of 1e8..1e12: the answer is
    the exact optimum, safe in the row's own units, whatever the nominal's magnitude."""
    case = make_case([[-1.0, -1.0]], [1.0], [k, k], lo=-5, hi=5)
    res = solve_case(case, solver)
    _assert_right(case, res)
    G, h = case.filter(solver).constraints(case.state())
    assert float((G @ res.u - h)[0]) <= 1e-6 * (1 + np.abs(G) @ np.abs(res.u))[0]


@pytest.mark.parametrize("solver", QP_BACKENDS)
def test_item1_huge_nominal_in_flt_call_and_override(solver):
    """The same through ``flt(x)`` and ``flt.solve(x, u_nominal=...)`` (the issue's call)."""
    case = make_case([[1.0, -2.0]], [-3.0], [0.0, 0.0], lo=-5, hi=5)
    flt = case.filter(solver)
    res = flt.solve(case.state(), u_nominal=[1e10, 1e10])
    big = make_case(case.A, case.c, [1e10, 1e10], lo=-5, hi=5)
    _assert_right(big, res)
    flt_big = big.filter(solver)  # the nominal 1e10 from the state: flt(x) and solve(x)
    res_big = flt_big.solve(big.state())
    _assert_right(big, res_big)
    _assert_right(big, res_big._replace(u=flt_big(big.state())))


# --- item 2: contradicting barriers -------------------------------------------------------------


@pytest.mark.parametrize("solver", QP_BACKENDS)
def test_item2_contradicting_barriers_are_infeasible(solver):
    """u1 >= 1e6, u2 >= 1, u2 <= 0.999: no input exists; the step is INFEASIBLE (never FILTERED
    with both u2 rows violated), and the input is the least-violating one."""
    case = make_case([[1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], [-1e6, -1.0, 0.999], [0.0, 0.0])
    ref = reference(case)
    assert not ref.feasible
    res = solve_case(case, solver)
    assert res.status is Status.INFEASIBLE, (res.status, res.u)
    _assert_right(case, res, ref)
    flt = rows_filter(2, 3, solver=solver)  # on_infeasible="raise" (the default)
    with pytest.raises(cbfkit.InfeasibleError, match="no input satisfies"):
        flt.solve(case.state())


# --- item 3: false INFEASIBLE, far-from-least-violating INFEASIBLE ----------------------------

_P3 = np.diag([1e-6, 1e6, 1.0])
ITEM3 = {
    # rows with an interior point at margin 0.23 (in the rows' norms), weight diag(1e-6, 1e6, 1)
    "failed": (
        [[2.041, -2.556, 0.418], [-0.568, -0.453, -0.216], [-2.02, -0.232, -0.865]],
        [1.022, 0.225, 0.594],
        [9.969, 0.677, -1.058],
    ),
    "suboptimal": (
        [[-0.391, 0.482, -0.239], [0.958, -0.2, 0.024], [1.546, 0.545, -0.505]],
        [0.535, -0.135, 0.333],
        [-0.549, 1.622, 5.805],
    ),
}


@pytest.mark.parametrize("name", ITEM3)
@pytest.mark.parametrize("solver", QP_BACKENDS)
def test_item3_ill_conditioned_weight_feasible_qp_is_solved(solver, name):
    """A QP with an interior point, weight diag(1e-6, 1e6, 1) and bounds +-1: never INFEASIBLE
    or FAILED, and the exact optimum."""
    A, c, k = ITEM3[name]
    case = make_case(A, c, k, P=_P3, lo=-1, hi=1)
    ref = reference(case)
    assert ref.feasible
    res = solve_case(case, solver)
    assert res.status in OK, (res.status, res.u)
    _assert_right(case, res, ref)


@pytest.mark.parametrize("c0", [1.0, 0.0, -1.0])
@pytest.mark.parametrize("solver", ALL)
def test_item3_row_no_input_can_move(solver, c0):
    """A row with A_i = 0 holds or fails whatever the input: satisfied (c_i >= 0), the QP is the
    QP of the other rows (never INFEASIBLE); violated (c_i < 0), it is INFEASIBLE, and the input
    is least-violating for the other rows."""
    m = 1 if solver == "interval" else 2
    nb = 1 if solver == "closed_form" else 2
    A = np.zeros((nb, m))
    A[-1, 0] = 1.0
    c = np.array([c0, -1.0])[-nb:] if nb == 2 else np.array([-1.0])
    if nb == 1:  # closed_form: the single row is the void one
        A[:] = 0.0
        c = np.array([c0])
    case = make_case(A, c, np.zeros(m))
    ref = reference(case)
    res = solve_case(case, solver)
    assert (res.status is Status.INFEASIBLE) == (not ref.feasible), (res.status, ref)
    _assert_right(case, res, ref)


@pytest.mark.parametrize("solver", ALL)
def test_item3_infeasible_input_is_least_violating(solver):
    """Infeasible rows under an ill-conditioned weight: the input is least-violating (cbfkit's
    definition: squared violations in the sqrt(diag P)-scaled metric), not up to 12x off."""
    m = 1 if solver == "interval" else 2
    if m == 1:
        case = make_case([[1.0], [-1.0], [1e-3]], [-2.0, 1.0, -5e-3], [0.0], P=[[1e-6]])
    else:
        A = [[1.0, 1.0], [-1.0, -1.0], [1.0, -3.0]]
        case = make_case(A, [-2.0, 1.0, 0.5], [0.3, -0.7], P=np.diag([1e-6, 1e6]), lo=-3, hi=3)
    if not case.applies(solver):
        pytest.skip(f"{solver} does not apply to this shape")
    ref = reference(case)
    assert not ref.feasible
    res = solve_case(case, solver)
    assert res.status is Status.INFEASIBLE
    _assert_right(case, res, ref)


# --- item 4: optimality, not only feasibility ---------------------------------------------------

_CASE4 = make_case([[1.0, 1.0], [1.0, -1.0]], [-1.0, -0.5], [0.0, 0.0], lo=-5, hi=5)
_CASE4B = make_case([[1.0, 1.0], [1.0, -1.0]], [-2.0, -0.5], [0.0, 0.0], lo=-5, hi=5)


@pytest.mark.parametrize("fault", ["scaled", "stale"])
@pytest.mark.parametrize("backend", NATIVE)
def test_item4_scaled_or_stale_native_answer_is_not_accepted(monkeypatch, backend, fault):
    """A native "solved" answer scaled by 1.5 (still feasible) or the previous step's answer is
    caught by the optimality check: the result is the optimum, or FAILED, never the wrong u."""
    inject(monkeypatch, backend, fault)
    flt = _CASE4.build(backend)
    for case in (_CASE4, _CASE4B, _CASE4):
        found = fault_problems(case, flt.solve(case.state()))
        assert not found, "\n".join(found)


@pytest.mark.parametrize("solver", ["quadprog", "cvxopt", "ecos", "highs"])
def test_item4_generic_path_returns_the_optimum(solver):
    """The generic qpsolvers path (cvxopt returned u2 = 288 instead of 1) gives the optimum."""
    if solver not in cbfkit.solvers():
        pytest.skip(f"{solver} is not installed")
    case = make_case(
        [[1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, 1.0]], [-1.0, -1.0, 3.0, -2.5], [0.0, 0.0]
    )
    _assert_right(case, solve_case(case, solver))


_SLACK4 = make_case(
    [[1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], [-2.0, -1.0, 0.5], [0.0, 0.0], lo=-3, hi=3, rho=4.0
)


@pytest.mark.parametrize("solver", QP_BACKENDS)
def test_item4_slack_answer_is_exact_and_repeatable(solver):
    """With slack, the answer is the exact l1 optimum (not O(1) off), and a second solve of the
    same state gives the same answer (daqp did not)."""
    require_slack(solver)
    ref = reference(_SLACK4)
    assert ref.feasible and ref.sigma.max() > 0
    flt = _SLACK4.filter(solver)
    first = flt.solve(_SLACK4.state())
    second = flt.solve(_SLACK4.state())
    _assert_right(_SLACK4, first, ref)
    _assert_right(_SLACK4, second, ref)
    assert first.status is Status.RELAXED
    np.testing.assert_allclose(second.u, first.u, rtol=0, atol=1e-9)


# --- item 5: non-finite nominal inputs in solve_batch -------------------------------------------


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("solver", ALL)
def test_item5_solve_batch_nonfinite_nominal_is_an_error(solver, bad):
    """NaN or inf nominal inputs are refused with the batch index, never NaN u as FILTERED."""
    m = 1 if solver == "interval" else 2
    nb = 1 if solver == "closed_form" else 2
    flt = rows_filter(m, nb, solver=solver, on_infeasible="status")
    A = np.ones((nb, m))
    X = np.stack([make_case(A, -np.ones(nb), np.zeros(m)).state()] * 3)
    K = np.zeros((3, m))
    K[1, 0] = bad
    with pytest.raises(cbfkit.DimensionError, match=r"(?s)(?=.*batch index 1)(?=.*not finite)"):
        flt.solve_batch(X, u_nominal=K, return_status=True)
    with pytest.raises(cbfkit.DimensionError, match="not finite"):
        flt.solve(X[1], u_nominal=K[1])


# --- item 6: infinite bound pairs ---------------------------------------------------------------


@pytest.mark.parametrize(
    "bounds", [(-INF, -INF), (INF, INF), ([-1.0, INF], [1.0, INF]), ([-INF, -1], [-INF, 1])]
)
@pytest.mark.parametrize("solver", [s for s in ALL if s != "closed_form"])  # it takes no bounds
def test_item6_bounds_that_admit_no_finite_input_are_refused(solver, bounds):
    """``input_bounds=(-inf, -inf)`` or ``(inf, inf)`` (for any input) admit no finite input:
    refused at construction with the value and the fix, never u = -inf as FILTERED."""
    lo, hi = bounds
    m = 1 if solver == "interval" else 2
    if m == 1:  # the input whose bounds are the infinite pair
        lo, hi = np.broadcast_to(lo, (2,)), np.broadcast_to(hi, (2,))
        j = int(np.flatnonzero(np.isinf(lo) & (lo == hi))[0])
        lo, hi = lo[j : j + 1], hi[j : j + 1]
    with pytest.raises(cbfkit.ParameterError, match=r"(?i)input_bounds.*(finite|inf)"):
        rows_filter(m, 1, solver=solver, input_bounds=(lo, hi))


# --- item 7: strings are never evaluated --------------------------------------------------------


def _payload(path) -> str:
    """A string that, if evaluated by sympify, writes ``path`` and would return a number."""
    return f"__import__('pathlib').Path({str(path)!r}).write_text('ran') and 0 or x"


@pytest.fixture
def sym():
    x, y = sp.symbols("x y", real=True)
    u, w = sp.symbols("u w", real=True)
    return x, y, u, w


def _builders(sym, s):
    x, y, u, w = sym
    plant = cbfkit.ControlAffineSystem([x, y], [u], f=[y, 0], g=[[0], [1]])
    dplant = cbfkit.ControlAffineSystem(
        [x, y], [u], f=[y, 0], g=[[0], [1]], disturbances=[w], e=[[0], [1]]
    )
    bar = cbfkit.Barrier(1 - x, alpha=[1, 1])
    return {
        "f": lambda: cbfkit.ControlAffineSystem([x, y], [u], f=[y, s], g=[[0], [1]]),
        "g": lambda: cbfkit.ControlAffineSystem([x, y], [u], f=[y, 0], g=[[0], [s]]),
        "e": lambda: cbfkit.ControlAffineSystem(
            [x, y], [u], f=[y, 0], g=[[0], [1]], disturbances=[w], e=[[0], [s]]
        ),
        "from_equations": lambda: cbfkit.ControlAffineSystem.from_equations([y, s], [x, y], [u]),
        "Barrier": lambda: cbfkit.Barrier(s),
        "Estimated": lambda: cbfkit.SafetyFilter(
            dplant, bar, nominal=0, disturbance=cbfkit.Estimated([s])
        ),
        "nominal": lambda: cbfkit.SafetyFilter(plant, bar, nominal=[s]),
        "alpha_result": lambda: cbfkit.Barrier(1 - x, alpha=[lambda _s: s, 1]),
    }


@pytest.mark.parametrize(
    "where",
    ["f", "g", "e", "from_equations", "Barrier", "Estimated", "nominal", "alpha_result"],
)
def test_item7_crafted_string_is_refused_and_runs_nothing(sym, tmp_path, where):
    """A string that would write a file if evaluated is refused with ExpressionError (which
    shows how to write the expression) and the file is not written."""
    target = tmp_path / "pwned.txt"
    build = _builders(sym, _payload(target))[where]
    with pytest.raises(cbfkit.ExpressionError, match=r"string.*(?i:sympy)"):
        build()
    assert not target.exists(), f"{where}: the string was evaluated"


def test_item7_estimated_refuses_strings_at_construction(tmp_path):
    """``Estimated("...")`` and ``Estimated(["..."])`` fail where they are written."""
    target = tmp_path / "pwned.txt"
    with pytest.raises(cbfkit.ExpressionError, match="string"):
        cbfkit.Estimated(_payload(target))
    with pytest.raises(cbfkit.ExpressionError, match="string"):
        cbfkit.Estimated([_payload(target)])
    assert not target.exists()


# --- item 8: piecewise inputs in from_equations -------------------------------------------------


@pytest.mark.parametrize(
    "make, term",
    [
        (lambda x, u: sp.Max(u, 0) + u, "Max"),
        (lambda x, u: sp.Abs(u), "Abs"),
        (lambda x, u: sp.sign(u) * u, "sign"),
        (lambda x, u: sp.Piecewise((u, u > 0), (2 * u, True)), "Piecewise"),
        (lambda x, u: sp.Heaviside(u), "Heaviside"),
        (lambda x, u: x + sp.Min(u, 1), "Min"),
    ],
)
def test_item8_piecewise_input_is_not_affine(make, term):
    """``Max(u, 0) + u`` and the like enter non-smoothly: NotControlAffineError naming the
    term, never a wrong g."""
    x, v, u = sp.symbols("x v u", real=True)
    with pytest.raises(cbfkit.NotControlAffineError, match=rf"(?s){term}.*u"):
        cbfkit.ControlAffineSystem.from_equations([v, make(x, u)], [x, v], [u])


def test_item8_piecewise_disturbance_is_not_affine():
    x, v, u, w = sp.symbols("x v u w", real=True)
    with pytest.raises(cbfkit.NotControlAffineError, match=r"(?s)Abs.*w"):
        cbfkit.ControlAffineSystem.from_equations([v, u + sp.Abs(w)], [x, v], [u], [w])


@pytest.mark.parametrize(
    "make, g_expected",
    [
        (lambda x, u: u * x, lambda x: x),
        (lambda x, u: sp.sin(x) * u, lambda x: sp.sin(x)),
        (lambda x, u: sp.Abs(x) * u + sp.Max(x, 0), lambda x: sp.Abs(x)),
        (lambda x, u: sp.Piecewise((u, x > 0), (2 * u, True)), None),
        (lambda x, u: (u + x) ** 2 - u**2, lambda x: 2 * x),
    ],
)
def test_item8_affine_inputs_still_accepted(make, g_expected):
    """Inputs multiplied by any function of the state (even a non-smooth one) are affine."""
    x, v, u = sp.symbols("x v u", real=True)
    plant = cbfkit.ControlAffineSystem.from_equations([v, make(x, u)], [x, v], [u])
    expected = make(x, u).diff(u).subs(u, 0) if g_expected is None else g_expected(x)
    assert sp.simplify(plant.g[1, 0] - expected) == 0
    assert sp.simplify(plant.xdot[1] - make(x, u)) == 0


# --- item 9: native failures never escape raw, never hide a feasible point -----------------------


@pytest.mark.parametrize("fault", ["short", "long", "nan"])
@pytest.mark.parametrize("backend", NATIVE)
def test_item9_wrong_shaped_native_answer(monkeypatch, backend, fault):
    """A native answer of the wrong shape (or NaN) is SolverError or status FAILED, or is
    replaced by the correct answer; never a raw ValueError/TypeError from numpy."""
    inject(monkeypatch, backend, fault)
    flt = _CASE4.build(backend)
    try:
        res = flt.solve(_CASE4.state())
    except cbfkit.SolverError:
        return
    found = fault_problems(_CASE4, res)
    assert not found, "\n".join(found)


@pytest.mark.parametrize("backend", NATIVE)
def test_item9_solver_error_does_not_escape_status_mode(monkeypatch, backend):
    """With ``on_infeasible="status"`` a native exception is a result (FAILED, or the correct
    answer from a fallback), not a SolverError."""
    inject(monkeypatch, backend, "raise")
    flt = _CASE4.build(backend)  # on_infeasible="status"
    res = flt.solve(_CASE4.state())
    found = fault_problems(_CASE4, res)
    assert not found, "\n".join(found)


@pytest.mark.parametrize("backend", NATIVE)
def test_item9_solver_error_raised_in_raise_mode(monkeypatch, backend):
    """With the default ``on_infeasible="raise"`` the failure is SolverError (chained), or the
    correct answer from the fallback."""
    inject(monkeypatch, backend, "raise")
    flt = rows_filter(2, 2, solver=backend, input_bounds=(-5, 5))
    try:
        res = flt.solve(_CASE4.state())
    except cbfkit.SolverError as exc:
        assert exc.__cause__ is not None or exc.__context__ is not None
        return
    found = problems(_CASE4, res)
    assert not found, "\n".join(found)


@pytest.mark.parametrize("solver", QP_BACKENDS)
def test_item9_no_failed_on_a_feasible_qp(solver):
    """FAILED was returned on QPs with a feasible point (the item-3 QP is one)."""
    A, c, k = ITEM3["failed"]
    case = make_case(A, c, k, P=_P3, lo=-1, hi=1)
    assert solve_case(case, solver).status is not Status.FAILED


# A feasible QP found FAILED by OSQP on a filter used for ~200 earlier steps: rows 0, 1 and 3
# are parallel (r1 = 1000 r0 - 3, r3 = -r0 + 0.0032: a slab 2e-4 wide), the nominal is 1e10
# away. Its phase-1 answer (a warm phase-1 backend) was the far feasible point _FAR_V, and the
# exact active-set iteration of the last links failed from it and from the projected nominal.
_SLAB = make_case(
    [[3, 0.5, -1], [3000, 500, -1000], [3, -1, -1], [-3, -0.5, 1]],
    [-0.25, -253, -3, 0.2532015621187164],
    [-2e10, 5e9, 3e9],
    P=np.diag([1e-3, 1e3, 1e-3]),
    lo=[-1, -INF, -0.5],
    hi=[INF, 0.5, INF],
)
_FAR_V = [900000077.3076198, -515.5444737153393, 2699999973.8974557]


@pytest.mark.parametrize("start", ["far feasible point", "projected nominal"])
def test_item9_exact_iteration_converges_beside_parallel_rows(start):
    """``KKT.certify`` reaches the exact optimum from a far (relatively) feasible point and
    from the nominal projected onto the bounds: parallel rows with other offsets in its working
    set (only one of them can be imposed) stalled it, or let a step cross them unchecked."""
    from cbfkit.qp.verify import KKT

    case = _SLAB
    ref = reference(case)
    assert ref.feasible
    m = case.m
    none = np.zeros(0)
    kkt = KKT(case.P, case.lo, case.hi, np.zeros((case.nb, 0)), none, none, none)
    v0 = np.array(_FAR_V) if start == "far feasible point" else np.clip(case.k, case.lo, case.hi)
    cert = kkt.certify(case.k, case.A, case.c, v0)
    assert cert is not None
    assert cert.v.shape == (m,)
    np.testing.assert_allclose(cert.v, ref.u, rtol=1e-9, atol=1e-12)


def test_item9_exact_iteration_passes_a_duplicate_row():
    """From the least-violating vertex of rows 0, 1 and its duplicate 2, the exact iteration
    reaches u* = (-1, 0): the duplicate, moved only by rounding, no longer blocks every step
    (proxqp's steps were FAILED)."""
    from cbfkit.qp.verify import KKT

    case = make_case(
        [[-3.0, -3.0], [-3.0, 0.5], [-3.0, 0.5]],
        [-2.0, -3.0, -3.0],
        [-3e10, -3e10],
        lo=[-1.0, -0.5],
        hi=[1.0, 0.5],
    )
    none = np.zeros(0)
    kkt = KKT(case.P, case.lo, case.hi, np.zeros((case.nb, 0)), none, none, none)
    cert = kkt.certify(case.k, case.A, case.c, np.array([-20 / 21, 2 / 7]))
    assert cert is not None
    np.testing.assert_allclose(cert.v, [-1.0, 0.0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("solver", QP_BACKENDS)
def test_item9_no_failed_whatever_the_phase1_point(monkeypatch, solver):
    """The verified answer does not depend on the least-violation backend's history: with the
    far feasible phase-1 point of the used OSQP filter, every backend still finds the optimum."""
    case = _SLAB
    flt = case.build(solver)
    qps = flt._solver
    monkeypatch.setattr(qps, "_phase1_point", lambda log: np.array(_FAR_V))
    _assert_right(case, flt.solve(case.state()))


# One row -3 u1 - 3 u2 + u3 + 1 >= 0, bounds (0.5, 5, 0.5), nominal (3e7, 3e7, -3e8): u3 sits at
# its bound under a pull of 2 P_33 3e8, and u1 + u2 = 1/6 splits by the weights. The multipliers
# were judged against the largest whitened gradient entry (u3's), so a wrong bound on u1, or a
# backend's inexact split, passed as optimal: FILTERED answers off by up to 0.417 (osqp),
# 8e-3 (piqp), 5e-5 (clarabel, also in solve_batch), 4e-5 (piqp).
_SPLIT = ([[-3.0, -3.0, 1.0]], [1.0], [3e7, 3e7, -3e8], [-0.5, -5, -0.5], [0.5, 5, 0.5])


@pytest.mark.parametrize("weight", [(1e-6, 1e-6, 1e6), (0.1, 0.1, 1.0), (1.0, 1.0, 1e-3)])
@pytest.mark.parametrize("solver", QP_BACKENDS)
def test_item4_optimality_judged_in_each_variables_own_terms(solver, weight):
    """The optimum to 1e-6 whatever the other variables' pulls, by solve and solve_batch."""
    A, c, k, lo, hi = _SPLIT
    case = make_case(A, c, k, P=np.diag(weight), lo=lo, hi=hi)
    ref = reference(case)
    flt = case.build(solver)
    _assert_right(case, flt.solve(case.state()), ref)
    U, S = flt.solve_batch(np.stack([case.state(), case.state()]), return_status=True)
    for u, s in zip(U, S, strict=True):
        _assert_right(case, flt.solve(case.state())._replace(u=u, status=s), ref)


def test_item4_compiled_certificate_refuses_a_wrong_bound():
    """The candidate with u1 at its upper bound (the reduced gradient of u1 has the wrong sign,
    by 1e-3 in whitened units, beside u3's 4e11) is not certified as it stands: the repair
    reaches the optimum u = (1/12, 1/12, -0.5)."""
    from cbfkit.qp.verify import KKT

    A, c, k, lo, hi = _SPLIT
    case = make_case(A, c, k, P=np.diag([1e-6, 1e-6, 1e6]), lo=lo, hi=hi)
    none = np.zeros(0)
    kkt = KKT(case.P, case.lo, case.hi, np.zeros((1, 0)), none, none, none)
    cert = kkt.certify(case.k, case.A, case.c, np.array([0.5, -1 / 3, -0.5]))
    assert cert is not None
    np.testing.assert_allclose(cert.v, [1 / 12, 1 / 12, -0.5], rtol=0, atol=1e-8)
    assert cert.active == (0, 1 + 2)  # the row and u3 at its lower bound (nr + j)


# --- time limits --------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", NATIVE)
def test_time_limit_slow_backend_is_failed_with_the_reason(monkeypatch, backend):
    """A native call slower than ``time_limit=`` [s] gives status FAILED, and the reason (a
    CBFKitWarning or the result's ``message``) names the time limit; off by default."""
    inject(monkeypatch, backend, "slow", delay=0.3)
    flt = rows_filter(
        2, 2, solver=backend, input_bounds=(-5, 5), on_infeasible="status", time_limit=0.05
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = flt.solve(_CASE4.state())
    assert res.status is Status.FAILED
    said = [str(w.message) for w in caught] + [str(getattr(res, "message", "") or "")]
    assert any("time" in s.lower() and "limit" in s.lower() for s in said), said
    assert np.all(np.isfinite(res.u))


@pytest.mark.parametrize("backend", NATIVE[:1])
def test_time_limit_is_off_by_default_and_validated(monkeypatch, backend):
    """Without time_limit a slow native call is waited for; bad values are refused."""
    inject(monkeypatch, backend, "slow", delay=0.05)
    flt = rows_filter(2, 2, solver=backend, input_bounds=(-5, 5))
    _assert_right(_CASE4, flt.solve(_CASE4.state()))
    for bad in (0.0, -1.0, math.nan, "1"):
        with pytest.raises(cbfkit.ParameterError, match="time_limit"):
            rows_filter(2, 2, solver=backend, time_limit=bad)


# --- item 10: simulate keeps the partial trajectory -------------------------------------------


@pytest.fixture
def spring():
    x, v, u, w = sp.symbols("x v u w", real=True)
    plant = cbfkit.ControlAffineSystem(
        [x, v], [u], f=[v, -x], g=[[0], [1]], disturbances=[w], e=[[0], [1]]
    )
    return plant, (x, v, u, w)


def _partial(exc, steps: int, m: int = 1):
    """The trajectory on ``exc`` holds the ``steps`` completed steps: the states at
    ``t_0 .. t_steps`` and each completed step's input; the failing step's input may be kept
    too when its controller call had returned (the plant or the disturbance failed after it)."""
    traj = exc.trajectory
    assert traj is not None, "no partial trajectory"
    assert traj.x.shape[0] == steps + 1, (traj.x.shape, steps)
    assert traj.u.shape in ((steps, m), (steps + 1, m)), (traj.u.shape, steps)
    assert traj.t.shape[0] == traj.x.shape[0]
    assert np.all(np.isfinite(traj.x))
    return traj


def _some_steps(exc) -> None:
    """At least the initial state, inputs consistent with the states, everything finite."""
    traj = exc.trajectory
    assert traj is not None, "no partial trajectory"
    n = traj.x.shape[0]
    assert n >= 1 and traj.u.shape[0] in (n - 1, n)
    assert np.all(np.isfinite(traj.x))


def _at_step(n, value, fn):
    calls = {"k": 0}

    def wrapped(*args):
        calls["k"] += 1
        if calls["k"] > n:
            return value() if callable(value) else value
        return fn(*args)

    return wrapped


def test_item10_plant_exception_keeps_the_trajectory():
    """A callable plant that raises at step 5 (RK4: 4 calls per step)."""

    def rhs(t, x, u, w):
        if t > 0.051:  # the first RK4 stage after t = 0.05 (step 5)
            raise RuntimeError("plant model blew up")
        return np.array([x[1], -x[0] + u[0]])

    with pytest.raises(cbfkit.SimulationError, match="plant model blew up") as info:
        cbfkit.simulate(rhs, lambda t, x: [0.0], [1.0, 0.0], t_final=0.2, dt=0.01)
    _partial(info.value, 5)
    assert info.value.step == 5


def test_item10_disturbance_exception_keeps_the_trajectory(spring):
    plant, _ = spring

    def wave(t):
        if t > 0.055:
            raise ValueError("wave record ended")
        return [0.0]

    with pytest.raises(cbfkit.SimulationError, match="wave record ended") as info:
        cbfkit.simulate(plant, lambda t, x: [0.0], [1.0, 0.0], 0.2, 0.01, disturbance=wave)
    _partial(info.value, 5)


def test_item10_overflow_in_a_symbolic_plant_keeps_the_trajectory():
    x, u = sp.symbols("x u", real=True)
    plant = cbfkit.ControlAffineSystem([x], [u], f=[sp.exp(x**2)], g=[[1]])
    with pytest.raises(cbfkit.SimulationError) as info:
        cbfkit.simulate(plant, lambda t, x: [0.0], [1.0], t_final=1.0, dt=0.01)
    _some_steps(info.value)
    assert info.value.trajectory.x.shape[0] > 1  # exp(x^2) overflows after a few steps


def test_item10_domain_error_in_a_symbolic_plant_keeps_the_trajectory():
    """sqrt of a state that goes negative: a math domain error inside the generated step."""
    x, u = sp.symbols("x u", real=True)
    plant = cbfkit.ControlAffineSystem([x], [u], f=[-sp.sqrt(x)], g=[[1]])
    with pytest.raises(cbfkit.SimulationError) as info:
        cbfkit.simulate(plant, lambda t, x: [-1.0], [0.05], t_final=1.0, dt=0.01)
    _some_steps(info.value)
    assert info.value.trajectory.x.shape[0] > 1  # x reaches 0 after a few steps


@pytest.mark.parametrize("bad", [[0.0, 0.0], [], [[0.0, 1.0]], None])
def test_item10_wrong_length_controller_output_keeps_the_trajectory(spring, bad):
    plant, _ = spring
    ctrl = _at_step(3, bad, lambda t, x: [0.0])
    with pytest.raises(cbfkit.SimulationError, match=r"(?i)controller|input") as info:
        cbfkit.simulate(plant, ctrl, [1.0, 0.0], t_final=0.2, dt=0.01)
    _partial(info.value, 3)


def test_item10_keyboard_interrupt_propagates_with_the_trajectory(spring):
    """Ctrl-C must stop the run (the KeyboardInterrupt propagates: a user pressing it wants the
    program to stop, not to continue as if a step had failed), and the steps done are kept on
    the exception as ``exc.trajectory``."""
    plant, _ = spring

    def interrupt():
        raise KeyboardInterrupt

    ctrl = _at_step(7, interrupt, lambda t, x: [0.0])
    with pytest.raises(KeyboardInterrupt) as info:
        cbfkit.simulate(plant, ctrl, [1.0, 0.0], t_final=0.2, dt=0.01)
    _partial(info.value, 7)


def test_item10_keyboard_interrupt_in_the_plant(spring):
    calls = {"n": 0}

    def rhs(t, x, u, w):
        calls["n"] += 1
        if calls["n"] > 4 * 6:  # RK4: four calls per step, interrupted in step 6
            raise KeyboardInterrupt
        return np.array([x[1], -x[0] + u[0]])

    with pytest.raises(KeyboardInterrupt) as info:
        cbfkit.simulate(rhs, lambda t, x: [0.0], [1.0, 0.0], t_final=0.2, dt=0.01)
    _partial(info.value, 6)


# --- item 11: clear errors on bad input --------------------------------------------------------


@pytest.fixture
def flt2():
    return rows_filter(2, 2, solver=QP_BACKENDS[0], input_bounds=(-5, 5))


@pytest.mark.parametrize("x", ["bad", [1 + 2j] * 14, [object()] * 14, None, {"a": 1}])
def test_item11_bad_state_is_a_dimension_error(flt2, x):
    with pytest.raises(cbfkit.DimensionError, match="state x"):
        flt2.solve(x)


def test_item11_huge_state_is_reported_not_overflow():
    """x = 1e300 overflows the rows (x^2): a cbfkit error naming the state, not OverflowError."""
    x, v, u = sp.symbols("x v u", real=True)
    plant = cbfkit.ControlAffineSystem([x, v], [u], f=[v, 0], g=[[0], [1]])
    flt = cbfkit.SafetyFilter(plant, cbfkit.Barrier(1 - x**2 - v**2, alpha=1), nominal=0)
    with pytest.raises(cbfkit.DimensionError, match="not finite"):
        flt.solve([1e300, 1e300])


def test_item11_short_w_in_solve_batch(spring):
    plant, (x, _v, _u, _w) = spring
    flt = cbfkit.SafetyFilter(
        plant, cbfkit.Barrier(1 - x, alpha=[1, 1]), nominal=0, disturbance="known"
    )
    X = np.zeros((4, 2))
    with pytest.raises(cbfkit.DimensionError, match=r"(?i)w.*shape"):
        flt.solve_batch(X, w=np.zeros((2, 1)))


@pytest.mark.parametrize("t", [math.nan, math.inf, "0", None, [0.0]])
def test_item11_time_is_validated(flt2, t):
    with pytest.raises(cbfkit.CBFKitError, match=r"(?i)\bt\b|time"):
        flt2.solve(make_case([[1.0, 0], [0, 1]], [0, 0], [0, 0]).state(), t=t)


def test_item11_nominal_none_is_a_clear_error():
    system, barriers = rows_filter(2, 1).system, rows_filter(2, 1).barriers
    with pytest.raises(cbfkit.CBFKitError, match="nominal"):
        cbfkit.SafetyFilter(system, barriers, nominal=None)


@pytest.mark.parametrize("backend", NATIVE)
def test_item11_bad_solver_options_are_a_cbfkit_error(backend):
    with pytest.raises(cbfkit.CBFKitError, match=r"(?s)no_such_setting.*" + backend):
        rows_filter(2, 1, solver=backend, solver_options={"no_such_setting": 1})


def test_item11_complex_coefficients_refused(sym):
    x, y, u, _w = sym
    with pytest.raises(cbfkit.CBFKitError, match=r"(?i)complex|real"):
        cbfkit.ControlAffineSystem.from_equations([y, sp.I * u], [x, y], [u])
    with pytest.raises(cbfkit.CBFKitError, match=r"(?i)complex|real"):
        cbfkit.ControlAffineSystem([x, y], [u], f=[y, 0], g=[[0], [sp.I]])
    a = sp.Symbol("a")
    with pytest.raises(cbfkit.ParameterError, match=r"(?i)real"):
        cbfkit.ControlAffineSystem([x, y], [u], f=[y, 0], g=[[0], [a]], params={a: 1 + 2j})
    with pytest.raises(cbfkit.ParameterError, match=r"(?i)real"):
        cbfkit.ControlAffineSystem(
            [x, y], [u], f=[y, 0], g=[[0], [a]], params={a: np.complex128(1 + 2j)}
        )


def test_item11_matrix_barrier_refused(sym):
    x, y, *_ = sym
    for M in (sp.Matrix([x, y]), sp.ImmutableMatrix([[1 - x]]), sp.Matrix([[x, y]])):
        with pytest.raises(cbfkit.BarrierError, match=r"(?i)scalar"):
            cbfkit.Barrier(M)


def test_item11_alpha_sign_refused(sym):
    x, *_ = sym
    with pytest.raises(cbfkit.BarrierError, match="strictly increasing"):
        cbfkit.Barrier(1 - x, alpha=[sp.sign, 1])
    with pytest.raises(cbfkit.BarrierError, match="strictly increasing"):
        cbfkit.Barrier(1 - x, alpha=sp.sign)


def test_item11_states_as_a_set_refused(sym):
    x, y, u, _ = sym
    for bad in ({x, y}, frozenset({x, y}), sp.FiniteSet(x, y)):
        with pytest.raises(cbfkit.SymbolError, match=r"(?i)list or tuple"):
            cbfkit.ControlAffineSystem(bad, [u], f=[y, 0], g=[[0], [1]])
    with pytest.raises(cbfkit.SymbolError, match=r"(?i)list or tuple"):
        cbfkit.ControlAffineSystem.from_equations([y, u], {x, y}, [u])
    # an ordered collection is fine, including a dict's keys (insertion order)
    plant = cbfkit.ControlAffineSystem({x: 0, y: 0}.keys(), [u], f=[y, 0], g=[[0], [1]])
    assert plant.states == (x, y)


def test_item11_bare_symbol_barrier_accepted(sym):
    """``Barrier(x)`` means x >= 0 (a bare h), and works in a filter."""
    x, y, u, _ = sym
    b = cbfkit.Barrier(x, alpha=[1, 1])
    assert b.h == x
    plant = cbfkit.ControlAffineSystem([x, y], [u], f=[y, 0], g=[[0], [1]])
    flt = cbfkit.SafetyFilter(plant, b, nominal=-10.0, solver="interval")
    res = flt.solve([1.0, 0.0])
    # row: u + 2 y + x >= 0 (alpha = 1, 1): u >= -1
    assert res.status is Status.FILTERED and res.u[0] == pytest.approx(-1.0)


def test_item11_complex_or_string_disturbance_models_refused(sym):
    x, *_ = sym
    with pytest.raises(cbfkit.ExpressionError, match="complex"):
        cbfkit.Estimated([sp.I * x])
    plant = cbfkit.ControlAffineSystem(
        [x], [sym[2]], f=[0], g=[[1]], disturbances=[sym[3]], e=[[1]]
    )
    with pytest.raises(cbfkit.ParameterError, match="numbers"):
        cbfkit.SafetyFilter(
            plant, cbfkit.Barrier(1 - x), nominal=0, disturbance=cbfkit.Bounded("1")
        )
