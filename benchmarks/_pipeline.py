"""The bare pipeline: QP rows written by hand on plain floats, one persistent native solver.

This is the floor of a multi-input filter step: what a user who writes the HOCBF rows of one
plant by hand, on Python floats, and keeps one native solver object updated per step would pay.
``flt.solve(x)`` on the same plant and states is measured against it (target: within 1.5x).

Two plants, both with input bounds:

- **robot 2x5**: a planar double integrator (``p'' = u``, ``|u_i| <= 3``) among four disc
  obstacles (relative degree 2, ``alpha = [2, 2]``) with a speed limit ``|v| <= 1.5``
  (relative degree 1, ``alpha = 2``); nominal ``k = (goal - p) - 1.5 v``.
- **swarm 10x20**: five planar single integrators (``p_i' = u_i``, ``|u_ij| <= 1``) with the
  ten pairwise separations ``|p_i - p_j| >= 0.5``, five workspace discs ``|p_i| <= 3`` and five
  clearances of a central obstacle ``|p_i| >= 0.5`` (all relative degree 1, ``alpha = 1``);
  nominal ``k_i = goal_i - p_i`` (each robot to the far side of a circle).

For each, :func:`rows` is the hand derivation of the rows ``a . u + c >= 0`` (checked against
``flt.constraints(x)`` on every state), written into preallocated ``G`` (``-a``) and ``h``
(``c``) with one slice assignment each; the bare solvers below take ``G``, ``h`` and the nominal
from there, with cbfkit's settings for that solver (the same accuracy) and the data laid out
once in each solver's own format. States (:attr:`Plant.sample`): seeded draws in the safe set
(robot: position in [-0.5, 4] x [-2, 2] outside the obstacles, speed within the limit; swarm:
positions in the annulus 0.5 <= |p_i| <= 2.5, pairwise separated); the anchors suite keeps the
ones where the filter is active.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Step = Callable[[np.ndarray], np.ndarray]

# robot 2x5
OBSTACLES = ((1.5, 0.3), (2.5, -0.8), (3.0, 1.0), (1.0, -1.2))
OBSTACLE_R = 0.4
V_MAX = 1.5
A_MAX = 3.0
GOAL = (4.0, 0.0)
KD = 1.5
A1 = A2 = A_SPEED = 2.0
# swarm 10x20
N_ROBOTS = 5
D_MIN, R_WORK, R_OBS = 0.5, 3.0, 0.5
U_MAX = 1.0
GOALS = tuple(
    (
        2.0 * math.cos(2 * math.pi * i / N_ROBOTS + math.pi),
        2.0 * math.sin(2 * math.pi * i / N_ROBOTS + math.pi),
    )
    for i in range(N_ROBOTS)
)
PAIRS = tuple((i, j) for i in range(N_ROBOTS) for j in range(i + 1, N_ROBOTS))


@dataclass
class Plant:
    """One plant of the bare-pipeline table: its cbfkit filter, hand rows and states."""

    name: str
    m: int
    nb: int
    bound: float
    make_filter: Callable[..., Any]
    #: ``rows(xs, Gflat, h)``: fill the rows at the state ``xs`` (a list of floats); return k.
    rows: Callable[[list[float], np.ndarray, np.ndarray], list[float]]
    nz_index: np.ndarray  # the entries of G.ravel() that rows() writes (the rest stay 0)
    sample: Callable[[np.random.Generator], np.ndarray]
    filters: dict[str, Any] = field(default_factory=dict)

    def filter(self, solver: str, **kw: Any) -> Any:
        key = solver + "".join(f" {k}={v}" for k, v in sorted(kw.items()))
        if key not in self.filters:
            self.filters[key] = self.make_filter(solver, **kw)
        return self.filters[key]


# --- robot 2x5 -------------------------------------------------------------------------------


def _robot_filter(solver: str, **kw: Any) -> Any:
    import sympy as sp

    import cbfkit

    px, py, vx, vy = sp.symbols("px py vx vy", real=True)
    ux, uy = sp.symbols("ux uy", real=True)
    system = cbfkit.ControlAffineSystem(
        [px, py, vx, vy], [ux, uy], f=[vx, vy, 0, 0], g=[[0, 0], [0, 0], [1, 0], [0, 1]]
    )
    barriers = [
        cbfkit.Barrier(
            (px - cx) ** 2 + (py - cy) ** 2 >= OBSTACLE_R**2, alpha=[A1, A2], name=f"obstacle{j}"
        )
        for j, (cx, cy) in enumerate(OBSTACLES)
    ]
    barriers.append(cbfkit.Barrier(vx**2 + vy**2 <= V_MAX**2, alpha=A_SPEED, name="speed"))
    nominal = [GOAL[0] - px - KD * vx, GOAL[1] - py - KD * vy]
    return cbfkit.SafetyFilter(
        system, barriers, nominal=nominal, solver=solver, input_bounds=(-A_MAX, A_MAX), **kw
    )


def _robot_rows(xs: list[float], Gflat: np.ndarray, h: np.ndarray) -> list[float]:
    px, py, vx, vy = xs
    v2 = vx * vx + vy * vy
    g: list[float] = []
    c: list[float] = []
    for cx, cy in OBSTACLES:
        dx, dy = px - cx, py - cy
        hd = 2.0 * (dx * vx + dy * vy)
        g += [-2.0 * dx, -2.0 * dy]
        c.append(2.0 * v2 + (A1 + A2) * hd + A1 * A2 * (dx * dx + dy * dy - OBSTACLE_R**2))
    g += [2.0 * vx, 2.0 * vy]
    c.append(A_SPEED * (V_MAX**2 - v2))
    Gflat[:] = g
    h[:] = c
    return [GOAL[0] - px - KD * vx, GOAL[1] - py - KD * vy]


def _robot_sample(rng: np.random.Generator) -> np.ndarray:
    while True:
        p = np.array([-0.5, -2.0]) + rng.random(2) * np.array([4.5, 4.0])
        v = -V_MAX + 2 * V_MAX * rng.random(2)
        if v @ v <= V_MAX**2 and all(
            (p[0] - cx) ** 2 + (p[1] - cy) ** 2 >= OBSTACLE_R**2 for cx, cy in OBSTACLES
        ):
            return np.concatenate([p, v])


# --- swarm 10x20 -----------------------------------------------------------------------------


def _swarm_filter(solver: str, **kw: Any) -> Any:
    import sympy as sp

    import cbfkit

    p = sp.symbols(f"p0:{2 * N_ROBOTS}", real=True)
    u = sp.symbols(f"u0:{2 * N_ROBOTS}", real=True)
    system = cbfkit.ControlAffineSystem(p, u, f=[0] * (2 * N_ROBOTS), g=sp.eye(2 * N_ROBOTS))

    def sq(i: int, j: int | None = None) -> Any:
        if j is None:
            return p[2 * i] ** 2 + p[2 * i + 1] ** 2
        return (p[2 * i] - p[2 * j]) ** 2 + (p[2 * i + 1] - p[2 * j + 1]) ** 2

    barriers = [cbfkit.Barrier(sq(i, j) >= D_MIN**2, name=f"sep{i}{j}") for i, j in PAIRS]
    barriers += [cbfkit.Barrier(sq(i) <= R_WORK**2, name=f"work{i}") for i in range(N_ROBOTS)]
    barriers += [cbfkit.Barrier(sq(i) >= R_OBS**2, name=f"obs{i}") for i in range(N_ROBOTS)]
    nominal = [GOALS[i // 2][i % 2] - p[i] for i in range(2 * N_ROBOTS)]
    return cbfkit.SafetyFilter(
        system, barriers, nominal=nominal, solver=solver, input_bounds=(-U_MAX, U_MAX), **kw
    )


def _swarm_index() -> np.ndarray:
    m = 2 * N_ROBOTS
    idx = []
    for r, (i, j) in enumerate(PAIRS):
        idx += [r * m + 2 * i, r * m + 2 * i + 1, r * m + 2 * j, r * m + 2 * j + 1]
    for k in range(2 * N_ROBOTS):  # work rows, then obstacle rows: two entries each
        r = len(PAIRS) + k
        i = k % N_ROBOTS
        idx += [r * m + 2 * i, r * m + 2 * i + 1]
    return np.array(idx, dtype=np.intp)


def _swarm_rows(xs: list[float], Gnz: np.ndarray, h: np.ndarray) -> list[float]:
    g: list[float] = []
    c: list[float] = []
    for i, j in PAIRS:
        dx, dy = xs[2 * i] - xs[2 * j], xs[2 * i + 1] - xs[2 * j + 1]
        g += [-2.0 * dx, -2.0 * dy, 2.0 * dx, 2.0 * dy]
        c.append(dx * dx + dy * dy - D_MIN**2)
    for i in range(N_ROBOTS):
        x, y = xs[2 * i], xs[2 * i + 1]
        g += [2.0 * x, 2.0 * y]
        c.append(R_WORK**2 - x * x - y * y)
    for i in range(N_ROBOTS):
        x, y = xs[2 * i], xs[2 * i + 1]
        g += [-2.0 * x, -2.0 * y]
        c.append(x * x + y * y - R_OBS**2)
    Gnz[:] = g
    h[:] = c
    return [GOALS[i // 2][i % 2] - xs[i] for i in range(2 * N_ROBOTS)]


def _swarm_sample(rng: np.random.Generator) -> np.ndarray:
    while True:
        r = np.sqrt(R_OBS**2 + (2.5**2 - R_OBS**2) * rng.random(N_ROBOTS))
        th = 2 * np.pi * rng.random(N_ROBOTS)
        P = np.column_stack([r * np.cos(th), r * np.sin(th)])
        if all(np.sum((P[i] - P[j]) ** 2) >= D_MIN**2 for i, j in PAIRS):
            return P.ravel()


def plants() -> list[Plant]:
    return [
        Plant(
            "robot 2x5",
            2,
            5,
            A_MAX,
            _robot_filter,
            _robot_rows,
            np.arange(10, dtype=np.intp),
            _robot_sample,
        ),
        Plant(
            "swarm 10x20",
            2 * N_ROBOTS,
            len(PAIRS) + 2 * N_ROBOTS,
            U_MAX,
            _swarm_filter,
            _swarm_rows,
            _swarm_index(),
            _swarm_sample,
        ),
    ]


# --- the bare solvers ------------------------------------------------------------------------


class _Rows:
    """Preallocated ``G`` (nb x m, zeros where no row writes) and ``h`` for one plant."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.G = np.zeros((plant.nb, plant.m))
        self.h = np.zeros(plant.nb)
        flat = self.G.reshape(-1)
        if plant.nz_index.size == flat.size and np.all(plant.nz_index == np.arange(flat.size)):
            self._nz: np.ndarray | None = None
            self._target = flat  # a view: rows() writes G in place
        else:
            self._nz = plant.nz_index
            self._target = np.zeros(plant.nz_index.size)

    def __call__(self, x: np.ndarray, h: np.ndarray | None = None) -> list[float]:
        """Fill G and ``h`` (default: own) at ``x``; return the nominal k."""
        k = self.plant.rows(x.tolist(), self._target, self.h if h is None else h)
        if self._nz is not None:
            self.G.flat[self._nz] = self._target
        return k


def _daqp(plant: Plant, x0: np.ndarray, options: Mapping[str, Any]) -> Step:
    import daqp

    m, nb, b = plant.m, plant.nb, plant.bound
    rows = _Rows(plant)
    bu = np.concatenate([np.full(m, b), np.zeros(nb)])
    bl = np.concatenate([np.full(m, -b), np.full(nb, -1e30)])
    hv = bu[m:]  # the rows' right-hand sides, written in place
    f = np.zeros(m)
    model = daqp.Model()
    model.settings = dict(options)
    f[:] = [-2.0 * v for v in rows(x0, hv)]
    model.setup(2.0 * np.eye(m), f, rows.G, bu, bl, np.zeros(m + nb, dtype=np.intc))

    def step(x: np.ndarray) -> np.ndarray:
        f[:] = [-2.0 * v for v in rows(x, hv)]
        model.update(f=f, A=rows.G, bupper=bu, blower=bl)
        u, _fval, flag, _info = model.solve()
        if flag < 0:
            raise RuntimeError(f"daqp exit flag {flag}")
        return u

    return step


def _goldfarb_idnani(plant: Plant, x0: np.ndarray, options: Mapping[str, Any]) -> Step:
    """cbfkit's compiled dual active-set solver called directly on the hand rows."""
    from cbfkit.qp.backends.goldfarb_idnani import gi_solve, workspace

    m, nb, b = plant.m, plant.nb, plant.bound
    rows = _Rows(plant)
    J0 = np.eye(m) / np.sqrt(2.0)  # H = 2 I = L L^T, J0 = L^-T
    lb, ub = np.full(m, -b), np.full(m, b)
    h = np.zeros(nb)
    f = np.zeros(m)
    fs, iw = workspace(m, nb)
    y = np.empty(nb)
    limit = int(options.get("max_iter", 0)) or 5 * (nb + 2 * m) + 10

    def step(x: np.ndarray) -> np.ndarray:
        f[:] = [-2.0 * v for v in rows(x, h)]
        u = np.empty(m)
        if gi_solve(J0, f, rows.G, h, lb, ub, limit, u, y, fs, iw) < 0:
            raise RuntimeError("goldfarb_idnani: no solution")
        return u

    return step


def _piqp(plant: Plant, x0: np.ndarray, options: Mapping[str, Any]) -> Step:
    import piqp

    m, b = plant.m, plant.bound
    rows = _Rows(plant)
    c = np.zeros(m)
    s = piqp.DenseSolver()
    for key, v in options.items():
        setattr(s.settings, key, v)
    c[:] = [-2.0 * v for v in rows(x0)]
    lb, ub = np.full(m, -b), np.full(m, b)
    s.setup(np.asfortranarray(2.0 * np.eye(m)), c, None, None, rows.G, None, rows.h, lb, ub)

    def step(x: np.ndarray) -> np.ndarray:
        c[:] = [-2.0 * v for v in rows(x)]
        s.update(c=c, G=rows.G, h_u=rows.h)
        s.solve()
        return np.array(s.result.x)

    return step


def _proxqp(plant: Plant, x0: np.ndarray, options: Mapping[str, Any]) -> Step:
    from proxsuite import proxqp

    m, nb, b = plant.m, plant.nb, plant.bound
    rows = _Rows(plant)
    g = np.zeros(m)
    qp = proxqp.dense.QP(m, 0, nb, True)
    for key, v in options.items():
        if key == "initial_guess" and isinstance(v, str):
            v = proxqp.InitialGuess.__members__[v]
        setattr(qp.settings, key, v)
    g[:] = [-2.0 * v for v in rows(x0)]
    lo = np.full(nb, -1e30)
    qp.init(2.0 * np.eye(m), g, None, None, rows.G, lo, rows.h, np.full(m, -b), np.full(m, b))

    def step(x: np.ndarray) -> np.ndarray:
        g[:] = [-2.0 * v for v in rows(x)]
        qp.update(g=g, C=rows.G, u=rows.h)
        qp.solve()
        return np.array(qp.results.x)

    return step


def _osqp(plant: Plant, x0: np.ndarray, options: Mapping[str, Any]) -> Step:
    """OSQP's public update/solve on ``[G; I] u`` in ``[-inf, h] x [-b, b]``, dense CSC."""
    import osqp
    from scipy import sparse

    m, nb, b = plant.m, plant.nb, plant.bound
    rows = _Rows(plant)
    Ax = np.zeros((m, nb + 1))  # column j of [G; I]: G[:, j], then the 1 of row nb + j
    Ax[:, nb] = 1.0
    ind = np.concatenate([np.r_[np.arange(nb), nb + j] for j in range(m)])
    ptr = np.arange(m + 1) * (nb + 1)
    up = np.concatenate([np.zeros(nb), np.full(m, b)])
    lo = np.concatenate([np.full(nb, -1e30), np.full(m, -b)])
    q = np.zeros(m)
    q[:] = [-2.0 * v for v in rows(x0, up[:nb])]
    Ax[:, :nb] = rows.G.T
    P = sparse.csc_matrix(2.0 * np.eye(m))
    A = sparse.csc_matrix((Ax.ravel(), ind, ptr), shape=(nb + m, m))
    prob = osqp.OSQP(algebra="builtin")
    prob.setup(P, q, A, lo, up, **dict(options))
    hv, Axf = up[:nb], Ax.reshape(-1)

    def step(x: np.ndarray) -> np.ndarray:
        q[:] = [-2.0 * v for v in rows(x, hv)]
        Ax[:, :nb] = rows.G.T
        prob.update(q=q, u=up, Ax=Axf)
        return prob.solve(raise_error=False).x

    return step


def _clarabel(plant: Plant, x0: np.ndarray, options: Mapping[str, Any]) -> Step:
    """Clarabel on ``[G; I; -I] u <= [h; b; b]`` (one nonnegative cone), updated in place."""
    import clarabel
    from scipy import sparse

    m, nb, b = plant.m, plant.nb, plant.bound
    rows = _Rows(plant)
    Ax = np.zeros((m, nb + 2))  # column j: G[:, j], then +1 (row nb + j), -1 (row nb + m + j)
    Ax[:, nb], Ax[:, nb + 1] = 1.0, -1.0
    ind = np.concatenate([np.r_[np.arange(nb), nb + j, nb + m + j] for j in range(m)])
    ptr = np.arange(m + 1) * (nb + 2)
    rhs = np.concatenate([np.zeros(nb), np.full(2 * m, b)])
    q = np.zeros(m)
    q[:] = [-2.0 * v for v in rows(x0, rhs[:nb])]
    Ax[:, :nb] = rows.G.T
    P = sparse.csc_matrix(2.0 * np.eye(m))
    A = sparse.csc_matrix((Ax.ravel(), ind, ptr), shape=(nb + 2 * m, m))
    settings = clarabel.DefaultSettings()
    for key, v in options.items():
        setattr(settings, key, v)
    solver = clarabel.DefaultSolver(P, q, A, rhs, [clarabel.NonnegativeConeT(nb + 2 * m)], settings)
    hv, Axf = rhs[:nb], Ax.reshape(-1)

    def step(x: np.ndarray) -> np.ndarray:
        q[:] = [-2.0 * v for v in rows(x, hv)]
        Ax[:, :nb] = rows.G.T
        solver.update(q=q, A=Axf, b=rhs)
        return np.array(solver.solve().x)

    return step


def _quadprog(plant: Plant, x0: np.ndarray, options: Mapping[str, Any]) -> Step:
    """``quadprog.solve_qp`` (no persistent object: Goldfarb-Idnani from scratch per call)."""
    import quadprog

    m, nb, b = plant.m, plant.nb, plant.bound
    rows = _Rows(plant)
    H = 2.0 * np.eye(m)
    C = np.zeros((m, nb + 2 * m))  # columns: -G rows, then u >= -b, -u >= -b
    C[:, nb : nb + m] = np.eye(m)
    C[:, nb + m :] = -np.eye(m)
    rhs = np.concatenate([np.zeros(nb), np.full(2 * m, -b)])
    a = np.zeros(m)
    hv = rhs[:nb]

    def step(x: np.ndarray) -> np.ndarray:
        a[:] = [2.0 * v for v in rows(x, hv)]
        np.negative(hv, out=hv)
        C[:, :nb] = rows.G.T
        np.negative(C[:, :nb], out=C[:, :nb])
        return quadprog.solve_qp(H, a, C, rhs, 0)[0]

    return step


BARE: dict[str, Callable[[Plant, np.ndarray, Mapping[str, Any]], Step]] = {
    "goldfarb_idnani": _goldfarb_idnani,
    "daqp": _daqp,
    "piqp": _piqp,
    "proxqp": _proxqp,
    "osqp": _osqp,
    "clarabel": _clarabel,
    "quadprog": _quadprog,
}
