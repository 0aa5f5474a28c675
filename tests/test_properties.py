"""Property-based tests (hypothesis): random and degenerate filter QPs on every installed solver
against the exact reference of ``qp_cases``.

Generated: one to three inputs, one to four rows; rows duplicated, parallel (scaled copies),
opposed (negated, forming thin slabs or contradictions), zero rows; tiny and huge row scales side
by side (1e-6 .. 1e7); no bounds, boxes, one-sided bounds and ``lo == hi``; nominal inputs up to
1e12; identity, ill-conditioned diagonal and dense weights (condition up to 1e12); l1 slack with
mixed hard and soft rows. Every solver of ``cbfkit.solvers()`` that applies to the shape
(``interval`` needs one input, ``closed_form`` one row and no bounds) is run, each through a real
``SafetyFilter`` with ``on_infeasible="status"``.

Asserted for every answer (``qp_cases.problems``): no unsafe ``u`` with status NOMINAL, FILTERED
or RELAXED (each row judged in its own units), no INFEASIBLE or FAILED on a feasible QP, the
exact optimum to 1e-6 (relative to ``max(1, |u*|)``; where the float data do not fix the
optimum, the exact optimum of the data perturbed by 32 ulps, ``qp_cases.backward_optimal``)
and the exact slack, a finite input within the bounds always, and the least-violating input
when INFEASIBLE.

Budget: the default profile ``ci`` runs a fixed number of examples, derandomized (the same
examples on every run, so CI is reproducible), without deadlines and without shrinking (it stops
at the first failing example and prints it in full); the whole file takes well under a minute on
a quiet machine. For a long search, with shrinking to a minimal failing case::

    CBFKIT_HYPOTHESIS_PROFILE=long pytest tests/test_properties.py

(``long``: 3000 examples per test, random seeds; ``CBFKIT_HYPOTHESIS_EXAMPLES=N`` overrides the
count of either profile; ``CBFKIT_PROPERTY_SOLVERS=daqp,osqp`` restricts the solvers).
"""

from __future__ import annotations

import math
import os
import warnings
from fractions import Fraction
from typing import NamedTuple

import numpy as np
import pytest
from conftest import is_tested_backend
from hypothesis import HealthCheck, Phase, given, note, settings
from hypothesis import strategies as st
from qp_cases import (
    OK,
    Case,
    alarm,
    backward_infeasible,
    backward_optimal,
    make_case,
    problems,
    reference,
    solve_case,
)

import cbfkit

INF = math.inf

_PROFILE = os.environ.get("CBFKIT_HYPOTHESIS_PROFILE", "ci")
_COUNTS = {"ci": (80, 50, 40), "long": (3000, 3000, 1000)}
if _PROFILE not in _COUNTS:
    raise ValueError(f"CBFKIT_HYPOTHESIS_PROFILE must be one of {list(_COUNTS)}; got {_PROFILE!r}")
_N = os.environ.get("CBFKIT_HYPOTHESIS_EXAMPLES")


def _settings(index: int) -> settings:
    count = int(_N) if _N else _COUNTS[_PROFILE][index]
    ci = _PROFILE == "ci"
    return settings(
        max_examples=count,
        deadline=None,
        derandomize=ci,
        database=None,
        print_blob=True,
        # ci: no shrinking, so a failure costs no more than the fixed budget (the failing case
        # is printed in full by note()); long: shrink to a minimal case
        phases=[Phase.explicit, Phase.reuse, Phase.generate] if ci else list(Phase),
        report_multiple_bugs=not ci,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


#: The solvers under test: every installed one (slow generic backends only with
#: CBFKIT_TEST_GENERIC=all, as in the other suites), or those named in CBFKIT_PROPERTY_SOLVERS
#: (comma-separated, e.g. to search one backend for longer).
_ONLY = [s for s in os.environ.get("CBFKIT_PROPERTY_SOLVERS", "").split(",") if s]
SOLVERS = tuple(
    s
    for s in cbfkit.solvers()
    if (s in _ONLY if _ONLY else s in ("auto", "interval", "closed_form") or is_tested_backend(s))
)
if _ONLY and not SOLVERS:
    raise ValueError(
        f"CBFKIT_PROPERTY_SOLVERS={','.join(_ONLY)!r} names no installed solver; choose from "
        f"{list(cbfkit.solvers())}"
    )


@pytest.fixture(autouse=True)
def _alarm():
    """Fail (not hang) if a native call never returns (the budget of the long profile)."""
    with alarm(600 if _PROFILE == "ci" else 36000, "a property test"):
        yield


# --- strategies --------------------------------------------------------------------------------

_coef = st.sampled_from([-3.0, -2.0, -1.5, -1.0, -0.5, -0.25, 0.0, 0.3, 0.5, 1.0, 1.7, 2.0, 3.0])
_exp = st.integers(min_value=-6, max_value=7)


@st.composite
def rows(draw, m: int, nb: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``A u + c >= 0`` with structure: fresh, duplicated, parallel, opposed, zero."""
    A = np.zeros((nb, m))
    c = np.zeros(nb)
    for i in range(nb):
        kind = draw(st.sampled_from(["fresh", "fresh", "dup", "parallel", "opposed", "zero"]))
        if i == 0 or kind == "fresh":
            a = np.array([draw(_coef) for _ in range(m)])
            if not np.any(a):
                a[draw(st.integers(0, m - 1))] = 1.0
            scale = 10.0 ** draw(_exp) if draw(st.booleans()) else 1.0
            A[i], c[i] = a * scale, draw(_coef) * scale
            continue
        j = draw(st.integers(0, i - 1))
        if kind == "dup":
            A[i], c[i] = A[j], c[j]
        elif kind == "parallel":
            f = 10.0 ** draw(st.integers(-4, 4))
            A[i], c[i] = f * A[j], f * c[j] + draw(_coef) * f * draw(st.sampled_from([0, 1e-3, 1]))
        elif kind == "opposed":  # -A_j u - c_j + width >= 0: a slab of width `width` (or none)
            width = draw(st.sampled_from([0.0, 1e-9, 1e-3, 0.5, 2.0, -1e-6, -0.5]))
            A[i], c[i] = -A[j], -c[j] + width * np.linalg.norm(A[j])
        else:
            A[i], c[i] = 0.0, draw(st.sampled_from([0.0, 1.0, -1.0]))
    return A, c


@st.composite
def weights(draw, m: int) -> np.ndarray:
    kind = draw(st.sampled_from(["identity", "diag", "ill", "dense"]))
    if kind == "identity" or m == 0:
        return np.eye(m)
    if kind == "diag":
        return np.diag([10.0 ** draw(st.integers(-3, 3)) for _ in range(m)])
    if kind == "ill":
        return np.diag([10.0 ** draw(st.sampled_from([-6, 0, 6])) for _ in range(m)])
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(m, m)))
    ev = 10.0 ** rng.uniform(-3, 3, size=m)
    P = Q @ np.diag(ev) @ Q.T
    return 0.5 * (P + P.T)


@st.composite
def bounds(draw, m: int) -> tuple[np.ndarray, np.ndarray]:
    kind = draw(st.sampled_from(["none", "box", "box", "one-sided", "fixed", "wide"]))
    lo, hi = np.full(m, -INF), np.full(m, INF)
    if kind == "none":
        return lo, hi
    for j in range(m):
        b = draw(st.sampled_from([0.5, 1.0, 5.0]))
        if kind in ("box", "wide"):
            lo[j], hi[j] = -b * (1e6 if kind == "wide" else 1), b
        elif kind == "one-sided":
            if draw(st.booleans()):
                lo[j] = -b
            else:
                hi[j] = b
        else:  # lo == hi for some inputs
            if draw(st.booleans()) or j == 0:
                lo[j] = hi[j] = draw(st.sampled_from([-1.0, 0.0, 0.7]))
            else:
                lo[j], hi[j] = -b, b
    return lo, hi


@st.composite
def nominals(draw, m: int) -> np.ndarray:
    mag = draw(st.sampled_from([1.0, 1.0, 1.0, 1e3, 1e8, 1e10, 1e12]))
    return np.array([draw(_coef) * mag for _ in range(m)])


@st.composite
def cases(draw, slack: bool) -> Case:
    m = draw(st.integers(1, 2 if slack else 3))
    nb = draw(st.integers(1, 3 if slack else 4))
    A, c = draw(rows(m, nb))
    lo, hi = draw(bounds(m))
    rho = None
    if slack:
        rho = np.array(
            [draw(st.sampled_from([INF, 0.01, 0.5, 3.0, 100.0, 1e4])) for _ in range(nb)]
        )
        if np.all(np.isinf(rho)):
            rho[0] = 3.0
    return make_case(A, c, draw(nominals(m)), P=draw(weights(m)), lo=lo, hi=hi, rho=rho)


# --- the properties ----------------------------------------------------------------------------


def _check_all_solvers(case: Case) -> None:
    note(
        f"A={case.A.tolist()}, c={case.c.tolist()}, k={case.k.tolist()}, P={case.P.tolist()}, "
        f"lo={case.lo.tolist()}, hi={case.hi.tolist()}, rho="
        f"{None if case.rho is None else case.rho.tolist()}"
    )
    ref = reference(case)
    note(f"reference: {ref}")
    found: list[str] = []
    for solver in SOLVERS:
        if not case.applies(solver):
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", cbfkit.CBFKitWarning)
            try:
                res = solve_case(case, solver)
            except cbfkit.CBFKitError as exc:
                found.append(f"{solver}: raised {type(exc).__name__}: {exc}"[:400])
                continue
            found += [f"{solver}: {p}" for p in problems(case, res, ref)]
            # the same state again (warm starts, stale native state) and through flt(x) (the
            # fused exact path): the same guarantees
            flt = case.filter(solver)
            again = flt.solve(case.state())
            found += [f"{solver} (second solve): {p}" for p in problems(case, again, ref)]
            u_call = flt(case.state())
            found += [
                f"{solver} (flt(x)): {p}" for p in problems(case, _as_call(case, res, u_call), ref)
            ]
    assert not found, "\n".join(found)


def _as_call(case: Case, res, u: np.ndarray):
    """The result ``flt(x)`` stands for: its input ``u``, with the least slack of each soft row
    at ``u`` (``flt(x)`` returns no slack; a later solve may differ from ``res`` in a slack at
    rounding level, e.g. 1e-19 on a row through the origin) and RELAXED when one is positive;
    an INFEASIBLE or FAILED ``res`` keeps its status."""
    if case.rho is None or res.status not in OK:
        return res._replace(u=u)
    soft = np.isfinite(case.rho)
    sigma = np.where(soft, np.maximum(0.0, -(case.A @ u + case.c)), 0.0)
    status = cbfkit.Status.RELAXED if np.any(sigma > 0) else res.status
    return res._replace(u=u, slack=sigma, status=status)


def _fresh_problems(case: Case, ref) -> list[str]:
    """``problems`` of every applicable solver's answer from a newly built filter."""
    found: list[str] = []
    for solver in SOLVERS:
        if case.applies(solver):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", cbfkit.CBFKitWarning)
                res = case.build(solver).solve(case.state())
            found += [f"{solver}: {p}" for p in problems(case, res, ref)]
    return found


@_settings(0)
@given(case=cases(slack=False))
def test_every_solver_hard_qp_matches_exact_reference(case):
    """Hard rows: safe, optimal, correctly classified, least-violating when infeasible."""
    _check_all_solvers(case)


@_settings(1)
@given(case=cases(slack=True))
def test_every_solver_slack_qp_matches_exact_l1_reference(case):
    """l1 slack: the exact l1 optimum and its slacks; hard rows stay hard."""
    _check_all_solvers(case)


class _Row(NamedTuple):
    u: np.ndarray
    status: cbfkit.Status
    slack: np.ndarray


@_settings(2)
@given(case=cases(slack=False), shifts=st.lists(_coef, min_size=1, max_size=4))
def test_solve_batch_matches_exact_reference(case, shifts):
    """solve_batch (vectorised for the exact forms, a loop for the backends) gives, state by
    state, answers with the same guarantees (item 5 lived on the vectorised path)."""
    batch = [case] + [
        make_case(case.A, case.c + d * (1 + np.abs(case.c)), case.k, case.P, case.lo, case.hi)
        for d in shifts
    ]
    X = np.stack([b.state() for b in batch])
    note(
        f"A={case.A.tolist()}, c={[b.c.tolist() for b in batch]}, k={case.k.tolist()}, "
        f"P={case.P.tolist()}, lo={case.lo.tolist()}, hi={case.hi.tolist()}"
    )
    refs = [reference(b) for b in batch]
    note(f"references: {refs}")
    found: list[str] = []
    for solver in SOLVERS:
        if not case.applies(solver):
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", cbfkit.CBFKitWarning)
            try:
                U, S = case.filter(solver).solve_batch(X, return_status=True)
            except cbfkit.CBFKitError as exc:
                found.append(f"{solver}: raised {type(exc).__name__}: {exc}"[:400])
                continue
        for i, (b, ref) in enumerate(zip(batch, refs, strict=True)):
            row = _Row(U[i], S[i], np.zeros(case.nb))
            found += [f"{solver} [state {i}]: {p}" for p in problems(b, row, ref)]
    assert not found, "\n".join(found)


@pytest.mark.parametrize("solver", SOLVERS)
def test_reference_and_checks_catch_a_wrong_answer(solver):
    """Guard against a vacuous suite: a wrong u (the nominal, an unsafe point) or a wrong status
    is reported by ``problems``."""
    case = make_case([[1.0, 1.0]], [-1.0], [0.0, 0.0])
    if not case.applies(solver):
        case = make_case([[1.0]], [-1.0], [0.0])
    ref = reference(case)
    res = solve_case(case, solver)
    assert problems(case, res, ref) == []
    assert problems(case, res._replace(u=case.k.copy()), ref)  # unsafe
    assert problems(case, res._replace(u=1.5 * res.u), ref)  # feasible, not optimal
    assert problems(case, res._replace(status=cbfkit.Status.INFEASIBLE), ref)
    assert problems(case, res._replace(status=cbfkit.Status.FAILED), ref)


# --- regressions: the minimal cases the property tests found (issue 14) -----------------------

_N1 = math.hypot(1.7e-3, 0.25e3)  # ||A_i D^-1|| of the ill-weighted opposed rows
_A4 = [[0.1, -0.15], [-0.1, 0.15], [2.0, -0.5], [0.003, 0.0]]
_P7 = np.array([[415.5562568110896, 316.8091238355876], [316.8091238355876, 254.14049261938786]])
_GAP7 = 1.0 - 29999.993000000002 / 3e4  # the gap between s >= 1 and s <= 0.99999977

#: rows on which the weight diag(1e6, 1e-6, 1e6) makes row 1's metric norm 3.4e-3 beside 3e3:
#: all three rows are violated at the least-violating point, u2 at its bound -0.5
_A8 = np.array([[-3.0, -3.0, -3.0], [1.7, 0.0, -3.0], [-0.5, -3.0, 1.0]])
_C8 = np.array([-3.0, -1.5, -3.0])
_P8 = np.diag([1e6, 1e-6, 1e6])


def _least_squares_at_u2_bound() -> float:
    """The least violation of ``_A8`` by hand: every row violated, u2 = -0.5, so it is the
    plain least squares of the normalised rows over (u1, u3). (Their columns are nearly
    parallel, condition 1e6: the data fix the least-violating u1 = 0.0060346995 only to about
    1e-10, so the test checks the violation, not the point.)"""
    n = np.linalg.norm(_A8 / np.sqrt(np.diag(_P8)), axis=1)
    An, cn = _A8 / n[:, None], _C8 / n
    x, *_ = np.linalg.lstsq(An[:, [0, 2]], -(cn - 0.5 * An[:, 1]), rcond=None)
    u = np.array([x[0], -0.5, x[1]])
    r = An @ u + cn
    assert np.all(r < 0) and x[0] > -0.5 and x[1] > -0.5  # the assumptions of the derivation
    return float(r @ r)


#: the relaxed QP of a void row 0 >= 6.5: u1 + u2 = -29/3 (row 2 met with equality), u1 from
#: d/du1 [(u1 + 3)^2 + 1e-6 (-29/3 - u1 + 2)^2] = 0
_U9 = (-3.0 - 23e-6 / 3) / (1 + 1e-6)

#: the least-violating s = u1 + u2 + u3 of s <= -1.001 and s >= -1 (violations split evenly),
#: reached from k = (-3e10, -3e10, -2e10) along (1, 1, 1)
_T10 = (-1.0005 + 8e10) / 3

_A11 = 3.0000000000000004e-05
_G11 = 1 - 2.9999957573593134e-05 / _A11  # s >= -1 + _G11 beside s = -1
_U12 = (-5e-06 / _A11, -4.99997e-06 / _A11)  # u <= _U12[0] (twice, one in units of 3) and >=

#: a dense weight of the long profile, and rows 3 s + 3 <= 0 (three times) and 3 s + 3 - _G13
#: >= 0 (s = u1 + u2): with t = 3 s + 3 the violations are t (x3) and _G13 - t, least at
#: t = _G13 / 4, each over the rows' metric norm ||(3, 3) D^-1||
_PD = np.array([[291.28834523157843, -42.30713187318659], [-42.30713187318659, 84.09756053995612]])
_G13 = 3.0 - 2.999995757359313
_S13 = -1.0 + _G13 / 12  # the least-violating s
_W13 = np.linalg.solve(_PD, [1.0, 1.0])  # from k, the QP's preferred point on s moves along it
_U13 = np.array([-3000.0, -3000.0]) + (_S13 + 6000.0) / _W13.sum() * _W13

#: name -> (case, the hand-derived least violation, the least-violating input or None)
REGRESSIONS = {
    # long profile (clarabel, piqp, quadprog): s = u1 + u2 = -1 from two opposite rows of
    # 3e-5, and s >= -1 + 1.4e-6. The interior-point phase 1 left the two violations unequal by
    # 3e-6 of themselves: their combination (1e-12) against the bounds +-0.5 spoiled the
    # certificate, and no projection was tried on bounded columns: FAILED. Least at s + 1 = g / 2
    # (normalised by ||A_i|| = 3e-5 sqrt 2): 2 (g / 2)^2 / 2
    "marginal-contradiction-along-a-null-direction": (
        make_case(
            [[-_A11, -_A11], [_A11, _A11], [-_A11, -_A11], [_A11, _A11]],
            [-_A11, _A11, 0.49997, 2.9999957573593134e-05],
            [-3.0, -3.0],
            lo=[-0.5, -0.5],
            hi=[0.5, 0.5],
        ),
        _G11**2 / 4,
        None,
    ),
    # long profile, batch, proxqp: u <= -1/6 (rows in units of 3e-5 and of 3) and u >= -1/6 +
    # 1e-6: FAILED. Least at u - u_0 = g / 3: 2 (g / 3)^2 + (2 g / 3)^2
    "marginal-contradiction-of-1e-6-one-input": (
        make_case(
            [[-_A11], [-_A11], [-3.0], [_A11]],
            [-5e-06, 0.299995, -0.5, 4.99997e-06],
            [-3.0],
            lo=[-0.5],
            hi=[0.5],
        ),
        2 * (_U12[0] - _U12[1]) ** 2 / 3,
        None,
    ),
    # long profile: s <= -1.001 and s >= -1 under a nominal whose s is -8e10. At the QP's
    # preferred point (|u| ~ 7e9) the 0.003 contradiction is 5e-14 of the rows' terms and 30
    # times their rounding, which the former 450-ulp threshold (1e-13) read as rounding:
    # FILTERED on every backend. Two violations of 0.0015 over ||A_i|| = 3 sqrt(3)
    "contradiction-of-5e-14-of-the-terms-under-8e10": (
        make_case([[-3.0] * 3, [-3.0] * 3, [3.0] * 3], [-3.0, -3.003, 3.0], [-3e10, -3e10, -2e10]),
        2 * (0.0015 / (3 * math.sqrt(3))) ** 2,
        [-3e10 + _T10, -3e10 + _T10, -2e10 + _T10],
    ),
    # long profile: the least-violating point violates row 1 by only 8.4e-13 (its metric norm
    # is 3.4e-3), yet its multiplier is a third of the certificate; the rounding of that
    # violation left u3's combination at -2.7e-12, read as nonzero, and the projection that
    # would have zeroed it skipped the column (it has a lower bound): FAILED on every backend
    "weighted-metric-row-violated-by-8e-13": (
        make_case(_A8, _C8, [-3.0, -3.0, -3.0], P=_P8, lo=[-0.5] * 3),
        _least_squares_at_u2_bound(),
        None,
    ),
    # batch, daqp and quadprog (and goldfarb_idnani on a fresh filter): a violated void row
    # beside row 2 met to 4e-13 (rounding) at the least-violating point; that rounding-sized
    # violation failed the least-squares test (alone in its columns it must be exactly 0) and
    # gave the void row's certificate a multiplier of 5e-20 that pointed a column to its
    # unbounded side: FAILED
    "void-row-beside-a-row-met-to-rounding": (
        make_case(
            [[-3.0, -2.0], [0.0, 0.0], [-3.0, -3.0]],
            [-21.5, -6.5, -29.0],
            [-3.0, -2.0],
            P=np.diag([1.0, 1e-6]),
        ),
        6.5**2,
        [_U9, -29 / 3 - _U9],
    ),
    # PIQP/ProxQP at their iteration limits in the step and in the least-violation phase; the
    # relaxed QP's only point (u = 0.5, slack 3.75) was lost by the active-set repair
    "slack-hard-row-out-of-bounds-1e8": (
        make_case([[1.0], [-1.5]], [-3.0, -3.0], [1.7e8], lo=[-0.5], hi=[0.5], rho=[INF, 100.0]),
        2.5**2,
        [0.5],
    ),
    # quadprog's regularised phase 1 returned u = 3e8 (violation 4e12): rows 1.7 u1 - 0.25 u2
    # = a with violations 3.6 - a and 4.2 + a, least at a = 0.3 (3.9 each, over ||A D^-1||)
    "opposed-rows-weight-1e6-1e-6-nominal-3e8": (
        make_case(
            [[1.7, -0.25], [-1.7, 0.25]],
            [-3.6, -4.2],
            [3e8, 0.0],
            P=np.diag([1e6, 1e-6]),
            lo=[-1.0, -INF],
            hi=[INF, 5.0],
        ),
        2 * (3.9 / _N1) ** 2,
        None,
    ),
    # the seeded Bolt state of test_call_equals_solve_u: row 1 needs u <= -8.85e4, the bounds
    # u >= 0; the far centre of the relaxed solve cost its answer's digits
    "bolt-row-beyond-lower-bound": (
        make_case(
            [[166.66666667], [-166.66666667]],
            [32753388.22351182, -14753388.22351182],
            [1e4],
            lo=[0.0],
            hi=[2e5],
        ),
        (14753388.22351182 / 166.66666667) ** 2,
        [0.0],
    ),
    # rows 0 and 1 contradict by 0.5 (distance); the nominal's 1e12 pull made every backend's
    # answer hold to 1e-9 of the rows' 1e11 terms: FILTERED with a row at -0.09
    "contradiction-under-1e12-nominal": (
        make_case(_A4, [0.05, -0.14013878188659973, -0.25, -0.001], [3e12, 3e11], lo=[-5, -1]),
        2 * 0.25**2,
        None,
    ),
    # rows 1e6 u >= -3e6 and 1e6 u <= -3000001 contradict by 1e-6 of their terms: INFEASIBLE
    # (certified to rounding) or FILTERED are both right, FAILED is not
    "marginal-contradiction-1e6-rows": (
        make_case([[1e6], [-1e6], [-2.0]], [3e6, -3000001.0, -0.5], [-3.0]),
        2 * (0.5e-6) ** 2,
        [-3.0000005],
    ),
    # found by the long profile: rows on u1 + u2 = s with s >= 1 and s <= 0.99999977, a dense
    # weight and a 1e12 nominal; the rounding of the violations left A^T y at 1e-9 instead of
    # 0, so the certificate was refused and the step FAILED
    "marginal-parallel-rows-dense-weight-1e12-nominal": (
        make_case(
            [[-3e4, -3e4], [-3e3, -3e3], [3e4, 3e4], [-3e4, -3e4]],
            [3e4, 3000.0003, -3e4, 29999.993000000002],
            [2e12, 1e12],
            P=_P7,
            lo=[-5e5, -1e6],
            hi=[0.5, 1.0],
        ),
        _GAP7**2 / (2 * (1 / _P7[0, 0] + 1 / _P7[1, 1])),
        None,
    ),
    # long profile, batch: u <= -1 and u >= -0.999999 with the bound -5e5 on the other side;
    # A^T y at rounding size (1.5e-16) times the far bound (5e5) swamped the 1e-6 contradiction
    "marginal-contradiction-far-bound": (
        make_case([[-3.0], [3.0]], [-3.0, 2.999997], [-3.0], lo=[-5e5], hi=[0.5]),
        2 * (0.5e-6) ** 2,
        [-0.9999995],
    ),
    # long profile, flaky: two void rows (0 >= 1) beside rows u >= 1.5 met at 1.5 - 7e-16; the
    # rounding-sized violations of the met rows spoiled the void rows' certificate (FAILED on
    # a filter's first solve only)
    "void-rows-beside-met-rows": (
        make_case(
            [[2e6], [0.0], [2e7], [0.0]], [-3e6, -1.0, -3e7, -1.0], [-0.25], P=[[1e-6]], lo=[-1.0]
        ),
        2.0,
        [1.5],
    ),
    # long profile: u >= 10 with u <= 0.5 and k = -3e10: daqp's phase-1 point came back from
    # the canonical form (centred on -3e10) at 0.5000038, outside the bound, and was returned
    "bound-rounded-through-a-far-centre": (
        make_case([[0.3]], [-3.0], [-3e10], hi=[0.5]),
        9.5**2,  # (3 - 0.3 * 0.5) / ||A D^-1|| = 2.85 / 0.3
        [0.5],
    ),
    # long profile, batch: the test's own reference failed (only the 400 most promising active
    # sets were checked exactly, ordered by float defects that mean nothing beside a 3e-22
    # regularisation). Rows on s = u1 + u2 + u3: s <= -4.0000001 (twice), s <= -100004, s >= 2;
    # the least violation is at s = -50001 (2 * 50003^2 / 3 over the normalised rows), the QP's
    # preferred point there u = k + t (1, 1, 1)
    "nested-rows-1e7-beside-3e-5": (
        make_case(
            [[-3e7] * 3, [-3e7] * 3, [-3.0000000000000004e-05] * 3, [3e7] * 3],
            [-120000003.0, -120000003.0, -3.00012, -60000003.0],
            [-3.0, -3.0, -3.0],
            lo=[-5e5] * 3,
            hi=[0.5] * 3,
        ),
        2 * 50003.0**2 / 3,
        [-16667.0] * 3,
    ),
    # long profile: rows on s = -3 u1 + 1.7 u2: s >= 3 (twice) and s <= 1.2759 (gap n / 2, n =
    # ||A_i||), least at s = 3 - gap / 3 (1/6), the QP's preferred point at the bound u2 = -5e5.
    # The relaxed QP's answer was accepted with its relaxed rows holding to 1e-9 of terms of
    # 2.5e6, not to rounding: 5e-4 off in u1, violation 1e-6 above the least on every backend
    "relaxed-rows-to-rounding-far-bound": (
        make_case(
            [[-3.0, 1.7], [3.0, -1.7], [-3.0, 1.7]],
            [-3.0, 1.275906035043333, -3.0],
            [-3e12, -3e12],
            lo=[-5e5, -5e5],
            hi=[0.5, 0.5],
        ),
        1 / 6,
        [(1.7 * -5e5 - (3 - (3 - 1.275906035043333) / 3)) / 3, -5e5],
    ),
    # long profile, batch, osqp: s = u1 + u2 <= -1 (twice), <= -0.5 and >= -0.5, least at
    # s = -5/6, the QP's preferred point k + t P^-1 (1, 1) at 1.35e8 (a dense weight); OSQP's
    # relaxed answer (s = -0.75, 0.25 off in terms of 8e8) was INFEASIBLE, 12 % above the least
    "relaxed-rows-dense-weight-3e8-nominal": (
        make_case(
            [[-3.0, -3.0]] * 3 + [[3.0, 3.0]],
            [-1.5, -3.0, -3.0, 1.5],
            [-3e8, -3e8],
            P=_PD,
        ),
        1.5 / (9 / 291.28834523157843 + 9 / 84.09756053995612),
        None,
    ),
    # long profile, every backend: the contradiction 4.2e-6 of the rows is exact (A^T y = 0,
    # margin 7e-7 of the certificate's terms), but from k = -3000 the verified optimum at
    # u ~ (-1352, 1351), along the rows' null space, misses it by 5e-10 of its terms, within
    # the 1e-9 of feasibility: FILTERED. Beside a certificate only an optimum whose rows hold
    # to rounding is one now
    "contradiction-of-4e-6-stretched-by-a-far-input": (
        make_case(
            [[-3.0, -3.0], [-3.0, -3.0], [3.0, 3.0], [-3.0, -3.0]],
            [-3.0, -3.0, 3.0 - _G13, -3.0],
            [-3000.0, -3000.0],
            P=_PD,
        ),
        0.75 * _G13**2 / (9 / _PD[0, 0] + 9 / _PD[1, 1]),
        _U13,
    ),
    # long profile, batch, auto and goldfarb_idnani: the void row 0 >= 3 (violation 3) beside
    # t >= 1203 and t >= 1230 (t = -300 u1 - 300 u2 + 200 u3, row 2 a tenth of row 0) under
    # k = (-2e8, 0, -3e8): the compiled link's relaxed optimum held row 2 only to 1e-9 of its
    # terms (12 at 1.2e10) and missed it by 2.7, 3e-3 above the least violation 9: INFEASIBLE
    # with an input that is not least-violating. Its relaxed rows must hold to rounding now
    "void-row-beside-parallel-rows-under-a-3e8-nominal": (
        make_case(
            [[-300.0, -300.0, 200.0], [0.0, 0.0, 0.0], [-30.0, -30.0, 20.0]],
            [-1203.0, -3.0, -123.0],
            [-2e8, 0.0, -3e8],
        ),
        9.0,
        None,
    ),
}


@pytest.mark.parametrize("name", sorted(REGRESSIONS))
def test_regression_cases_on_every_solver(name):
    """Each minimal case: the exact reference reproduces the hand-derived least violation, and
    every solver's answer passes ``problems`` (safe, least-violating, certified status)."""
    case, least, u_lv = REGRESSIONS[name]
    ref = reference(case)
    assert not ref.feasible
    assert ref.violation == pytest.approx(least, rel=1e-6)
    found: list[str] = []
    for solver in SOLVERS:
        if not case.applies(solver):
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", cbfkit.CBFKitWarning)
            res = case.build(solver).solve(case.state())
        found += [f"{solver}: {p}" for p in problems(case, res, ref)]
        if name.startswith("marginal"):
            continue
        if res.status is not cbfkit.Status.INFEASIBLE:
            found.append(f"{solver}: status {res.status}, expected INFEASIBLE ({res.message})")
        elif u_lv is not None and not np.allclose(res.u, u_lv, rtol=1e-9, atol=1e-12):
            found.append(f"{solver}: u = {res.u.tolist()}, the least-violating input {u_lv}")
    assert not found, "\n".join(found)


_P14 = np.array(
    [[3.8256440232807556, -2.0364297467599357], [-2.0364297467599357, 1.094759033020891]]
)

#: name -> a feasible case the long profile found wrong, with its exact answer (u*, slack*)
FEASIBLE_REGRESSIONS = {
    # long profile, proxqp: twin soft rows 0.3 u1 - 1.5 u2 >= 1.5 (price 0.5) from k = (-5e9,
    # -1e10), u >= -0.5: u2 at its bound, u1 from the weight's pull, the rows inactive. On the
    # way the exact iteration met a step of one ulp of its iterate (3.5e8): the twin of the
    # imposed row, at its boundary, blocked it at alpha = 0, and the twins swapped in the
    # working set until the iteration limit: FAILED
    "twin-soft-rows-and-a-step-of-one-ulp": (
        make_case(
            [[0.3, -1.5], [0.3, -1.5]],
            [-1.5, -1.5],
            [-5e9, -1e10],
            P=_P14,
            lo=[-0.5, -0.5],
            hi=[INF, INF],
            rho=[0.5, 0.5],
        ),
        [-5e9 - _P14[0, 1] / _P14[0, 0] * (-0.5 + 1e10), -0.5],
        [0.0, 0.0],
    ),
    # long profile: 2e7 u - 3e7 + s >= 0 (price 100) under k = -1e12 with weight 1e-3: the
    # pull 2e-3 (u + 1e12) equals the price 100 * 2e7 at u* = 0 exactly, slack 3e7. The
    # interval solver compared costs of 1e21 that differ by 2e-3 between u = 0 and the
    # breakpoint 1.5, and returned 1.5 FILTERED; the closed form's slack, a difference of two
    # 2e19 terms, came out 447 short of its row (UNSAFE)
    "slack-price-balancing-a-1e12-pull": (
        make_case([[2e7]], [-3e7], [-1e12], P=[[1e-3]], rho=[100.0]),
        [0.0],
        [3e7],
    ),
    # long profile (osqp, piqp, proxqp at their iteration limits): the soft row 1e7 u1 - 3e7 u2
    # >= 3e7 (price 3) and its hard opposite hold u1 = 3 + 3 u2; with u1 + u2 <= -1, u2 <= -1,
    # and the 1e6-weighted pull of u2 toward -0.5 puts it there: u* = (0, -1), no slack
    # (leaving the line costs 9e7 per unit of u2 in slack). The exact iteration dropped the
    # soft row as dependent on its twin, left its slack undetermined (a singular solve), and
    # its NNLS at the vertex kept 1e-9 of the residual: FAILED
    "soft-row-beside-its-hard-opposite": (
        make_case(
            [[1e7, -3e7], [-3.0, -3.0], [-1e7, 3e7]],
            [-3e7, -3.0, 3e7],
            [-3.0, -0.5],
            P=np.diag([1e-6, 1e6]),
            rho=[3.0, INF, INF],
        ),
        [0.0, -1.0],
        [0.0, 0.0, 0.0],
    ),
    # long profile, daqp (auto): two copies of -3000 u1 + 3000 u2 + 1000 >= 0 on their own
    # slacks (prices 1e4 and 0.5), k = (5e7, -1e8) with weights 1e-6 / 1e6: u* = (-0.5, -1) at
    # the lower bounds (the 3e7 price of u1 in slack beats its pull of 100), each slack 500.
    # DAQP's answer was off; the exact iteration, started with one slack at 0 where 500 was
    # needed, cycled between the duplicate rows: FAILED on a filter's first solve. Starts now
    # have every slack raised to what its row needs
    "duplicate-soft-rows-start-with-a-slack-short": (
        make_case(
            [[-3000.0, 3000.0], [-3000.0, 3000.0], [0.0, 0.0]],
            [1000.0, 1000.0, 1.0],
            [5e7, -1e8],
            P=np.diag([1e-6, 1e6]),
            lo=[-0.5, -1.0],
            hi=[0.5, 1.0],
            rho=[1e4, 0.5, INF],
        ),
        [-0.5, -1.0],
        [500.0, 500.0, 0.0],
    ),
    # row -3u - 3 + s >= 0, u in [-0.5, 0.5] pulled to -0.5 by k = -3e10: s* = 1.5. Clarabel's
    # s = 164.6 passed the degenerate-point check, whose tolerance followed the 6e16 pull on u
    "slack-cost-under-3e10-nominal": (
        make_case([[-3.0]], [-3.0], [-3e10], P=[[1e6]], lo=[-0.5], hi=[0.5], rho=[3.0]),
        [-0.5],
        [1.5],
    ),
    # long profile: two copies of 1.7 u >= 0 and a zero row, k = -3000: u* = 0 exactly. Rows
    # with c = 0 have terms of the size of u itself, so the general iteration's answer from a
    # far centre (-4.5e-13, or 1e-55 judged against terms of 1e-55) was refused: FAILED
    "duplicate-rows-through-the-origin": (
        make_case([[1.7], [1.7], [0.0]], [0.0, 0.0, 0.0], [-3000.0], P=[[100.0]]),
        [0.0],
        [0.0, 0.0, 0.0],
    ),
    # long profile, osqp, flaky (a used filter only): three copies of -3 s - 3 >= 0 and its
    # opposite (s = u1 + u2 + u3 = -1 exactly), k = -3e8: u* = -1/3 each. The answer 4.5e-6 off
    # along the rows' null space was kept over the exact polish ("the candidate was a KKT point
    # too"): of two KKT points to tolerance the one with the smaller defect is now kept
    "equality-slab-under-3e8-nominal": (
        make_case([[-3.0] * 3] * 3 + [[3.0] * 3], [-3.0, -3.0, -3.0, 3.0], [-3e8] * 3),
        [-1 / 3] * 3,
        [0.0] * 4,
    ),
    # long profile, proxqp (at its iteration limit): FAILED. Rows 1 and 2 are duplicates; from
    # the vertex the exact iteration's step kept row 1 and the duplicate, moved by rounding
    # (-1e-6), blocked it at alpha = 0, and the two swapped until the iteration limit
    "duplicate-rows-at-a-vertex-3e10-nominal": (
        make_case(
            [[-3.0, -3.0], [-3.0, 0.5], [-3.0, 0.5]],
            [-2.0, -3.0, -3.0],
            [-3e10, -3e10],
            lo=[-1.0, -0.5],
            hi=[1.0, 0.5],
        ),
        [-1.0, 0.0],
        [0.0] * 3,
    ),
    # long profile, batch, proxqp (claims infeasible): FAILED, the same duplicate-row cycle;
    # rows 0 and 1 give u1 <= 11/30 with u2 = u3 = -0.5 at their bounds
    "duplicate-rows-dense-weight-1e10-nominal": (
        make_case(
            [[-15.0, -10.0, -30.0], [-15.0, -10.0, -30.0], [-3.0, -3.0, -3.0]],
            [-14.5, -14.5, -1.0],
            [3e9, -1e10, -1e10],
            P=[
                [0.30405639949369795, -0.006700115629020616, 0.016674490587579662],
                [-0.006700115629020616, 0.40611912648725784, -0.41793153275351],
                [0.016674490587579662, -0.41793153275351, 1.7031436367076147],
            ],
            lo=[-0.5] * 3,
            hi=[0.5] * 3,
        ),
        [11 / 30, -0.5, -0.5],
        [0.0] * 3,
    ),
    # long profile, clarabel: the nominal (-1e12, 2e12) is along the normal of u1 - 2 u2 >= 0
    # (three copies), u* = 0; the vertex (1/9, 1/18) with the row -3 u1 - 3 u2 + 0.5 >= 0 has a
    # multiplier of -2.5e-14 of its terms, which DUAL_RTOL = 1e-13 (and the degenerate point's
    # NNLS at 1e-12) accepted: FILTERED 0.11 off. Both tolerances are now 2e-15 (9 ulps)
    "nominal-along-a-row-normal-2e12": (
        make_case(
            [[1.0, -2.0]] * 3 + [[-3.0, -3.0]],
            [0.0, 0.0, 0.0, 0.5],
            [-1e12, 2e12],
            lo=[-1.0, -0.5],
            hi=[1.0, 0.5],
        ),
        [0.0, 0.0],
        [0.0] * 4,
    ),
}


@pytest.mark.parametrize("name", sorted(FEASIBLE_REGRESSIONS))
def test_feasible_regression_cases_on_every_solver(name):
    """Each minimal case: the exact reference matches the hand answer, every solver's too."""
    case, u_star, s_star = FEASIBLE_REGRESSIONS[name]
    ref = reference(case)
    assert ref.feasible
    np.testing.assert_allclose(ref.u, u_star, rtol=1e-12)
    np.testing.assert_allclose(ref.sigma, s_star, rtol=1e-12)
    found = _fresh_problems(case, ref)
    assert not found, "\n".join(found)


def test_closed_form_keeps_the_row_under_a_3e10_nominal():
    """Long profile: the closed form's projection from k = -3e10 left the row 0.17 u - 0.3 >= 0
    at -6.9e-7 (1.1e-6 of its terms), FILTERED."""
    case = make_case([[0.17]], [-0.30000000000000004], [-3e10])
    res = solve_case(case, "closed_form")
    assert problems(case, res, reference(case)) == []


def test_closed_form_meets_a_row_through_the_origin():
    """Long profile: 500 u >= 0 from k = -3 (u* = 0, where the row's terms vanish): the
    refined projection rounded to u = -5e-48, the row violated by all of its terms, FILTERED,
    in solve and in solve_batch. Its last step is doubled when it rounds to the wrong side."""
    case = make_case([[500.0]], [0.0], [-3.0], P=[[2.027830891932321]])
    flt = case.filter("closed_form")
    res = flt.solve(case.state())
    assert problems(case, res, reference(case)) == []
    U = flt.solve_batch(np.stack([case.state()] * 3))
    assert np.all(U >= 0.0) and np.all(U <= 1e-40)


@pytest.mark.parametrize("solver", ["interval", "auto"])
def test_interval_least_violating_under_a_tiny_contradiction(solver):
    """Long profile: rows -3u - 1 >= 0 and 3u + 0.999997 >= 0 (a 3.3e-7 contradiction); an
    absolute tie tolerance let the endpoint u = -1/3 (violation 1e-11) pass as least-violating
    (5e-12)."""
    case = make_case([[-3.0], [3.0]], [-1.0, 0.999997], [-3.0], P=[[10.0]])
    res = solve_case(case, solver)
    assert problems(case, res, reference(case)) == []


def test_free_input_beside_a_heavy_one_is_exact():
    """Long profile: u1 (weight 1e-6) is in no row, so u1* = k1 = -3 exactly; osqp, piqp and
    proxqp returned FILTERED u1 = -2.99996 (3.8e-5 off) from the exact iteration started at the
    nominal: its equality solve kept the rounding of the gradient at a far centre. It is now
    refined once more centred on the answer (1.5e-7 off, allowed 1e-6)."""
    case = make_case(
        [[0.0, 0.3, -0.5], [0.0, 0.3, -0.5], [0.0, -3.0, -3.0]],
        [-3.0, -3.0, -3.0],
        [-3.0, -3.0, -3.0],
        P=np.diag([1e-6, 1e-6, 1e6]),
    )
    ref = reference(case)
    np.testing.assert_allclose(ref.u, [-3.0, 3.125, -4.125], rtol=1e-12)
    found = _fresh_problems(case, ref)
    assert not found, "\n".join(found)


# --- optima the float data do not fix: backward optimality (qp_cases.backward_optimal) --------

_K3 = np.array([-3.0, -3.0, -3.0])
_A3 = np.array([-3.0, -3.0, 0.3])
#: row 1 held with equality (rows 1 and 3 are opposite): the projection of k onto its plane
_U3 = _K3 - (_A3 @ _K3 - 3.0) / (_A3 @ _A3) * _A3
_S2 = -29999.95757359313 / 3e4  # u1 + u2 on the hard row's boundary
#: rows 0 and 1 held with equality: the projection of k = (0, -3000, -3000) onto
#: u1 + 3 u2 + 3 u3 = -3 in the metric diag(100, 10, 10), in exact rationals then rounded
_T4 = (-18000 + 3) / (Fraction(1, 100) + Fraction(9, 10) + Fraction(9, 10))
_U4 = np.array([float(-Fraction(1, 100) * _T4)] + [float(-3000 - Fraction(3, 10) * _T4)] * 2)

#: name -> (case, the answer by hand, a direction the data fix the answer least along,
#: (a step along it that stays backward optimal, one that does not))
ILL_POSED = {
    # long profile, every backend: row 4 is 10 x row 1 but for 10 * 0.3 != 3 in binary (a tilt
    # of 1e-17 of its terms), which in exact arithmetic adds u3 >= 0 on row 1's plane: the
    # exact optimum of the float data is (-0.5, -0.5, 0), cost 21.5; with row 4 exactly 10 x
    # row 1 it is the projection _U3 (cost 10.99), which every backend returns
    "row-within-an-ulp-of-a-multiple": (
        make_case(
            [[-3, -3, 0.3], [-3, -3, -3], [3, 3, -0.3], [-30, -30, 3]], [-3, -3, 3, -30], _K3
        ),
        _U3,
        np.array([1.0, -1.0, 0.0]),
        (1e-15, 1e-9),  # elsewhere the data fix the answer to rounding
    ),
    # long profile: the soft row (price 3) and the hard row oppose each other with multipliers
    # 3 on coefficients 3e4, terms of 1.8e5 beside the cost gradient of 5e-6 they balance; the
    # split of u1 + u2 = _S2 between the inputs is fixed only by that gradient, so one ulp of
    # the rows moves it by 2e-5: backends return it 1.5e-6 to 3.6e-6 from the symmetric u*
    "opposed-rows-under-a-flat-cost": (
        make_case(
            [[-3e4, -3e4], [3e4, 3e4]],
            [-3e4, 29999.95757359313],
            [-3.0, -3.0],
            P=1e-6 * np.eye(2),
            rho=[3.0, INF],
        ),
        np.array([_S2 / 2, _S2 / 2]),
        np.array([1.0, -1.0]),
        (1e-4, 1e-3),
    ),
    # long profile, batch, every backend: row 2 is 0.1 x row 1 but for the last bit of its
    # coefficients (0.1 * 3 != 0.30000000000000004), which in exact arithmetic adds
    # u2 + u3 >= -1 on the rows' plane: the exact optimum is (0, -0.5, -0.5), its multiplier
    # 1e21; with row 2 exactly a tenth of row 1 it is the projection _U4, which every backend
    # returns, its rows held to 24 ulps of their terms
    "row-an-ulp-from-a-tenth-of-its-opposite": (
        make_case(
            [[-1, -3, -3], [1, 3, 3], [0.1] + [0.30000000000000004] * 2, [-1, -3, -3]],
            [-3, 3, 0.30000000000000004, -3],
            [0.0, -3000.0, -3000.0],
            P=np.diag([100.0, 10.0, 10.0]),
        ),
        _U4,
        np.array([0.0, 1.0, -1.0]),
        (1e-11, 1e-9),
    ),
}


@pytest.mark.parametrize("name", sorted(ILL_POSED))
def test_answers_the_data_do_not_fix_are_backward_optimal(name):
    """Each case: the hand answer is backward optimal and so is every solver's (problems()
    accepts it), while the criterion still refuses a scaled answer, the nominal, and a step
    along the least-fixed direction beyond what 32 ulps of the data allow."""
    case, u_hand, d, (inside, outside) = ILL_POSED[name]
    ref = reference(case)
    assert ref.feasible
    sigma = (
        np.where(np.isfinite(case.rho), np.maximum(0.0, -(case.A @ u_hand + case.c)), 0.0)
        if case.rho is not None
        else None
    )
    assert backward_optimal(case, u_hand, sigma)
    assert backward_optimal(case, u_hand + inside * d, sigma)
    assert not backward_optimal(case, u_hand + outside * d, sigma)
    assert not backward_optimal(case, 1.5 * u_hand, sigma)
    assert not backward_optimal(case, case.k, sigma)
    found = _fresh_problems(case, ref)
    assert not found, "\n".join(found)


def test_backward_optimal_is_strict_where_the_data_fix_the_optimum():
    """On a well-conditioned QP (u1 + u2 >= 1 from k = 0, u* = (0.5, 0.5)), backward
    optimality is the exact optimum to rounding: 1e-9 off is refused, in any direction."""
    case = make_case([[1.0, 1.0]], [-1.0], [0.0, 0.0])
    u = np.array([0.5, 0.5])
    assert backward_optimal(case, u)
    for d in ([1e-9, -1e-9], [1e-9, 1e-9], [-1e-9, 0.0]):
        assert not backward_optimal(case, u + np.array(d))


#: name -> a QP feasible in exact arithmetic only through a tilt of one ulp (a row within an ulp
#: of a multiple of another: its only points are 1e13 away, where the rows hold by 1e-16 of
#: their terms); perturbed by 32 ulps it has no point, so INFEASIBLE is a right answer too
ULP_FEASIBLE = {
    # long profile: rows 1 and 4 give -3 s + 0.3 u3 = 3 (s = u1 + u2); row 3 is 0.1 x row 1
    # but for its coefficients' last bit, less 3e-4: on row 1's plane it needs a tilt of 1e-17
    # times u to carry 3e-4
    "row-an-ulp-from-a-tenth-of-another": make_case(
        [[-3.0, -3.0, 0.3], [-3.0, -3.0, -3.0], [-0.30000000000000004] * 2 + [0.03], [3, 3, -0.3]],
        [-3.0, -3.0, -0.30030000000000007, 3.0],
        [-3.0, -3.0, -3.0],
    ),
    # long profile, batch: rows 0, 2 and 3 give -1.5 u1 + 0.3 u2 = 3; row 1 is 10 x row 0 (3 is
    # not 10 x 0.3 in binary) less 0.03
    "row-an-ulp-from-ten-times-another": make_case(
        [[-1.5, 0.3], [-15.0, 3.0], [-1.5, 0.3], [1.5, -0.3]], [-3.0, -30.03, -3.0, 3.0], [-3, -3]
    ),
}


def _rows_contradicting_by_4e_6(k: float) -> Case:
    """s = u1 + u2 <= -2/3 (twice) and >= -2/3 (three ways, one of them 1.4e-6 higher)."""
    return make_case(
        [[-3.0, -3.0], [3.0, 3.0], [3.0, 3.0], [-3.0, -3.0]],
        [-2.0, 2.0, 1.9999957573593128, -2.0],
        [k, k],
        P=np.diag([10.0, 100.0]),
    )


def test_qp_infeasible_only_by_ulps_at_its_far_optimum_may_be_filtered():
    """Long profile, every backend: the rows contradict by 4.2e-6, but from k = -3e8 the
    nominal's projection onto s = -2/3 is u ~ (2.5e8, -2.5e8), along the rows' null space,
    where 4.2e-6 is 3e-15 of the terms (14 ulps): FILTERED there is the exact optimum of the
    data perturbed by 32 ulps, so problems() accepts it (INFEASIBLE too). From k = -3 the
    same rows are infeasible beyond any rounding, and the projection is refused."""
    far = _rows_contradicting_by_4e_6(-3e8)
    ref = reference(far)
    assert not ref.feasible
    t = (-2.0 / 3.0 + 6e8) / 0.11  # u = k + t P^-1 (1, 1) on s = -2/3
    u_far = np.array([-3e8 + 0.1 * t, -3e8 + 0.01 * t])
    assert backward_optimal(far, u_far)
    found = _fresh_problems(far, ref)
    assert not found, "\n".join(found)
    near = _rows_contradicting_by_4e_6(-3.0)
    t = (-2.0 / 3.0 + 6.0) / 0.11
    u_near = np.array([-3.0 + 0.1 * t, -3.0 + 0.01 * t])
    assert not backward_optimal(near, u_near)
    row = _Row(u_near, cbfkit.Status.FILTERED, np.zeros(4))
    assert any("the QP is infeasible" in p for p in problems(near, row, reference(near)))


@pytest.mark.parametrize("name", sorted(ULP_FEASIBLE))
def test_qp_feasible_only_through_an_ulp_may_be_infeasible(name):
    """The exact reference finds the far point; the criterion accepts INFEASIBLE because the
    data perturbed by 32 ulps have none (and every solver's answer passes problems()), while a
    well-posed feasible QP, a slab 1e-9 wide, is never accepted as infeasible."""
    case = ULP_FEASIBLE[name]
    ref = reference(case)
    assert ref.feasible and float(np.abs(ref.u).max()) > 1e12
    assert backward_infeasible(case)
    assert not backward_infeasible(make_case([[1.0, 1.0], [-1.0, -1.0]], [-1.0, 1 + 1e-9], [0, 0]))
    found = _fresh_problems(case, ref)
    assert not found, "\n".join(found)
