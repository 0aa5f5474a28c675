"""Suite ``closed_loop``: simulated seconds per wall second, and batched filtering.

**bolt** -- the Bolt scenario as ``cbfkit run bolt`` runs it: ``cbfkit.simulate(bolt.plant(),
flt, bolt.equilibrium(), T, 1e-3, disturbance=sea.force)`` on the JONSWAP sea (Hs 1.5 m,
Tp 10 s, seed 0), RK4 at 1 kHz, the filter called at every step. T = 600 s in the full run
(the target: 600 s at 1 kHz in <= 5 s wall with ``interval``), 30 s under
``--quick`` (then ``wall_600s`` is the projection 600 / throughput, marked as such). Filter
construction and the sea are outside the timing. Anchor: the same run with the nominal law
eq. 21 as a plain Python controller (no filter), interleaved with the ``interval`` runs;
``x_nominal`` is the wall time over the anchor's. ``step`` columns are the per-step controller
times the simulation records (``traj.solve_time``). ``max_du``: the largest difference of the
applied input from the ``interval`` run, relative to max |F_g| (the solvers must agree in
closed loop too).

**observed** -- the Bolt loop as ``cbfkit run bolt --estimator E`` runs its CBF controller
(:func:`cbfkit.models.bolt.closed_loop`, the filter, estimator and margin built inside the
timing, as a user sees it): ``quasi-static`` (the paper's loop: true state, quasi-static wave
estimate), ``true`` (oracle: true state and wave force), ``kalman`` (sensors, Kalman filter,
robust margins) and ``kalman`` with ``--k2-error 0.3 --adapt-k2``, on the same sea, 600 s (30 s
under ``--quick``), the four interleaved round by round. ``x_paper`` is the median over rounds
of each round's wall time over the ``quasi-static`` run's in the same round (target: <= 2 for
the observed loops). Alone: ``python -m benchmarks.closed_loop [--quick] [--duration T]
[--rounds R]`` prints this table.

**batch** -- ``flt.solve_batch(X)`` for N = 1e2 .. 1e6 states: ``interval`` on the Bolt filter
(states drawn from the closed-loop run after the ramp) and ``closed_form`` on a planar double
integrator (2 inputs) with one circular-obstacle barrier of relative degree 2 (positions
around the obstacle, random velocities). Per state [ns] = wall / N, median/p95/max over
repeats. Anchor: the per-call path ``flt(x)`` on the same states (interleaved, 2000 calls);
``x_call`` = batch per state over per call. Target: <= 50 ns per state at 1e5
with ``interval``. ``max_err``: batch against per-call answers.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ._cases import RAMP_S, bolt_filter, bolt_sea, bolt_trajectory
from ._common import Config, Report, Table, interleaved, log, repeat_wall

TARGET_WALL_S = 5.0
TARGET_X_PAPER = 2.0
#: (label, --estimator, --k2-error, --adapt-k2) of the observed-loop rows
OBSERVED = (
    ("quasi-static (paper)", "quasi-static", 0.0, False),
    ("true (oracle)", "true", 0.0, False),
    ("kalman", "kalman", 0.0, False),
    ("kalman, k2 +30 %, --adapt-k2", "kalman", 0.3, True),
)
TARGET_BATCH_NS = 50.0
SIZES = (100, 1_000, 10_000, 100_000, 1_000_000)


def _solvers() -> list[str]:
    from ._internals import qp_backends
    from .latency import PROBE_ONLY

    return ["interval", *(s for s in qp_backends() if s not in PROBE_ONLY)]


def _bolt_rows(cfg: Config) -> list[dict[str, Any]]:
    import cbfkit
    from cbfkit.models import bolt

    duration = cfg.size(30.0, 600.0)
    dt = 1e-3
    p = bolt.Params()
    sea = bolt_sea(duration, dt)
    plant = bolt.plant(p)
    x0 = bolt.equilibrium(p)
    nominal = bolt.nominal_controller(p)
    trajs: dict[str, Any] = {}

    def runner(name: str, ctrl: Any):
        def go() -> None:
            trajs[name] = cbfkit.simulate(plant, ctrl, x0, duration, dt, disturbance=sea.force)

        return go

    log(f"closed_loop: Bolt {duration:g} s at 1 kHz")
    anchor = repeat_wall(
        {
            "interval": runner("interval", bolt_filter(cfg, "interval")),
            "nominal": runner("nominal", nominal),
        },
        rounds=3,
        warmup=0,
    )
    walls = dict(anchor)
    for s in _solvers()[1:]:
        log(f"  {s}")
        walls.update(repeat_wall({s: runner(s, bolt_filter(cfg, s))}, rounds=1, warmup=0))
    ref_u = trajs["interval"].u[:, 0]
    scale = float(np.abs(ref_u).max())
    k0 = round(min(RAMP_S, 0.5 * duration) / dt)
    rows = []
    for name in ["nominal", *_solvers()]:
        w = walls[name].ns / 1e9
        tr = trajs[name]
        st = tr.solve_time * 1e6
        wall = float(np.median(w))
        thr = duration / wall
        active = float(np.mean(np.abs(tr.u[k0:, 0] - tr.u_nominal[k0:, 0]) > 0))
        rows.append(
            {
                "controller": name if name == "nominal" else f"filter {name}",
                "sim_s": duration,
                "steps": round(duration / dt),
                "runs": w.size,
                "wall_median_s": wall,
                "wall_p95_s": float(np.percentile(w, 95)),
                "wall_max_s": float(w.max()),
                "sim_s_per_wall_s": thr,
                "wall_600s": 600.0 / thr,
                "wall_600s_kind": "measured" if duration == 600.0 else "projected",
                "x_nominal": wall / float(np.median(walls["nominal"].ns / 1e9)),
                "step_median_us": float(np.median(st)),
                "step_p95_us": float(np.percentile(st, 95)),
                "step_max_us": float(st.max()),
                "active_fraction": active if name != "nominal" else float("nan"),
                "max_du": float(np.abs(tr.u[:, 0] - ref_u).max()) / scale
                if name != "nominal"
                else float("nan"),
                "target_met": (600.0 / thr <= TARGET_WALL_S) if name == "interval" else "",
            }
        )
    return rows


def _observed_rows(
    cfg: Config, duration: float | None = None, rounds: int | None = None
) -> list[dict[str, Any]]:
    from dataclasses import replace

    from cbfkit.models import bolt

    duration = cfg.size(30.0, 600.0) if duration is None else duration
    rounds = 3 if rounds is None else rounds
    dt = 1e-3
    p = bolt.Params()
    sea = bolt_sea(duration, dt)
    trajs: dict[str, Any] = {}

    def runner(label: str, estimator: str, k2_error: float, adapt: bool):
        pc = replace(p, k2=p.k2 * (1.0 + k2_error))

        def go() -> None:
            trajs[label] = bolt.closed_loop(estimator, p, pc, sea, duration, dt, adapt_k2=adapt)

        return go

    log(f"closed_loop: Bolt observed loops, {duration:g} s at 1 kHz, {rounds} rounds")
    walls = repeat_wall({o[0]: runner(*o) for o in OBSERVED}, rounds=rounds, warmup=0)
    paper = walls[OBSERVED[0][0]].ns
    k0 = round(min(RAMP_S, 0.5 * duration) / dt)
    rows = []
    for label, estimator, k2_error, adapt in OBSERVED:
        w = walls[label].ns / 1e9
        tr = trajs[label][0]
        st = tr.solve_time * 1e6
        ratio = float(np.median(walls[label].ns / paper))
        Fm = bolt.mooring_force(tr.x[k0:-1], p)
        viol = np.maximum(p.F_min - Fm, 0.0) + np.maximum(Fm - p.F_max, 0.0)
        rows.append(
            {
                "loop": label,
                "estimator": estimator,
                "k2_error": k2_error,
                "adapt_k2": adapt,
                "sim_s": duration,
                "runs": w.size,
                "wall_median_s": float(np.median(w)),
                "wall_min_s": float(w.min()),
                "wall_max_s": float(w.max()),
                "x_paper": ratio,
                "x_paper_rounds": " ".join(f"{v:.2f}" for v in walls[label].ns / paper),
                "step_median_us": float(np.median(st)),
                "step_p95_us": float(np.percentile(st, 95)),
                "outside_fraction": float(np.mean(viol > 0.0)),
                "max_violation_kN": float(viol.max()) / 1e3,
                "target_met": ratio <= TARGET_X_PAPER if estimator != "quasi-static" else "",
            }
        )
    return rows


def double_integrator_filter() -> tuple[Any, Any]:
    """A planar double integrator avoiding a disc: ``(filter, state sampler)``."""
    import sympy as sp

    import cbfkit

    px, py, vx, vy = x = sp.symbols("px py vx vy", real=True)
    ax, ay = sp.symbols("ax ay", real=True)
    system = cbfkit.ControlAffineSystem(
        x, [ax, ay], f=[vx, vy, 0, 0], g=[[0, 0], [0, 0], [1, 0], [0, 1]]
    )
    ox, oy, R = 0.0, 0.0, 1.0
    gx, gy = 3.0, 0.2
    barrier = cbfkit.Barrier((px - ox) ** 2 + (py - oy) ** 2 - R**2, alpha=[2.0, 4.0], name="disc")
    nominal = [2.0 * (gx - px) - 1.5 * vx, 2.0 * (gy - py) - 1.5 * vy]
    flt = cbfkit.SafetyFilter(system, [barrier], nominal=nominal, solver="closed_form")

    def sample(rng: np.random.Generator, n: int) -> np.ndarray:
        ang = rng.uniform(0, 2 * np.pi, n)
        rad = R * (1.0 + rng.exponential(0.5, n))
        X = np.empty((n, 4))
        X[:, 0] = ox + rad * np.cos(ang)
        X[:, 1] = oy + rad * np.sin(ang)
        X[:, 2:] = rng.normal(0.0, 1.0, (n, 2))
        return X

    return flt, sample


def _batch_rows(cfg: Config) -> list[dict[str, Any]]:
    rng = np.random.default_rng([cfg.seed, 7])
    tr = bolt_trajectory(cfg)
    k0 = int(RAMP_S / 1e-3)
    pool = tr.x[k0:-1]
    di_flt, di_sample = double_integrator_filter()
    problems = {
        "Bolt, interval": (
            bolt_filter(cfg, "interval"),
            lambda n: pool[rng.integers(0, pool.shape[0], n)],
        ),
        "double integrator, closed_form": (di_flt, lambda n: di_sample(rng, n)),
    }
    rows = []
    for label, (flt, draw) in problems.items():
        Xc = draw(2000)
        calls = interleaved({"call": (flt.__call__, [(x,) for x in Xc])}, cfg.size(3, 10))["call"]
        per_call_ns = calls.median_us * 1e3
        U = flt.solve_batch(Xc)
        Uc = np.array([flt(x) for x in Xc])
        err = float(np.abs(U - Uc).max() / max(1.0, float(np.abs(Uc).max())))
        Knom = np.array([flt.solve(x).u_nominal for x in Xc])
        active = float(np.mean(np.any(U != Knom, axis=1)))
        for n in SIZES:
            X = draw(n)
            reps = cfg.size(3, 10) if n < 1_000_000 else cfg.size(2, 4)

            def batch(X: np.ndarray = X, f: Any = flt) -> Any:
                return f.solve_batch(X)

            w = repeat_wall({"batch": batch}, rounds=reps)["batch"]
            ns = w.ns / n
            row = {
                "problem": label,
                "N": n,
                "repeats": reps,
                "per_state_median_ns": float(np.median(ns)),
                "per_state_p95_ns": float(np.percentile(ns, 95)),
                "per_state_max_ns": float(ns.max()),
                "wall_median_ms": float(np.median(w.ns)) / 1e6,
                "per_call_median_ns": per_call_ns,
                "x_call": float(np.median(ns)) / per_call_ns,
                "active_fraction": active,
                "max_err": err,
            }
            if label.startswith("Bolt") and n == 100_000:
                row["target_ns"] = TARGET_BATCH_NS
                row["target_met"] = float(np.median(ns)) <= TARGET_BATCH_NS
            rows.append(row)
        log(f"  batch {label}: done")
    return rows


def run(cfg: Config) -> Report:
    t0 = time.perf_counter()
    bolt_rows = _bolt_rows(cfg)
    log(f"  closed loop: {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    observed_rows = _observed_rows(cfg)
    log(f"  observed loops: {time.perf_counter() - t0:.1f} s")
    batch_rows = _batch_rows(cfg)
    tables = [
        Table(
            "bolt",
            "Closed loop: the Bolt scenario, simulated seconds per wall second",
            bolt_rows,
            about=(
                f"RK4 at 1 kHz, sea Hs 1.5 m / Tp 10 s / seed 0. Target: 600 s in "
                f"<= {TARGET_WALL_S:g} s wall with `interval`. `wall_600s` is measured in the "
                "full run and projected (600 / throughput) under --quick."
            ),
            md=(
                "controller",
                "sim_s",
                "runs",
                "wall_median_s",
                "wall_p95_s",
                "wall_max_s",
                "sim_s_per_wall_s",
                "wall_600s",
                "wall_600s_kind",
                "x_nominal",
                "step_median_us",
                "step_p95_us",
                "step_max_us",
                "active_fraction",
                "max_du",
            ),
            notes=[
                "runs = 1 for the QP backends (median = p95 = max): each run is one long "
                "sample over 30-600 s of steps; their per-step spread is in the step columns."
            ],
        ),
        Table(
            "observed",
            "The Bolt loop with sensors and estimator against the paper's loop",
            observed_rows,
            about=(
                "bolt.closed_loop as `cbfkit run bolt --estimator E` runs it (construction "
                "included), interleaved round by round; `x_paper` = median over rounds of the "
                "wall time over the quasi-static loop's in the same round. Target: <= "
                f"{TARGET_X_PAPER:g} for the observed loops."
            ),
            md=(
                "loop",
                "sim_s",
                "runs",
                "wall_median_s",
                "wall_min_s",
                "wall_max_s",
                "x_paper",
                "x_paper_rounds",
                "step_median_us",
                "step_p95_us",
                "outside_fraction",
                "max_violation_kN",
            ),
        ),
        Table(
            "batch",
            "solve_batch: time per state against batch size [ns]",
            batch_rows,
            about=(
                f"Target: <= {TARGET_BATCH_NS:g} ns per state at N = 1e5 with "
                "`interval` (Bolt). Anchor: the per-call path `flt(x)` on the same kind of "
                "states (`per_call_median_ns`); `x_call` = per state / per call."
            ),
            md=(
                "problem",
                "N",
                "repeats",
                "per_state_median_ns",
                "per_state_p95_ns",
                "per_state_max_ns",
                "wall_median_ms",
                "per_call_median_ns",
                "x_call",
                "max_err",
            ),
        ),
    ]
    return Report("closed_loop", "Suite closed_loop: throughput", tables)


def main(argv: list[str] | None = None) -> int:
    """``python -m benchmarks.closed_loop``: the observed-loop table alone, printed."""
    import argparse
    import os
    import sys
    from pathlib import Path

    from ._common import loadavg

    ap = argparse.ArgumentParser(prog="python -m benchmarks.closed_loop", description=main.__doc__)
    ap.add_argument("--quick", action="store_true", help="30 s runs instead of 600 s")
    ap.add_argument("--duration", type=float, default=None, help="simulated time [s]")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    args = ap.parse_args(argv)
    cfg = Config(quick=args.quick, out=Path(os.devnull), command=" ".join(sys.argv))
    load = loadavg()
    rows = _observed_rows(cfg, args.duration, args.rounds)
    cols = ("loop", "wall_median_s", "x_paper", "x_paper_rounds", "step_median_us")
    print(f"load average at start: {load}")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        cells = [f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in cols]
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
