"""Tests of the QP backend layer (cbfkit.qp.backends) against an exact active-set reference.

The reference enumerates active sets (subsets of the rows of G and of the finite bounds, at most
nz of them), solves each equality-constrained KKT system and keeps the primal- and dual-feasible
point: exact up to rounding for the small sizes used here.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import qp_enumerate, require_tested_backend

from cbfkit.errors import CBFKitWarning, DimensionError, SolverError, SolverNotFound
from cbfkit.qp import registry
from cbfkit.qp.backends import KNOWN, available, least_violating, make
from cbfkit.qp.backends.base import CLAIMS_INFEASIBLE, SOLVED

# ---------------------------------------------------------------------------------------------
# Exact reference
# ---------------------------------------------------------------------------------------------


def _stack(G, h, lb, ub):
    eye = np.eye(G.shape[1])
    fl, fu = np.isfinite(lb), np.isfinite(ub)
    return np.vstack([G, -eye[fl], eye[fu]]), np.concatenate([h, -lb[fl], ub[fu]])


def exact_qp(H, q, G, h, lb, ub, tol=1e-9):
    """The exact optimum by active-set enumeration, or None when the QP is infeasible."""
    res = qp_enumerate(H, q, *_stack(G, h, lb, ub), tol=tol)
    return None if res is None else res[0]


def exact_least_violation(H, q, G, h, lb, ub, eps=1e-9):
    """The least-violation problem with a tiny objective weight, solved exactly over (z, s)."""
    nz, nc = H.shape[0], G.shape[0]
    H2 = np.zeros((nz + nc, nz + nc))
    H2[:nz, :nz] = eps * H
    H2[nz:, nz:] = np.eye(nc)
    q2 = np.concatenate([eps * q, np.zeros(nc)])
    G2 = np.hstack([G, -np.eye(nc)])
    inf = np.full(nc, np.inf)
    x = exact_qp(H2, q2, G2, h, np.concatenate([lb, -inf]), np.concatenate([ub, inf]), tol=1e-12)
    z = x[:nz]
    return z, float(max(0.0, (G @ z - h).max()))


def rel_err(z, z_ref):
    return float(np.linalg.norm(z - z_ref) / max(1.0, np.linalg.norm(z_ref)))


# ---------------------------------------------------------------------------------------------
# Problems like the filter's: unit rows, O(1) inputs, optional bounds and l1-slack columns
# ---------------------------------------------------------------------------------------------


def random_qp(rng, nz, nc, bounds=True, slack=0, active=None, H=None):
    m = nz - slack
    if H is None:
        M = rng.standard_normal((m, m))
        H = np.zeros((nz, nz))
        H[:m, :m] = M @ M.T / m + 0.5 * np.eye(m)
    P = H[:m, :m]
    u_nom = rng.standard_normal(m)
    q = np.zeros(nz)
    q[:m] = -P @ u_nom
    q[m:] = rng.uniform(0.5, 5.0, slack)
    G = np.zeros((nc, nz))
    G[:, :m] = rng.standard_normal((nc, m))
    for j in range(slack):
        G[j, m + j] = -1.0
    G /= np.linalg.norm(G, axis=1, keepdims=True)
    h = rng.uniform(-0.5, 1.5, nc)
    if active is True:
        h[0] = G[0, :m] @ u_nom - rng.uniform(0.05, 0.5)
    elif active is False:
        h = np.maximum(h, G[:, :m] @ u_nom + 0.1)
    lb = np.full(nz, -np.inf)
    ub = np.full(nz, np.inf)
    if bounds:
        lb[:m] = -rng.uniform(0.5, 2.0, m)
        ub[:m] = rng.uniform(0.5, 2.0, m)
    lb[m:] = 0.0
    return H, q, G, h, lb, ub


def family(seed, n):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        nz = [1, 2, 4][k % 3]
        slack = 0 if nz == 1 or k % 2 == 0 else int(rng.integers(1, min(nz - 1, 2) + 1))
        nc = int(rng.integers(max(1, slack), 7))
        out.append(
            random_qp(
                rng,
                nz,
                nc,
                bounds=(k // 2) % 2 == 1,
                slack=slack,
                active=[True, False, None][k % 3],
            )
        )
    return out


FAMILY = family(0, 36)
REFERENCE = [exact_qp(*p) for p in FAMILY]


@pytest.fixture(params=KNOWN)
def solver(request):
    name = request.param
    if name not in available():
        pytest.skip(f"solver {name!r} not installed")
    require_tested_backend(name)
    return name


# ---------------------------------------------------------------------------------------------
# Accuracy and persistence
# ---------------------------------------------------------------------------------------------


def takes(solver, H):
    """Whether the backend takes this Hessian (a definite-only one refuses a singular H)."""
    return not (registry.info(solver).definite and np.linalg.eigvalsh(H).min() <= 0.0)


def taken(solver, i=1):
    """``FAMILY[i]``, or for a definite-only backend the first family member of its size it
    takes."""
    nz = FAMILY[i][0].shape[0]
    return next(p for p in [FAMILY[i], *FAMILY] if takes(solver, p[0]) and p[0].shape[0] == nz)


def test_random_problems_agree_with_exact_reference(solver):
    checked = 0
    for (H, q, G, h, lb, ub), z_ref in zip(FAMILY, REFERENCE, strict=True):
        if not takes(solver, H):
            with pytest.raises(ValueError, match="needs a positive definite Hessian"):
                make(solver, H, G.shape[0])
            continue
        sol = make(solver, H, G.shape[0]).solve(q, G, h, lb, ub)
        if z_ref is None:
            assert sol.status == "infeasible"
            continue
        assert sol.status == "optimal", sol
        assert rel_err(sol.z, z_ref) <= 1e-6, (solver, sol, z_ref)
        assert sol.max_violation <= 1e-7
        checked += 1
    assert checked >= (15 if registry.info(solver).definite else 25)


@pytest.mark.parametrize("nz, nc, slack", [(1, 2, 0), (2, 4, 0), (3, 4, 1)])
def test_persistent_backend_sequence_never_stale(solver, nz, nc, slack):
    rng = np.random.default_rng(10 + nz)
    H = random_qp(rng, nz, nc, slack=slack)[0]
    if not takes(solver, H):
        pytest.skip(f"{solver} needs a positive definite Hessian (slack columns here)")
    b = make(solver, H, nc)
    prev = None
    for k in range(16):
        p = random_qp(rng, nz, nc, slack=slack, active=k % 2 == 1, H=H)
        if k % 4 == 3 and prev is not None:
            # only h changes, relaxing the previously active row: the stale-warm-start trap
            p = (H, prev[1], prev[2], prev[3] + 5.0, prev[4], prev[5])
        z_ref = exact_qp(*p)
        sol = b.solve(*p[1:])
        if z_ref is None:
            assert sol.status == "infeasible"
        else:
            assert sol.status == "optimal"
            assert rel_err(sol.z, z_ref) <= 1e-6, (k, sol, z_ref)
        prev = p


def test_proxqp_warm_start_by_option_is_never_stale():
    rng = np.random.default_rng(21)
    H, q, G, h, lb, ub = random_qp(rng, 2, 3, active=True)
    b = make("proxqp", H, 3, {"initial_guess": "WARM_START_WITH_PREVIOUS_RESULT"})
    for k in range(8):
        h_k = h + (5.0 if k % 2 else 0.0)  # only h changes: the old answer looks converged
        sol = b.solve(q, G, h_k, lb, ub)
        assert rel_err(sol.z, exact_qp(H, q, G, h_k, lb, ub)) <= 1e-6, k


def test_nearly_parallel_rows_are_not_infeasible(solver):
    # min 3.34 u^2 - 15.08 u  s.t.  u <= 0.665, u <= 0.66 (ProxQP once called it infeasible)
    H, q = np.array([[6.68]]), np.array([-15.08])
    G, h = np.array([[1.0], [1.0]]), np.array([0.665, 0.66])
    sol = make(solver, H, 2).solve(q, G, h, np.array([-np.inf]), np.array([np.inf]))
    assert sol.status == "optimal"
    assert abs(sol.z[0] - 0.66) <= 1e-7


def test_weakly_active_row_is_exact(solver):
    # the row passes through the unconstrained optimum (zero multiplier): interior-point
    # answers are only sqrt(mu) accurate there unless polished
    H = np.diag([1.0, 2.0])
    q = np.array([-1.0, -2.0])  # optimum (1, 1)
    G = np.array([[1.0, 1.0], [1.0, -1.0]]) / np.sqrt(2.0)
    h = np.array([2.0 / np.sqrt(2.0), 1.0])
    sol = make(solver, H, 2).solve(q, G, h, np.full(2, -np.inf), np.array([1.0, np.inf]))
    assert np.abs(sol.z - [1.0, 1.0]).max() <= 1e-7


def test_returned_z_is_a_private_copy(solver):
    H, q, G, h, lb, ub = taken(solver)
    b = make(solver, H, G.shape[0])
    first = b.solve(q, G, h, lb, ub)
    kept = first.z.copy()
    first.z[:] = 1e6
    second = b.solve(q, G, h, lb, ub)
    assert not np.shares_memory(first.z, second.z)
    np.testing.assert_allclose(second.z, kept, rtol=0, atol=1e-9)
    third = b.solve(
        *random_qp(np.random.default_rng(3), H.shape[0], G.shape[0], active=True, H=H)[1:]
    )
    assert not np.shares_memory(second.z, third.z)
    np.testing.assert_allclose(second.z, kept, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Infeasibility is certified
# ---------------------------------------------------------------------------------------------


def infeasible_family(n=6):
    rng = np.random.default_rng(7)
    out = []
    while len(out) < n:
        k = len(out)
        nz = [1, 2, 3][k % 3]
        p = random_qp(rng, nz, 3, bounds=k % 2 == 0, slack=1 if nz == 3 else 0)
        H, q, G, h, lb, ub = p
        if k % 2:
            G[1], h[0], h[1] = -G[0], -abs(h[0]) - 0.2, -0.3  # a contradicting pair
        else:
            h -= 1.5
        if exact_qp(H, q, G, h, lb, ub) is None:
            out.append((H, q, G, h, lb, ub))
    return out


INFEASIBLE = infeasible_family()
LV_REFERENCE = [exact_least_violation(*p) for p in INFEASIBLE]


def test_infeasible_is_certified_with_least_violating_point(solver):
    checked = 0
    for p, (z_ref, v_ref) in zip(INFEASIBLE, LV_REFERENCE, strict=True):
        H, q, G, h, lb, ub = p
        if not takes(solver, H):
            continue
        checked += 1
        sol = make(solver, H, G.shape[0]).solve(q, G, h, lb, ub)
        assert sol.status == "infeasible"
        assert sol.path == "certified"
        assert np.all(np.isfinite(sol.z))
        assert np.all(sol.z >= lb) and np.all(sol.z <= ub)
        assert rel_err(sol.z, z_ref) <= 1e-6, (solver, sol.z, z_ref)
        assert abs(sol.max_violation - v_ref) <= 1e-7
    assert checked >= 1


def test_least_violating_helper():
    for p, (z_ref, v_ref) in zip(INFEASIBLE, LV_REFERENCE, strict=True):
        z, v = least_violating(*p)
        assert rel_err(z, z_ref) <= 1e-6
        assert abs(v - v_ref) <= 1e-7
    # on a feasible QP: the optimum, violation 0
    p, z_ref = FAMILY[0], REFERENCE[0]
    z, v = least_violating(*p)
    assert rel_err(z, z_ref) <= 1e-7 and v <= 1e-9
    H, q, G, h, lb, ub = FAMILY[1]
    with pytest.raises(DimensionError, match=r"needs G \(nc, 2\)"):
        least_violating(H, q, G[:, :1], h, lb, ub)
    with pytest.raises(SolverError, match="bounds cross"):
        least_violating(
            np.eye(1), np.zeros(1), np.ones((1, 1)), np.ones(1), np.ones(1), -np.ones(1)
        )


def _fake(outcome, z=None):
    def attempt(q, G, h, lb, ub):
        return (
            (None if z is None else np.array(z, dtype=float)),
            None,
            outcome,
            "fake status",
            7,
            1e-6,
        )

    return attempt


def test_false_infeasibility_claim_is_overruled():
    H, q, G, h, lb, ub = FAMILY[0]
    z_ref = REFERENCE[0]
    b = make("daqp", H, G.shape[0])
    b._solve = _fake(CLAIMS_INFEASIBLE)  # the warm path lies, the cold one is real
    sol = b.solve(q, G, h, lb, ub)
    assert sol.status == "optimal" and sol.path == "cold"
    assert rel_err(sol.z, z_ref) <= 1e-9


def test_wrong_answer_falls_back_to_reference_with_one_warning():
    H, q, G, h, lb, ub = FAMILY[0]
    z_ref = REFERENCE[0]
    b = make("daqp", H, G.shape[0])
    b._solve = b._solve_cold = _fake(SOLVED, np.full(H.shape[0], np.nan))
    with pytest.warns(CBFKitWarning, match="reference solver"):
        sol = b.solve(q, G, h, lb, ub)
    assert sol.path == "reference" and rel_err(sol.z, z_ref) <= 1e-6
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a second warning from the same backend would raise
        sol = b.solve(q, G, h, lb, ub)
    assert sol.path == "reference"


def test_wrong_answer_without_fallback_raises():
    H, q, G, h, lb, ub = FAMILY[0]
    b = make("daqp", H, G.shape[0], fallback=False)
    b._solve = b._solve_cold = _fake(SOLVED, np.full(H.shape[0], 1e3))
    with pytest.raises(SolverError, match=r"'daqp'.*fake status.*fallback=True"):
        b.solve(q, G, h, lb, ub)


def test_wrong_shapes_raise_before_the_native_call(solver):
    H, q, G, h, lb, ub = taken(solver)
    b = make(solver, H, G.shape[0])
    with pytest.raises(DimensionError, match=r"needs numpy arrays q \(2,\).*got q \(1,\)"):
        b.solve(q[:1], G, h, lb, ub)
    with pytest.raises(DimensionError, match="got q list"):
        b.solve(list(q), G, h, lb, ub)


class _Boom:
    """Stands in for a native solver (or qpsolvers) whose every call raises."""

    def __getattr__(self, name):
        def fail(*args, **kwargs):
            raise RuntimeError("boom")

        return fail

    def __call__(self, *args, **kwargs):  # a native solver that is one function
        raise RuntimeError("boom")


def test_backend_exception_is_chained(solver):
    H, q, G, h, lb, ub = taken(solver)
    b = make(solver, H, G.shape[0])
    b.solve(q, G, h, lb, ub)
    for attr in ("native", "_fast", "_qpsolvers"):
        if getattr(b, attr, None) is not None:
            setattr(b, attr, _Boom())
    with pytest.raises(
        SolverError, match=rf"'{solver}' raised RuntimeError.*boom.*another solver"
    ) as info:
        b.solve(q, G, h, lb, ub)
    assert isinstance(info.value.__cause__, RuntimeError)


# ---------------------------------------------------------------------------------------------
# Construction errors
# ---------------------------------------------------------------------------------------------


def test_unknown_solver_lists_installed_and_the_fix():
    with pytest.raises(
        SolverNotFound,
        match=r"unknown solver 'osqpp'.*did you mean 'osqp'.*Installed solvers: \[.*'daqp'",
    ):
        make("osqpp", np.eye(1), 1)
    missing = next(
        (n for n in KNOWN if n not in available() and n in ("gurobi", "mosek", "cvxopt", "scs")),
        None,
    )
    if missing is not None:
        with pytest.raises(
            ImportError, match=rf'not installed.*pip install "qpsolvers\[{missing}\]"'
        ):
            make(missing, np.eye(1), 1)


@pytest.mark.parametrize(
    "H, nc, exc, match",
    [
        (np.ones(3), 1, DimensionError, r"square matrix.*got shape \(3,\)"),
        (np.ones((2, 3)), 1, DimensionError, r"got shape \(2, 3\)"),
        (np.array([[1.0, 2.0], [0.0, 1.0]]), 1, ValueError, "symmetric"),
        (np.array([[1.0, 0.0], [0.0, -1.0]]), 1, ValueError, "positive semidefinite.*-1"),
        (np.array([[np.nan]]), 1, ValueError, "finite"),
        (np.eye(2), 0, DimensionError, "nc .* must be >= 1, got 0"),
        (np.eye(2), 2.0, DimensionError, "must be an integer"),
    ],
)
def test_bad_problem_raises_clear_errors(H, nc, exc, match):
    with pytest.raises(exc, match=match):
        make("daqp", H, nc)


def test_bad_options_raise_at_make(solver):
    with pytest.raises(ValueError, match="options must be a mapping"):
        make(solver, np.eye(2), 1, options=[("x", 1)])
    if solver in ("daqp", "osqp", "clarabel", "proxqp", "piqp", "goldfarb_idnani"):
        match = r"unknown option\(s\) \['no_such_option'\].*Valid options"
    else:
        match = r"failed on a trivial QP with options \{'no_such_option': 1\}"
    with pytest.raises(ValueError, match=match):
        make(solver, np.eye(2), 1, options={"no_such_option": 1})


def test_options_merge_over_defaults():
    b = make("osqp", np.eye(2), 1, options={"eps_abs": 1e-8})
    assert b.options["eps_abs"] == 1e-8 and b.options["polishing"] is True
    with pytest.raises(ValueError, match="'polishing'"):
        make("osqp", np.eye(2), 1, options={"polish": True})
    assert make("daqp", np.eye(2), 1).options == {"primal_tol": 1e-9, "eta_prox": 1e-12}


def test_available_lists_native_first():
    names = available()
    natives = [
        n for n in names if n in ("goldfarb_idnani", "daqp", "osqp", "clarabel", "proxqp", "piqp")
    ]
    assert names[: len(natives)] == natives
    assert "clarabel" in names  # a hard dependency
    for n in natives:
        assert make(n, np.eye(1), 1).native is not None


def test_generic_path_has_no_native_object():
    H, q, G, h, lb, ub = FAMILY[4]
    b = make("clarabel", H, G.shape[0], generic=True)
    assert b.native is None
    assert rel_err(b.solve(q, G, h, lb, ub).z, REFERENCE[4]) <= 1e-6


def test_osqp_keeps_stdout_clean(capfd):
    H = random_qp(np.random.default_rng(1), 2, 3)[0]
    b = make("osqp", H, 3)
    for k in range(6):
        p = random_qp(np.random.default_rng(k), 2, 3, active=k % 2 == 1, H=H)
        b.solve(*p[1:])  # inactive steps: no active set, where OSQP would print
    out, _ = capfd.readouterr()
    assert out == ""


def test_multipliers_when_given_are_the_qps(solver):
    checked = 0
    for (H, q, G, h, lb, ub), z_ref in zip(FAMILY, REFERENCE, strict=True):
        if z_ref is None or np.isfinite(lb).any() or np.isfinite(ub).any():
            continue  # rows only: then H z + q + G^T y = 0 identifies y's sign convention
        sol = make(solver, H, G.shape[0]).solve(q, G, h, lb, ub)
        if sol.y is None:
            continue
        assert sol.y.shape == (G.shape[0],)
        assert np.all(sol.y >= -1e-7)
        np.testing.assert_allclose(H @ sol.z + q + G.T @ sol.y, 0.0, atol=1e-5)
        assert abs(sol.y @ (G @ sol.z - h)) <= 1e-6  # complementarity
        checked += 1
    if solver != "clarabel":  # Clarabel's multipliers are not read (they cost ~5 us)
        assert checked >= 3
