"""Shared fixtures: small systems with hand-derived answers, and the Bolt design model."""

from __future__ import annotations

import itertools
import os

import numpy as np
import pytest
import sympy as sp

import cbfkit

# Generic (qpsolvers.solve_problem) backends other than these run only on request: some are
# very slow per call (e.g. JAX-based qpax, tens of ms with compilation), which would make the
# suite take many minutes wherever they happen to be installed.
TESTED_GENERIC = ("quadprog",)


def is_tested_backend(name: str) -> bool:
    """Native backends, TESTED_GENERIC, and every backend with CBFKIT_TEST_GENERIC=all."""
    from cbfkit.qp.backends import NATIVE

    return (
        name in NATIVE or name in TESTED_GENERIC or os.environ.get("CBFKIT_TEST_GENERIC") == "all"
    )


def require_tested_backend(name: str) -> None:
    """Skip, visibly, a generic backend outside TESTED_GENERIC unless CBFKIT_TEST_GENERIC=all."""
    if not is_tested_backend(name):
        pytest.skip(f"generic backend {name!r}: set CBFKIT_TEST_GENERIC=all to test it (slow)")


def takes_slack(name: str) -> bool:
    """Whether a solver takes l1 slack columns (a QP backend that needs a positive definite
    Hessian does not: their Hessian entries are 0)."""
    from cbfkit.qp import registry

    return name in ("auto", *registry.EXACT) or not registry.info(name).definite


def require_slack(name: str) -> None:
    """Skip, visibly, a solver that does not take l1 slack columns."""
    if not takes_slack(name):
        pytest.skip(f"{name!r} needs a positive definite Hessian: it takes no l1 slack")


BOLT = {"m1": 221e3, "k1": 1225e3, "d1": 5e3, "m2": 3e3, "k2": 500e3, "d2": 0.5e3}


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261212)


@pytest.fixture
def bolt_symbols():
    x = sp.symbols("x1:5", real=True)
    F_g, F_w = sp.symbols("F_g F_w", real=True)
    m1, k1, d1, m2, k2, d2 = sp.symbols("m1 k1 d1 m2 k2 d2", positive=True)
    return x, F_g, F_w, (m1, k1, d1, m2, k2, d2)


def make_bolt_plant(bolt_symbols, values: dict[str, float]) -> cbfkit.ControlAffineSystem:
    """The paper's design model (eqs. 16-20) with g = -e_4/m2 (from m2 x4' = F_m - F_g - d2 x4;
    the printed sign of eq. 20 is wrong), with the parameter values ``values`` (by name)."""
    (x1, x2, x3, x4), F_g, F_w, (m1, k1, d1, m2, k2, d2) = bolt_symbols
    return cbfkit.ControlAffineSystem(
        states=(x1, x2, x3, x4),
        inputs=[F_g],
        disturbances=[F_w],
        f=[x3, x4, (-d1 * x3 - k1 * x1 - k2 * (x1 - x2)) / m1, (-d2 * x4 + k2 * (x1 - x2)) / m2],
        g=[[0], [0], [0], [-1 / m2]],
        e=[[0], [0], [1 / m1], [0]],
        params={s: values[str(s)] for s in (m1, k1, d1, m2, k2, d2)},
    )


@pytest.fixture
def bolt_plant(bolt_symbols) -> cbfkit.ControlAffineSystem:
    """The Bolt design model with the paper's Table 1 values (:data:`BOLT`)."""
    return make_bolt_plant(bolt_symbols, BOLT)


def qp_enumerate(H, q, G, h, tol=1e-9):
    """``min 0.5 z'Hz + q'z  s.t.  G z <= h`` (convex) by enumerating active sets: the exact
    reference of the solver tests.

    Every KKT point of a convex QP is optimal and an optimal multiplier can be chosen on
    linearly independent rows, so some subset of at most ``nz`` rows gives the optimum. A
    subset whose KKT system has no exact solution (singular) is skipped.

    Returns:
        ``(z, multipliers of all rows)``, or None when no point satisfies the rows.
    """
    nz, nc = H.shape[0], G.shape[0]
    best = None
    for size in range(min(nz, nc) + 1):
        for S in itertools.combinations(range(nc), size):
            S = list(S)
            K = np.block([[H, G[S].T], [G[S], np.zeros((size, size))]])
            rhs = np.concatenate([-q, h[S]])
            try:
                sol = np.linalg.solve(K, rhs)
            except np.linalg.LinAlgError:
                continue
            if not np.allclose(K @ sol, rhs, atol=1e-9, rtol=1e-12):
                continue
            z, lam = sol[:nz], sol[nz:]
            scale = 1.0 + max(float(np.abs(h).max(initial=0.0)), float(np.abs(z).max()))
            if size and lam.min() < -tol * (1.0 + np.abs(lam).max()):
                continue
            if nc and (G @ z - h).max() > tol * scale:
                continue
            obj = 0.5 * z @ H @ z + q @ z
            if best is None or obj < best[0] - 1e-12 * (1.0 + abs(obj)):
                full = np.zeros(nc)
                full[S] = lam
                best = (obj, z, full)
    return None if best is None else (best[1], best[2])
