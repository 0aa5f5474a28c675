"""Suite ``anchors``: cbfkit beside CBFpy, and beside the bare pipeline, in the same run.

Four tables.

**bolt** (needs CBFpy) -- CBFpy 0.1 (JAX; ``pip install -e ".[bench]"``) given the same problem
as ``bolt.safety_filter``: the linear design model (eqs. 19-20 with ``g = -e4 / m2``), the
barriers ``F_m >= F_min`` and ``F_m <= F_max`` as relative-degree-2 barriers (CBFpy's ``h_2``)
with the gains of Table 2 (CBFpy's ``alpha_2`` is the first order of the chain, 10 /s; its
``alpha`` the second, 20 /s), the quasi-static wave estimate folded into ``f`` exactly as
cbfkit folds it into the rows (``f + e w_hat``: the estimate enters ``L_f psi_1`` through
``L_e psi_1 w_hat`` and nowhere else, since ``L_e h = 0``), and the nominal law eq. 21
computed per call and passed as ``u_des``. Both CBFpy backends at CBFpy's own defaults
(l1-relaxed QP, penalty 1e3, ``solver_tol`` 1e-3): ``qpax`` (CBFpy's default) and ``elastiqp``;
cbfkit's ``flt(x)`` with ``interval`` and every native QP backend, on the Bolt states of the
latency suite. ``agree``: against cbfkit's exact ``interval`` answer.

**cbfpy_examples** (needs CBFpy) -- CBFpy's three shipped multi-input examples
(:mod:`._examples`: ``point_robot``, ``point_robot_obstacle``, ``drone``) on the same 400 seeded
states: ``CBF.safety_filter(z, u_nominal[, z_obs])`` with the example's own settings (ElastiQP,
tolerance 1e-6, its l1 penalty) against cbfkit's ``flt.solve(x, u_nominal)`` with the default
solver (``auto``), every installed QP backend, and ``auto`` with ``slack=`` CBFpy's penalty (the
same l1-relaxed QP as CBFpy's). cbfkit's filters are hard-constrained with
``on_infeasible="status"``. Accuracy on the feasible states against the exact QP optimum
(active-set enumeration); ``agree_CBFpy``: the largest relative difference from CBFpy's answer
on the feasible states (all states for the relaxed filter).

**bare_pipeline** -- ``flt.solve(x)`` against the bare pipeline of :mod:`._pipeline` (rows
written by hand on floats, one persistent native solver updated per step), same solver, same
active states: a 2-input robot with four obstacles and a speed limit (5 rows) and a 10-input
swarm (20 rows), both with input bounds. Also the Bolt filter's ``flt(x)`` (``interval``, the
fused one-input path) against its compiled rows alone.

**infeasible** -- on the drone and obstacle examples (``on_infeasible="status"``), pools of
feasible and infeasible states drawn from the same distribution and timed interleaved: the
median infeasible step over the median feasible step, per solver.

JAX runs in float64 (``jax_enable_x64``) with XLA's CPU runtime single-threaded
(``--xla_cpu_multi_thread_eigen=false``, set before JAX is imported when XLA_FLAGS is unset), as
CBFpy recommends; CBFpy's calls are warmed up (traced and compiled) before timing and include
the transfer of ``u`` back to numpy (``np.asarray``). CBFKit (the JAX toolbox of the same name)
is not measured: its distribution name is cbfkit's, so the two cannot be installed together.
Without cbfpy/jax the two CBFpy tables are skipped with the install command in the report.
"""

from __future__ import annotations

import contextlib
import io
import os
import warnings
from typing import Any

import numpy as np

from . import _examples as examples
from . import _internals as internals
from . import _pipeline as pipeline
from ._cases import bolt_filter, bolt_params, bolt_window
from ._common import Config, Report, Samples, Table, interleaved, log, reference_u, rel_err
from ._native import quiet_c_stdout

#: Installed backends too slow to time on every state (qpax re-traces on every qpsolvers call).
SKIP = ("qpax",)
TARGET_CBFPY = 2.0  # CBFpy's median over cbfkit's default solver's, at least
TARGET_BARE = 1.5  # flt.solve over the bare pipeline, at most
TARGET_INFEASIBLE = 5.0  # median infeasible step over median feasible step, at most


def _import_cbfpy() -> tuple[Any, Any, Any] | str:
    """``(jax, jnp, cbfpy)``, or the reason they cannot be imported."""
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    os.environ.setdefault("JAX_ENABLE_X64", "1")
    try:
        import jax

        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # CBFpy's note about OPENBLAS_NUM_THREADS
            import cbfpy
    except ImportError as exc:
        return (
            f"cbfpy/jax are not installed ({exc}). Install the anchors with "
            f'`pip install -e ".[bench]"` (CBFpy with ElastiQP; pulls jax) and re-run '
            f"`python -m benchmarks --only anchors`."
        )
    return jax, jnp, cbfpy


def bolt_config(jnp: Any, cbfpy: Any, p: Any, backend: str) -> Any:
    """The Bolt filter as a CBFpy configuration (see the module docstring)."""

    class BoltConfig(cbfpy.CBFConfig):
        def __init__(self) -> None:
            super().__init__(n=4, m=1, backend=backend)

        def f(self, z):
            x1, x2, x3, x4 = z
            F_m = p.k2 * (x1 - x2)
            w_hat = p.d1 * x3 + p.k1 * x1 + F_m  # quasi-static estimate, folded into f
            return jnp.array(
                [x3, x4, (w_hat - p.d1 * x3 - p.k1 * x1 - F_m) / p.m1, (F_m - p.d2 * x4) / p.m2]
            )

        def g(self, z):
            return jnp.array([[0.0], [0.0], [0.0], [-1.0 / p.m2]])

        def h_2(self, z):
            F_m = p.k2 * (z[0] - z[1])
            return jnp.array([F_m - p.F_min, p.F_max - F_m])

        def alpha_2(self, h):  # first order of the HOCBF chain (gamma1)
            return p.gamma1 * h

        def alpha(self, h):  # second order (gamma2)
            return p.gamma2 * h

    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")  # CBFpy prints tuning notes on stdout
        return cbfpy.CBF.from_config(BoltConfig())


def _qp_solvers() -> list[str]:
    return [s for s in internals.qp_backends() if s not in SKIP]


def _ratio(a: float, b: float) -> float:
    return a / b if b and b == b else float("nan")


# --- bolt ------------------------------------------------------------------------------------


def _bolt_table(cfg: Config, jnp: Any, cbfpy: Any) -> Table:
    from cbfkit import Status

    p = bolt_params()
    X, frac = bolt_window(cfg)
    X = X[: cfg.size(300, 2000)]
    ref_flt = bolt_filter(cfg, "interval")
    ref = [ref_flt(x) for x in X]
    active = np.array([ref_flt.solve(x).status != Status.NOMINAL for x in X])
    lo, hi, b = p.F_min, p.F_max, p.b

    def nominal(x: np.ndarray) -> np.ndarray:
        return np.array([min(max(lo + b * float(x[3]), lo), hi)])

    competitors: dict[str, Any] = {}
    for backend in ("qpax", "elastiqp"):
        try:
            cbf = bolt_config(jnp, cbfpy, p, backend)
        except Exception as exc:  # e.g. elastiqp missing: measure the other
            log(f"  CBFpy {backend}: unavailable ({exc})")
            continue

        def step(x: np.ndarray, cbf: Any = cbf) -> np.ndarray:
            return np.asarray(cbf.safety_filter(x, nominal(x)))

        step(X[0])  # trace and compile once
        competitors[f"CBFpy {backend}"] = step
    native = internals.native_backends()
    for s in ["interval", *(n for n in _qp_solvers() if n in native)]:
        competitors[f"cbfkit {s}"] = bolt_filter(cfg, s).__call__
    agree = {}
    for name, fn in competitors.items():
        agree[name] = max(rel_err(fn(x), r) for x, r in zip(X, ref, strict=True))
    pool = [(x,) for x in X]
    rounds = cfg.size(3, 8)
    log(f"  bolt: {len(competitors)} competitors x {len(pool)} states x {rounds} rounds")
    t = interleaved({k: (fn, pool) for k, fn in competitors.items()}, rounds)
    qpax, elastic = t.get("CBFpy qpax"), t.get("CBFpy elastiqp")
    rows = []
    for name in competitors:
        smp = t[name]
        rows.append(
            {
                "implementation": name,
                **smp.stats(),
                "mean_us": float(smp.ns.mean()) / 1e3,
                "active_median_us": smp.subset(active).median_us,
                "inactive_median_us": smp.subset(~active).median_us,
                "x_CBFpy_qpax": _ratio(smp.median_us, qpax.median_us) if qpax else float("nan"),
                "x_CBFpy_elastiqp": (
                    _ratio(smp.median_us, elastic.median_us) if elastic else float("nan")
                ),
                "agree": agree[name],
                "spread": smp.spread,
            }
        )
    return Table(
        "bolt",
        "CBFpy and cbfkit on the same Bolt states [us per call]",
        rows,
        about=(
            f"{len(pool)} consecutive Bolt states (filter active on {100 * frac:.0f} % of the "
            f"window), {rounds} interleaved rounds. cbfkit: `flt(x)`; CBFpy: "
            "`np.asarray(cbf.safety_filter(x, k(x)))` at CBFpy's defaults. `x_*`: median over "
            "that anchor's median. `agree`: max relative difference from cbfkit's exact "
            "`interval` answer."
        ),
        md=(
            "implementation",
            "median_us",
            "p95_us",
            "max_us",
            "active_median_us",
            "inactive_median_us",
            "x_CBFpy_qpax",
            "x_CBFpy_elastiqp",
            "agree",
        ),
    )


# --- CBFpy's examples ------------------------------------------------------------------------


def _exact(flt: Any, st: examples.ExampleState) -> np.ndarray | None:
    """The exact optimum of the hard QP at ``st`` (None if infeasible)."""
    G_qp, h_qp = flt.constraints(st.x)
    u, _ = reference_u(flt.P, st.u_nominal, -G_qp, h_qp, flt.u_min, flt.u_max)
    return u


def _cbfpy_step(cbf: Any) -> Any:
    def step(z: np.ndarray, u: np.ndarray, *obs: np.ndarray) -> np.ndarray:
        return np.asarray(cbf.safety_filter(z, u, *obs))

    return step


def _example_rows(cfg: Config, name: str, rounds: int) -> tuple[list[dict[str, Any]], str]:
    from cbfkit import Status

    S = examples.states(name, 400, cfg.seed)
    cbf, _config, demo = examples.cbfpy_example(name)
    nominal_gap = max(rel_err(examples.cbfpy_nominal(demo, st), st.u_nominal) for st in S[:50])
    cp = _cbfpy_step(cbf)
    cp_pool = [(st.z, st.u_nominal) + (() if st.z_obs is None else (st.z_obs,)) for st in S]
    flts = {f"cbfkit {s}": examples.cbfkit_filter(name, s) for s in ["auto", *_qp_solvers()]}
    penalty = examples.PENALTY[name]
    relaxed = f"cbfkit auto slack={penalty:g}"
    flts[relaxed] = examples.cbfkit_filter(name, "auto", slack=penalty)
    auto = flts["cbfkit auto"]
    res = [auto.solve(st.x, st.u_nominal) for st in S]
    feasible = np.array([r.status != Status.INFEASIBLE for r in res])
    active = np.array([r.status == Status.FILTERED for r in res])
    exact = [_exact(auto, st) if f else None for st, f in zip(S, feasible, strict=True)]
    u_cbfpy = [cp(*a) for a in cp_pool]
    pool = [(st.x, st.u_nominal) for st in S]
    cases: dict[str, Any] = {"CBFpy elastiqp": (cp, cp_pool)}
    cases.update({k: (f.solve, pool) for k, f in flts.items()})
    log(f"  {name}: {len(cases)} competitors x {len(S)} states x {rounds} rounds")
    with quiet_c_stdout():
        answers = {k: [f.solve(*a).u for a in pool] for k, f in flts.items()}
        t = interleaved(cases, rounds)
    answers["CBFpy elastiqp"] = u_cbfpy
    ref_t: Samples = t["CBFpy elastiqp"]
    rows = []
    for key in cases:
        smp = t[key]
        u = answers[key]
        feas_idx = np.flatnonzero(feasible)
        err = max((rel_err(u[i], exact[i]) for i in feas_idx if exact[i] is not None), default=0.0)
        on = range(len(S)) if key == relaxed else feas_idx
        agree = max(rel_err(u[i], u_cbfpy[i]) for i in on)
        solver = flts[key].solver if key in flts else "elastiqp"
        row = {
            "example": name,
            "implementation": key,
            "solver": solver,
            "states": len(S),
            "feasible": int(feasible.sum()),
            "active": int(active.sum()),
            **smp.stats(),
            "feasible_median_us": smp.subset(feasible).median_us,
            "infeasible_median_us": (
                smp.subset(~feasible).median_us if (~feasible).any() else float("nan")
            ),
            "x_CBFpy": _ratio(ref_t.median_us, smp.median_us),
            "x_CBFpy_feasible": _ratio(
                ref_t.subset(feasible).median_us, smp.subset(feasible).median_us
            ),
            "target_2x": (ref_t.median_us / smp.median_us >= TARGET_CBFPY)
            if key == "cbfkit auto"
            else "",
            "max_err": err,
            "agree_CBFpy": agree if key != "CBFpy elastiqp" else 0.0,
            "spread": smp.spread,
        }
        rows.append(row)
    return rows, f"{name}: CBFpy's nominal_controller vs ours {nominal_gap:.1e}"


def _examples_table(cfg: Config) -> Table:
    rounds = cfg.size(2, 8)
    rows, notes = [], []
    for name in examples.EXAMPLES:
        r, note = _example_rows(cfg, name, rounds)
        rows += r
        notes.append(note)
    return Table(
        "cbfpy_examples",
        "CBFpy's shipped multi-input examples: CBFpy (ElastiQP) and cbfkit [us per call]",
        rows,
        about=(
            f"400 seeded states per example, {rounds} interleaved rounds. CBFpy: "
            "`np.asarray(cbf.safety_filter(z, u_nominal[, z_obs]))` with the example's settings "
            "(ElastiQP, tol 1e-6, its l1 penalty); cbfkit: `flt.solve(x, u_nominal)`, "
            "hard-constrained, `on_infeasible='status'` (and once with `slack=` CBFpy's "
            "penalty). `x_CBFpy`: CBFpy's median over this one's (over all states; "
            "`_feasible`: over the feasible ones); target for `cbfkit auto`: >= "
            f"{TARGET_CBFPY:g}. `max_err`: against the exact optimum on the feasible states. "
            "`agree_CBFpy`: max |u - u_CBFpy| / max(1, |u_CBFpy|) on the feasible states "
            "(all states for the relaxed filter)."
        ),
        md=(
            "example",
            "implementation",
            "solver",
            "feasible",
            "active",
            "median_us",
            "p95_us",
            "max_us",
            "feasible_median_us",
            "infeasible_median_us",
            "x_CBFpy",
            "target_2x",
            "max_err",
            "agree_CBFpy",
        ),
        notes=notes,
    )


# --- the bare pipeline -----------------------------------------------------------------------


def _active_states(plant: pipeline.Plant, flt: Any, n: int, seed: int) -> list[np.ndarray]:
    from cbfkit import Status

    rng = np.random.default_rng([seed, plant.m, plant.nb])
    out: list[np.ndarray] = []
    while len(out) < n:
        x = plant.sample(rng)
        if flt.solve(x).status == Status.FILTERED:
            out.append(x)
    return out


def _pipeline_rows(cfg: Config, plant: pipeline.Plant, rounds: int) -> list[dict[str, Any]]:
    solvers = ["auto", *cfg.size([], _qp_solvers())]  # --quick: the default solver only
    flts = {s: plant.filter(s) for s in solvers}
    auto = flts["auto"]
    X = _active_states(plant, auto, cfg.size(100, 400), cfg.seed)
    rows_check = pipeline._Rows(plant)
    for x in X:  # the hand rows are cbfkit's rows
        k = rows_check(x)
        G_qp, h_qp = auto.constraints(x)
        assert np.allclose(G_qp, rows_check.G, rtol=1e-12, atol=1e-12), plant.name
        assert np.allclose(h_qp, rows_check.h, rtol=1e-12, atol=1e-12), plant.name
        assert np.allclose(auto.solve(x).u_nominal, k, rtol=1e-12, atol=1e-12), plant.name
    exact = []
    method = ""
    for x in X:
        G_qp, h_qp = auto.constraints(x)
        u, method = reference_u(
            auto.P, auto.solve(x).u_nominal, -G_qp, h_qp, auto.u_min, auto.u_max
        )
        exact.append(u)
    pool = [(x,) for x in X]
    cases: dict[str, Any] = {f"solve {s}": (f.solve, pool) for s, f in flts.items()}
    H = 2.0 * np.eye(plant.m)
    # the resolved solvers' bare pipelines, and DAQP's (the issue's anchor: one persistent
    # daqp.Model) whatever auto resolves to
    for s in dict.fromkeys([*(f.solver for f in flts.values()), "daqp"]):
        if s not in pipeline.BARE or s not in internals.qp_backends():
            continue
        native = s in internals.native_backends()
        opts = internals.backend_options(internals.make_backend(s, H, plant.nb)) if native else {}
        with quiet_c_stdout():
            cases[f"bare {s}"] = (pipeline.BARE[s](plant, X[0], opts), pool)
    errs: dict[str, float] = {}
    with quiet_c_stdout():
        for key, (fn, pl) in cases.items():
            outs = [fn(*a) for a in pl]
            us = [o.u if hasattr(o, "u") else o for o in outs]
            errs[key] = max(
                (rel_err(u, e) for u, e in zip(us, exact, strict=True) if e is not None),
                default=float("nan"),
            )
        log(f"  {plant.name}: {len(cases)} competitors x {len(X)} active states x {rounds} rounds")
        t = interleaved(cases, rounds)
    out = []
    for s in solvers:
        name = flts[s].solver
        sv = t[f"solve {s}"]
        bare = t.get(f"bare {name}")
        daqp = t.get("bare daqp")
        out.append(
            {
                "plant": plant.name,
                "solver": "auto" if s == "auto" else s,
                "resolved": name,
                "states": len(X),
                **sv.stats("solve_"),
                **(bare.stats("bare_") if bare else {}),
                "solve/bare": _ratio(sv.median_us, bare.median_us) if bare else float("nan"),
                "target_1.5x": (sv.median_us / bare.median_us <= TARGET_BARE)
                if bare and s == "auto"
                else "",
                "solve/bare_daqp": _ratio(sv.median_us, daqp.median_us) if daqp else float("nan"),
                "solve_err": errs[f"solve {s}"],
                "bare_err": errs.get(f"bare {name}", float("nan")),
                "reference": method,
                "spread": sv.spread,
            }
        )
    return out


def _bolt_floor_row(cfg: Config, rounds: int) -> dict[str, Any]:
    X, _ = bolt_window(cfg)
    flt = bolt_filter(cfg, "interval")
    floor = internals.rows_floor(flt)
    pool = [(x,) for x in X]
    cases: dict[str, Any] = {"call": (flt.__call__, pool)}
    if floor is not None:
        cases["floor"] = (floor, pool)
    t = interleaved(cases, rounds)
    fl = t.get("floor")
    return {
        "plant": "Bolt 1x2 (flt(x))",
        "solver": "interval",
        "resolved": "interval",
        "states": len(X),
        **t["call"].stats("solve_"),
        **(fl.stats("bare_") if fl else {}),
        "solve/bare": _ratio(t["call"].median_us, fl.median_us) if fl else float("nan"),
        "reference": "bare = the compiled rows alone",
        "spread": t["call"].spread,
    }


def _pipeline_table(cfg: Config) -> Table:
    rounds = cfg.size(2, 8)
    rows = []
    for plant in pipeline.plants():
        rows += _pipeline_rows(cfg, plant, rounds)
    rows.append(_bolt_floor_row(cfg, rounds))
    return Table(
        "bare_pipeline",
        "flt.solve against the bare pipeline (hand rows + persistent native solver) [us]",
        rows,
        about=(
            "Active states only (the exact answer differs from the nominal), "
            f"{rounds} interleaved rounds. `bare`: the rows written by hand on floats into "
            "preallocated arrays, the same solver's native object updated and solved, with "
            "cbfkit's settings for it (quadprog: `solve_qp` per call); for `auto`, the bare "
            f"pipeline of the solver it resolves to (for `goldfarb_idnani`, cbfkit's compiled "
            "solver called directly on the hand rows). `solve/bare_daqp`: against the bare DAQP "
            f"pipeline (one persistent daqp.Model). Target for `auto`: solve/bare <= "
            f"{TARGET_BARE:g}. Errors against the exact optimum. The last row is the one-input "
            "exact path: `flt(x)` against the compiled rows alone."
        ),
        md=(
            "plant",
            "solver",
            "resolved",
            "solve_median_us",
            "solve_p95_us",
            "solve_max_us",
            "bare_median_us",
            "bare_p95_us",
            "solve/bare",
            "target_1.5x",
            "solve/bare_daqp",
            "solve_err",
            "bare_err",
        ),
        notes=[
            "robot 2x5: planar double integrator, 4 disc obstacles (relative degree 2) and a "
            "speed limit, |u| <= 3; swarm 10x20: 5 planar single integrators, 10 separations, "
            "5 workspace and 5 obstacle rows, |u| <= 1 (see benchmarks/_pipeline.py). The hand "
            "rows are checked equal to `flt.constraints(x)` on every state.",
        ],
    )


# --- infeasible steps ------------------------------------------------------------------------


def _split_pool(
    name: str, flt: Any, n: int, seed: int
) -> tuple[list[examples.ExampleState], list[examples.ExampleState]]:
    """``n`` feasible and ``n`` infeasible states of the example (fewer if they are rare)."""
    from cbfkit import Status

    feas: list[examples.ExampleState] = []
    infeas: list[examples.ExampleState] = []
    for batch in range(100):
        for st in examples.states(name, 500, seed + 1000 + batch):
            bad = flt.solve(st.x, st.u_nominal).status == Status.INFEASIBLE
            (infeas if bad else feas).append(st)
        if len(infeas) >= n and len(feas) >= n:
            break
    k = min(n, len(feas), len(infeas))
    return feas[:k], infeas[:k]


def _infeasible_table(cfg: Config) -> Table:
    from cbfkit import Status

    rounds = cfg.size(2, 8)
    rows = []
    for name in ("drone", "point_robot_obstacle"):
        auto = examples.cbfkit_filter(name, "auto")
        feas, infeas = _split_pool(name, auto, cfg.size(30, 100), cfg.seed)
        if not infeas:
            continue
        solvers = ["auto", *cfg.size([], _qp_solvers())]  # --quick: the default solver only
        flts = {s: examples.cbfkit_filter(name, s) for s in solvers}
        pools = {
            "feasible": [(st.x, st.u_nominal) for st in feas],
            "infeasible": [(st.x, st.u_nominal) for st in infeas],
        }
        wrong = {}
        with quiet_c_stdout():
            for s, f in flts.items():
                wrong[s] = sum(
                    (f.solve(*a).status == Status.INFEASIBLE) != (kind == "infeasible")
                    for kind, pool in pools.items()
                    for a in pool
                )
        cases = {
            f"{s} {kind}": (f.solve, pool) for s, f in flts.items() for kind, pool in pools.items()
        }
        log(
            f"  infeasible {name}: {len(flts)} solvers x {len(feas)} + {len(infeas)} states "
            f"x {rounds} rounds"
        )
        with quiet_c_stdout():
            t = interleaved(cases, rounds)
        for s, f in flts.items():
            fe, inf = t[f"{s} feasible"], t[f"{s} infeasible"]
            ratio = _ratio(inf.median_us, fe.median_us)
            rows.append(
                {
                    "filter": name,
                    "solver": s,
                    "resolved": f.solver,
                    "feasible": len(feas),
                    "infeasible": len(infeas),
                    **fe.stats("feasible_"),
                    **inf.stats("infeasible_"),
                    "infeasible/feasible": ratio,
                    "target_5x": ratio <= TARGET_INFEASIBLE,
                    "misclassified": wrong[s],
                    "spread": max(fe.spread, inf.spread),
                }
            )
    return Table(
        "infeasible",
        "Infeasible steps against feasible steps on the same filter [us per call]",
        rows,
        about=(
            "`flt.solve(x, u_nominal)` with `on_infeasible='status'` on a pool of feasible and "
            "a pool of infeasible states of CBFpy's drone and obstacle examples (drawn as in "
            "the examples table, other seeds; classified by the `auto` filter), each pool a "
            f"competitor of its own, interleaved, {rounds} rounds. Target: "
            f"infeasible/feasible (medians) <= {TARGET_INFEASIBLE:g}. `misclassified`: states "
            "this solver classifies differently from the `auto` filter."
        ),
        md=(
            "filter",
            "solver",
            "resolved",
            "feasible",
            "infeasible",
            "feasible_median_us",
            "infeasible_median_us",
            "infeasible_p95_us",
            "infeasible/feasible",
            "target_5x",
            "misclassified",
        ),
    )


def run(cfg: Config) -> Report:
    import time

    title = "Suite anchors: cbfkit beside CBFpy and beside the bare pipeline"
    tables: list[Table] = []
    skipped = ""
    imp = _import_cbfpy()
    steps: list[tuple[str, Any]] = []
    if isinstance(imp, str):
        log(f"anchors: CBFpy tables skipped: {imp}")
        skipped = "the CBFpy tables (bolt, cbfpy_examples): " + imp
    else:
        _jax, jnp, cbfpy = imp
        steps += [
            ("CBFpy on the Bolt filter", lambda: _bolt_table(cfg, jnp, cbfpy)),
            ("CBFpy's examples", lambda: _examples_table(cfg)),
        ]
    steps += [
        ("bare pipeline", lambda: _pipeline_table(cfg)),
        ("infeasible steps", lambda: _infeasible_table(cfg)),
    ]
    for what, make in steps:
        t0 = time.perf_counter()
        log(f"anchors: {what}")
        tables.append(make())
        log(f"anchors: {what}: {time.perf_counter() - t0:.1f} s")
    if not isinstance(imp, str):
        versions = ", ".join(
            f"{d} {_version(d)}" for d in ("cbfpy", "jax", "jaxlib", "qpax", "elastiqp")
        )
        tables[0].notes.append(
            f"anchor versions: {versions}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
        )
    return Report("anchors", title, tables, skipped=skipped)


def _version(dist: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"
