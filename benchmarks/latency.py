"""Suite ``latency``: one filter step per solver, and each backend against its bare solver.

Two tables.

**filters** -- ``flt.solve(x)`` and ``flt(x)`` per call, for every solver that applies (the
exact forms ``interval`` / ``closed_form`` and every installed QP backend), on the Bolt filter
(a trajectory window, active on about half of its steps) and on random rows filters of sizes
(inputs, rows) (1, 2), (2, 4), (4, 8), (10, 20) with bounds +-3 and (4, 1) without bounds
(where ``closed_form`` applies), active on half of the states. All solvers of a case are timed
interleaved on the same states. Anchor: ``floor``, the compiled rows alone
(``rows(x.tolist(), p)``, what every step costs before any solver runs), measured in the same
rounds; ``x_best`` is the ratio to the fastest solver of the case. Accuracy: every answer
against the exact QP solution (``_common``: enumeration, or ``reference_solve`` with a KKT
certificate for (10, 20)); ``success`` counts answers with an OK status within 1e-6.

**backends** -- on the canonical QPs of the active steps of each case (collected from the
filter, ``flt._solver._q, _G, _h, _lb, _ub``), per backend: ``Backend.solve`` (persistent native
path), the bare native solver's update + solve with the same settings (:mod:`._native`), and
the generic path ``cbfkit.qp.backends.make(name, ..., generic=True)`` (``qpsolvers.solve_problem``
per call), all interleaved. ``native/bare`` has the target <= 1.5 (benchmarks/README.md);
``generic/native`` what the persistent path saves.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import _internals as internals
from ._cases import bolt_filter, bolt_window, rows_case
from ._common import (
    Config,
    Report,
    Samples,
    Table,
    certify,
    enumerate_qp,
    interleaved,
    log,
    n_subsets,
    reference_u,
    rel_err,
)
from ._native import BARE, OWN_DEFAULTS, bare_osqp_pybind, quiet_c_stdout

SIZES = ((1, 2), (2, 4), (4, 8), (10, 20))
#: Installed qpsolvers backends too slow to time on every state: probed on a few Bolt steps.
#: qpax (JAX, installed with the CBFpy anchor) re-traces on every qpsolvers call.
PROBE_ONLY = ("qpax",)
PROBE_CALLS = 5
ONE_BARRIER = (4, 1)
TOL = 1e-6


class Case:
    """One problem: a name, states, how to build its filter per solver, exact answers."""

    def __init__(self, name: str, states, make, refs, active, method, m, nb, bounded):
        self.name, self.states, self.make = name, states, make
        self.refs, self.active, self.method = refs, active, method
        self.m, self.nb, self.bounded = m, nb, bounded


def _bolt_case(cfg: Config) -> Case:
    X, frac = bolt_window(cfg)
    ref_flt = bolt_filter(cfg, "interval")
    P = ref_flt.P
    refs, active = [], []
    for x in X:
        G_qp, h_qp = ref_flt.constraints(x)
        k = ref_flt.solve(x).u_nominal
        u, method = reference_u(P, k, -G_qp, h_qp, ref_flt.u_min, ref_flt.u_max)
        refs.append(u)
        active.append(bool(np.any(u != k)))
    log(f"  Bolt: {len(X)} consecutive states, filter active on {100 * frac:.0f} %")
    return Case(
        "Bolt",
        list(X),
        lambda s: bolt_filter(cfg, s),
        refs,
        np.array(active),
        method,
        1,
        2,
        False,
    )


def _rows(cfg: Config, m: int, nb: int, bounded: bool, n: int) -> Case:
    rc = rows_case(cfg, m, nb, bounded, n)
    flt = rc.filter(_first_solver(m, nb, bounded))
    G_qp, _ = flt.constraints(rc.states[0])
    A = rc.states[0][m : m + m * nb].reshape(nb, m)
    assert np.allclose(G_qp, -A), "rows system: flt.constraints(x) must be (-A, c)"
    return Case(
        rc.name, rc.states, rc.filter, rc.refs, rc.active, rc.method or "exact", m, nb, bounded
    )


def _exact_solvers(m: int, nb: int, bounded: bool) -> list[str]:
    out = []
    if m == 1:
        out.append("interval")
    if nb == 1 and not bounded:
        out.append("closed_form")
    return out


def _first_solver(m: int, nb: int, bounded: bool) -> str:
    ex = _exact_solvers(m, nb, bounded)
    return ex[0] if ex else "daqp"


def _qp_solvers() -> list[str]:
    return [s for s in internals.qp_backends() if s not in PROBE_ONLY]


def _probed() -> list[str]:
    return [s for s in internals.qp_backends() if s in PROBE_ONLY]


def _auto_pick(case: Case) -> str:
    """What ``solver="auto"`` picks for this case (the resolved name, ``flt.solver``)."""
    return str(case.make("auto").solver)


def _accuracy(flt: Any, case: Case) -> tuple[float, float, dict[str, int]]:
    """(max error, success rate, status counts) of ``flt.solve`` over the case's states."""
    errs: list[float] = []
    ok = 0
    counts: dict[str, int] = {}
    for x, ref in zip(case.states, case.refs, strict=True):
        try:
            res = flt.solve(x)
            st = str(res.status)
            e = rel_err(res.u, ref)
            good = res.status.ok and e <= TOL
        except Exception as exc:  # a failed step counts against success, never stops the run
            st, e, good = type(exc).__name__, float("inf"), False
        counts[st] = counts.get(st, 0) + 1
        errs.append(e)
        ok += good
    return float(max(errs)), ok / len(case.states), counts


def _canonical_pool(flt: Any, case: Case, limit: int) -> list[Any]:
    """The canonical QPs the backend saw at the case's active states (copies)."""
    from cbfkit import Status

    qps = []
    for x in case.states:
        if flt.solve(x).status != Status.NOMINAL:
            qp = internals.canonical_qp(flt)
            if qp is None:
                return []
            qps.append(qp)
        if len(qps) >= limit:
            break
    return qps


def _canonical_ref(H: np.ndarray, qp: tuple[np.ndarray, ...]) -> np.ndarray | None:
    q, G, h, lb, ub = qp
    nz = H.shape[0]
    P = 0.5 * H
    k = np.linalg.solve(H, -q)
    eye = np.eye(nz)
    fu, fl = np.isfinite(ub), np.isfinite(lb)
    GG = np.vstack([G, eye[fu], -eye[fl]])
    hh = np.concatenate([h, ub[fu], -lb[fl]])
    if n_subsets(GG.shape[0], nz) <= 20000:
        return enumerate_qp(P, k, GG, hh)
    z = internals.reference_qp(H, q, G, h, lb, ub)
    return None if z is None else certify(P, k, GG, hh, z)


def _filters_table(cfg: Config, case: Case, rounds: int) -> list[dict[str, Any]]:
    solvers = _exact_solvers(case.m, case.nb, case.bounded) + _qp_solvers()
    auto = _auto_pick(case)
    flts = {}
    for s in solvers:
        flts[s] = case.make(s)
    floor = internals.rows_floor(flts[solvers[0]])
    acc = {s: _accuracy(f, case) for s, f in flts.items()}
    pool = [(x,) for x in case.states]
    cases = {"floor": (floor, pool)} if floor else {}
    for s, f in flts.items():
        cases[f"solve {s}"] = (f.solve, pool)
        cases[f"call {s}"] = (f.__call__, pool)
    log(f"  {case.name}: timing {len(solvers)} solvers x {len(pool)} states x {rounds} rounds")
    t = interleaved(cases, rounds)
    fl = t.get("floor")
    fl_med = fl.median_us if fl else float("nan")
    best = min(t[f"solve {s}"].median_us for s in solvers)
    rows = []
    for s in solvers:
        ts: Samples = t[f"solve {s}"]
        tc: Samples = t[f"call {s}"]
        err, succ, counts = acc[s]
        rows.append(
            {
                "case": case.name,
                "solver": s + (" (auto)" if s == auto else ""),
                "path": internals.kind(s),
                "states": len(pool),
                "active_fraction": float(case.active.mean()),
                **ts.stats("solve_"),
                "solve_mean_us": float(ts.ns.mean()) / 1e3,
                **tc.stats("call_"),
                "active_median_us": ts.subset(case.active).median_us,
                "inactive_median_us": ts.subset(~case.active).median_us,
                "floor_median_us": fl_med,
                "x_floor": ts.median_us / fl_med,
                "x_best": ts.median_us / best,
                "success": succ,
                "max_err": err,
                "reference": case.method,
                "statuses": " ".join(f"{k}:{v}" for k, v in sorted(counts.items())),
                "spread": ts.spread,
            }
        )
    if case.name == "Bolt" and not cfg.quick:
        rows += [_probe(case, s) for s in _probed()]
    return rows


def _probe(case: Case, solver: str) -> dict[str, Any]:
    """A few sequential calls of a very slow solver (not interleaved)."""
    import time

    flt = case.make(solver)
    ns, errs = [], []
    for i in np.flatnonzero(case.active)[: PROBE_CALLS + 1]:
        x, ref = case.states[i], case.refs[i]
        t0 = time.perf_counter_ns()
        res = flt.solve(x)
        ns.append(time.perf_counter_ns() - t0)
        errs.append(rel_err(res.u, ref))
    t = np.array(ns[1:], dtype=float) / 1e3  # the first call traces
    return {
        "case": case.name,
        "solver": f"{solver} (probe: {PROBE_CALLS} active calls)",
        "path": internals.kind(solver),
        "states": PROBE_CALLS,
        "solve_median_us": float(np.median(t)),
        "solve_p95_us": float(np.percentile(t, 95)),
        "solve_max_us": float(t.max()),
        "max_err": float(max(errs)),
        "reference": case.method,
    }


def _backends_table(
    cfg: Config, case: Case, rounds: int
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    src = case.make("daqp" if "daqp" in _qp_solvers() else _qp_solvers()[0])
    H = internals.canonical_H(src)
    if H is None:
        return [], []
    qps = _canonical_pool(src, case, cfg.size(60, 500))
    if not qps:
        return [], []
    nc = qps[0][1].shape[0]
    native = internals.native_backends()
    refs = [_canonical_ref(H, qp) for qp in qps]
    keep = [i for i, r in enumerate(refs) if r is not None]
    qps, refs = [qps[i] for i in keep], [refs[i] for i in keep]
    cases: dict[str, Any] = {}
    objs: dict[str, Any] = {}
    for name in _qp_solvers():
        if not internals.takes(name, H):
            continue
        if name in native:
            b = internals.make_backend(name, H, nc)
            objs[f"native {name}"] = b
            cases[f"native {name}"] = (b.solve, qps)
            options = internals.backend_options(b)
        else:
            options = {}
        if internals.has_generic(name):
            g = internals.make_backend(name, H, nc, generic=True)
            objs[f"generic {name}"] = g
            cases[f"generic {name}"] = (g.solve, qps)
        if name in BARE:
            step, pool = BARE[name](H, qps, options)
            cases[f"bare {name}"] = (step, pool)
        if name == "osqp":
            step, pool = bare_osqp_pybind(H, qps, options)
            cases["bare osqp pybind"] = (step, pool)
    errs: dict[str, float] = {}
    paths: dict[str, dict[str, int]] = {}
    with quiet_c_stdout():
        for key, (fn, pool) in cases.items():
            e, pc = 0.0, dict[str, int]()
            for args, ref in zip(pool, refs, strict=True):
                out = fn(*args)
                path = internals.solution_path(out)
                if path is not None:
                    pc[path] = pc.get(path, 0) + 1
                e = max(e, rel_err(internals.solution_z(out), ref))
            errs[key], paths[key] = e, pc
        log(f"  {case.name}: timing backends on {len(qps)} canonical QPs x {rounds} rounds")
        t = interleaved(cases, rounds)
    rows = []
    for name in _qp_solvers():
        if not internals.takes(name, H):
            continue
        nat, gen, bare = (t.get(f"{w} {name}") for w in ("native", "generic", "bare"))
        row: dict[str, Any] = {"case": case.name, "solver": name, "qps": len(qps)}
        if nat is not None:
            row.update(nat.stats("native_"))
        if bare is not None:
            row.update(bare.stats("bare_"))
        if gen is not None:
            row.update(gen.stats("generic_"))
        row["native/bare"] = nat.median_us / bare.median_us if nat and bare else float("nan")
        row["generic/native"] = gen.median_us / nat.median_us if nat and gen else float("nan")
        row["generic/bare"] = gen.median_us / bare.median_us if gen and bare else float("nan")
        row["target_1.5x"] = (row["native/bare"] <= 1.5) if nat and bare else ""
        if name == "osqp":
            pyb = t["bare osqp pybind"]
            row["bare_pybind_median_us"] = pyb.median_us
            row["native/bare_pybind"] = nat.median_us / pyb.median_us if nat else float("nan")
        row["native_err"] = errs.get(f"native {name}", float("nan"))
        row["generic_err"] = errs.get(f"generic {name}", float("nan"))
        row["bare_err"] = errs.get(f"bare {name}", float("nan"))
        row["native_paths"] = " ".join(
            f"{k}:{v}" for k, v in sorted(paths.get(f"native {name}", {}).items())
        )
        row["generic_paths"] = " ".join(
            f"{k}:{v}" for k, v in sorted(paths.get(f"generic {name}", {}).items())
        )
        row["native_spread"] = nat.spread if nat else float("nan")
        rows.append(row)
    return rows, _settings_rows(cfg, case, H, nc, qps, refs, rounds)


def _settings_rows(cfg, case, H, nc, qps, refs, rounds) -> list[dict[str, Any]]:
    """Each native solver bare, at cbfkit's defaults and at the solver's own defaults."""
    cases, errs, fails = {}, {}, {}
    for name in _qp_solvers():
        if name not in internals.native_backends() or name not in BARE:
            continue
        if not internals.takes(name, H):
            continue
        ours = internals.backend_options(internals.make_backend(name, H, nc))
        for label, opts in (("cbfkit", ours), ("own", OWN_DEFAULTS[name])):
            key = f"{label} {name}"
            try:
                step, pool = BARE[name](H, qps, opts)
            except Exception as exc:  # an own-default setup that cannot run at all
                log(f"  settings {key}: {type(exc).__name__}: {exc}")
                continue
            e, bad = 0.0, 0
            for args, ref in zip(pool, refs, strict=True):
                try:
                    z = np.asarray(step(*args), dtype=float)
                    err = rel_err(z, ref) if np.all(np.isfinite(z)) else float("inf")
                except Exception:
                    err = float("inf")
                bad += not err <= TOL
                e = max(e, err)
            cases[key], errs[key], fails[key] = (step, pool), e, bad
    with quiet_c_stdout():
        t = interleaved(cases, rounds)
    rows = []
    for name in _qp_solvers():
        a, b = t.get(f"cbfkit {name}"), t.get(f"own {name}")
        if a is None or b is None:
            continue
        rows.append(
            {
                "case": case.name,
                "solver": name,
                "qps": len(qps),
                **a.stats("cbfkit_"),
                "cbfkit_err": errs[f"cbfkit {name}"],
                "cbfkit_over_1e-6": fails[f"cbfkit {name}"],
                **b.stats("own_"),
                "own_err": errs[f"own {name}"],
                "own_over_1e-6": fails[f"own {name}"],
                "cbfkit/own": a.median_us / b.median_us,
            }
        )
    return rows


def run(cfg: Config) -> Report:
    rounds = cfg.size(3, 8)
    n = cfg.size(200, 1000)
    log("latency: building cases")
    cases = [_bolt_case(cfg)]
    for m, nb in SIZES:
        cases.append(_rows(cfg, m, nb, True, n))
    cases.append(_rows(cfg, *ONE_BARRIER, False, n))
    frows, brows, srows = [], [], []
    for case in cases:
        frows += _filters_table(cfg, case, rounds)
        b, st = _backends_table(cfg, case, rounds)
        brows += b
        srows += st
    filters = Table(
        "filters",
        "Filter step latency per solver [us per call]",
        frows,
        about=(
            "`solve` = `flt.solve(x)` (a FilterResult), `call` = `flt(x)` (just u). "
            "`active`/`inactive`: median of solve over the states where the exact answer "
            "differs from / equals the nominal. `x_floor`: solve median over the compiled-rows "
            "floor (same run); `x_best`: over the fastest solver of the case. `success`: OK "
            f"status and error <= {TOL:g}; `max_err`: max |u - u*| / max(1, |u*|). "
            "`(auto)` marks what `solver='auto'` picks."
        ),
        md=(
            "case",
            "solver",
            "path",
            "solve_median_us",
            "solve_p95_us",
            "solve_max_us",
            "call_median_us",
            "active_median_us",
            "inactive_median_us",
            "x_floor",
            "x_best",
            "success",
            "max_err",
        ),
        notes=[
            f"{rounds} interleaved rounds over each case's states; p95/max over all calls.",
            "floor median per case: "
            + ", ".join(
                f"{c}: {r['floor_median_us']:.2f} us"
                for c, r in {r["case"]: r for r in frows if "floor_median_us" in r}.items()
            ),
        ],
    )
    backends = Table(
        "backends",
        "Backend.solve vs the bare native solver, and the generic qpsolvers path [us per QP]",
        brows,
        about=(
            "The same canonical QPs (the active steps of each case) for every backend. "
            "`native` = `Backend.solve` (persistent native object, verification included), "
            "`bare` = the solver's own update + solve with the same settings, `generic` = "
            "`make(name, ..., generic=True)` (qpsolvers.solve_problem per call, its own "
            "defaults table). Target: native/bare <= 1.5. Errors are on the "
            "canonical z (O(1) by construction) against the exact canonical optimum. "
            "quadprog has no native path here: its bare anchor is `quadprog.solve_qp`."
        ),
        md=(
            "case",
            "solver",
            "native_median_us",
            "native_p95_us",
            "native_max_us",
            "bare_median_us",
            "native/bare",
            "target_1.5x",
            "generic_median_us",
            "generic/native",
            "native_err",
            "generic_err",
        ),
        notes=[
            "osqp: the bare anchor is OSQP's public update/solve; cbfkit's backend calls the "
            "extension object under it (`bare_pybind_median_us` in the CSV is that anchor).",
        ],
    )
    settings = Table(
        "settings",
        "Default settings: each native solver at cbfkit's defaults and at its own [us per QP]",
        srows,
        about=(
            "The bare native solver (no cbfkit layer) on the same canonical QPs, with the "
            "settings cbfkit's backend uses (`Backend.options`: tight tolerances, see each "
            "backend module) and with the solver's own defaults (only verbosity off; Clarabel "
            "also with presolve off, which its in-place updates need). `*_over_1e-6`: QPs "
            "answered worse than 1e-6 (or not at all). `cbfkit/own`: the price of the "
            "accuracy in time."
        ),
        md=(
            "case",
            "solver",
            "cbfkit_median_us",
            "cbfkit_p95_us",
            "cbfkit_err",
            "cbfkit_over_1e-6",
            "own_median_us",
            "own_p95_us",
            "own_err",
            "own_over_1e-6",
            "cbfkit/own",
        ),
    )
    return Report("latency", "Suite latency: filter step per solver", [filters, backends, settings])
