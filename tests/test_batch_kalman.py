"""The observed (Kalman) loop batched: simulate_batch's observers against cbfkit.simulate with
an estimator, and the Bolt's batched Kalman cells against bolt.run."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import cbfkit
from cbfkit.estimation import KalmanFilter, RobustMargin
from cbfkit.models import bolt, bolt_batch, waves
from cbfkit.sim.batch import BatchObserver, simulate_batch
from cbfkit.sweep import CellMetrics, flatten

P = bolt.Params()
DT = 1e-3
TIMING = ("solve_time", "wall_time")


@pytest.fixture(scope="module")
def seas():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [
            waves.irregular_sea(waves.SeaState(hs, 10.0), 3.0, DT, seed=s, k1=P.k1)
            for hs, s in ((1.0, 0), (2.0, 1), (2.5, 2))
        ]


def _kalman(batch: int | None = None) -> KalmanFilter:
    """bolt.kalman_estimator's filter (one design sea), optionally with a batch dimension."""
    lin = bolt.linearisation(P)
    return KalmanFilter(
        lin.at(np.zeros(4)),
        DT,
        bolt.SensorNoise().sigmas() ** 2,
        disturbance=bolt.wave_force_model(1.5, 10.0, P),
        process_noise=[0.0, 0.0, 1e-6, 1e-6],
        x0=bolt.equilibrium(P),
        batch=batch,
    )


def test_observer_with_a_batched_kalman_filter_equals_single_observed_runs(seas):
    """simulate_batch's observer with the public KalmanFilter(batch=B) (exact sensors, a robust
    margin): states, inputs and estimates equal cbfkit.simulate with one filter per run."""
    flt = bolt.safety_filter(P, disturbance="known")
    margin = RobustMargin.for_filter(flt, 2.0)
    sensors = bolt.Sensors(P, bolt.SensorNoise().scaled(0.0))
    B = len(seas)
    kf = _kalman(batch=B)

    def batch_margin(Xh, U, Wh, cov):
        return np.broadcast_to(margin(Xh[0], U[0], Wh[0], cov), (B, flt.nb))

    observer = BatchObserver(lambda t, X, W: sensors.exact(X, W), kf, batch_margin)
    batch = simulate_batch(
        bolt.plant(P),
        flt,
        bolt.equilibrium(P),
        3.0,
        DT,
        disturbance=np.stack([s.force for s in seas], axis=1),
        observers={0: observer},
    )
    assert batch.observed.tolist() == [0, 1, 2] and batch.x_hat.shape == (3000, B, 4)
    filtered = 0
    for i, sea in enumerate(seas):
        single = cbfkit.simulate(
            bolt.plant(P),
            flt,
            bolt.equilibrium(P),
            3.0,
            DT,
            disturbance=sea.force,
            measurement=lambda t, x, w: sensors.exact(x, w),
            estimator=_kalman(),
            margin=margin,
        )
        member = batch.member(i)
        # the batched filter multiplies (B, nz) by (nz, nz) at once: equal to rounding
        np.testing.assert_allclose(member.x, single.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(member.u, single.u, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(member.x_hat, single.x_hat, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(member.w_hat, single.w_hat, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(member.y, single.y, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(member.margin, single.margin)
        assert np.all(member.margin > 0)  # the rows were tightened
        filtered += int(np.sum(single.status == cbfkit.Status.FILTERED))
    assert filtered > 100


def test_batched_sensors_draw_each_cells_own_noise_stream():
    """Over more than one noise block, each cell's batched measurement equals its own
    bolt.Sensors (same seed) bit for bit."""
    levels = bolt.SensorNoise().scaled(1.5)
    plants = [P, bolt.Params(m1=1.3 * P.m1)]
    seeds = [4, 9]
    pairs = list(zip(plants, seeds, strict=True))
    batched = bolt_batch._Sensors([bolt.Sensors(p, levels, seed=s) for p, s in pairs])
    singles = [bolt.Sensors(p, levels, seed=s) for p, s in pairs]
    rng = np.random.default_rng(0)
    steps = batched.block_size + 100
    for k in range(steps):
        X = bolt.equilibrium(P) + 0.1 * rng.standard_normal((2, 4))
        W = 1e5 * rng.standard_normal((2, 1))
        Y = batched(k * DT, X, W)
        for i, s in enumerate(singles):
            assert Y[i].tolist() == s(k * DT, X[i], W[i]), (k, i)


def _metrics(cell: CellMetrics | cbfkit.Report) -> dict[str, float]:
    if isinstance(cell, cbfkit.Report):
        cell = CellMetrics(cell.metrics, tuple(cell.trajectories))
    per_ctrl, per_cell = flatten(cell)
    out = {f"{c}.{k}": v for c, leaves in per_ctrl.items() for k, v in leaves.items()}
    out.update(per_cell)
    return {k: v for k, v in out.items() if not any(t in k for t in TIMING)}


def test_batched_kalman_cells_equal_bolt_run():
    """Kalman cells of three seas and seeds, with a wrong k2, more noise and another kappa:
    every metric of each batched cell equals bolt.run with the same options."""
    fixed = {"duration": 3.0, "k2_error": -0.2, "noise": 2.0, "kappa": 3.0}
    cells = [
        {**bolt.scenario.defaults(), **fixed, "hs": hs, "tp": tp, "seed": seed}
        for hs, tp, seed in ((1.0, 8.0, 0), (2.0, 11.0, 1), (2.0, 11.0, 2))
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = bolt_batch.run_batch(cells)
        runs = [bolt.run(**c) for c in cells]
    for cell, run in zip(got, runs, strict=True):
        assert cell is not None and cell.batched
        want, have = _metrics(run), _metrics(cell)
        assert sorted(want) == sorted(have) and len(want) > 40
        for name, value in want.items():
            assert have[name] == pytest.approx(value, rel=1e-6, nan_ok=True), name
    errors = [c.metrics["cbf"]["w_hat_rms_error"] for c in got]  # type: ignore[union-attr]
    assert len(set(errors)) == 3 and min(errors) > 0  # three different estimates


def test_support_of_the_batched_runner():
    """What batches: every estimator with an exact solver, adapt_k2 with the Kalman loop;
    not a QP backend, nor the added-mass scenario's Kalman loop."""
    base = bolt.scenario.defaults()
    assert bolt_batch.run_batch.supports(base)  # the default: kalman
    # adapt_k2 while bolt's adaptation is the code the batch reproduces (next test)
    assert bolt_batch.run_batch.supports({**base, "adapt_k2": True}) == (
        bolt_batch.adaptation_reproduced()
    )
    assert not bolt_batch.run_batch.supports({**base, "solver": "daqp"})
    assert not bolt_batch.run_batch.supports({**base, "estimator": "true", "adapt_k2": True})
    added = bolt_batch.added_mass.run_batch
    assert not added.supports({**base, "m1_error": 0.1})
    assert added.supports({**base, "m1_error": 0.1, "estimator": "quasi-static"})
    # the records go to files when they do not fit: a task is bounded by its force records
    # (8 B a step and cell, counted as 12 with the buffers): 74 cells of 600 s a task
    assert bolt_batch.run_batch.max_cells({**base, "duration": 600.0}) == 74
    assert bolt_batch.run_batch.max_cells({**base, "duration": 60.0}) == 745


def test_adaptation_batches_only_the_algorithm_it_reproduces(monkeypatch):
    """adapt_k2 cells batch while bolt's adaptation code has the fingerprint the batch was
    written for; any other sends them to bolt.run one at a time."""
    cell = {**bolt.scenario.defaults(), "adapt_k2": True}
    here = bolt_batch._adaptation_source()
    assert len(here) == 16 and here == bolt_batch._adaptation_source()  # deterministic
    for fingerprint, batched in ((here, True), ("0" * 16, False)):
        monkeypatch.setattr(bolt_batch, "_ADAPTATION_REPRODUCED", fingerprint)
        bolt_batch.adaptation_reproduced.cache_clear()
        try:
            assert bolt_batch.adaptation_reproduced() is batched
            assert bolt_batch.run_batch.supports(cell) is batched
            assert bolt_batch.run_batch.supports({**cell, "adapt_k2": False})
            if not batched:
                assert bolt_batch.run_batch([{**cell, "duration": 2.0}]) == [None]
        finally:
            bolt_batch.adaptation_reproduced.cache_clear()


def test_observer_errors(seas):
    flt = bolt.safety_filter(P, disturbance="known")
    force = np.stack([s.force for s in seas], axis=1)[:11]
    args = (bolt.plant(P), flt, bolt.equilibrium(P), 0.01, DT)
    sensors = bolt.Sensors(P, bolt.SensorNoise().scaled(0.0))
    good = BatchObserver(lambda t, X, W: sensors.exact(X, W), _kalman(batch=3))
    with pytest.raises(cbfkit.ParameterError, match=r"keyed by controller index.*got 1"):
        simulate_batch(*args, disturbance=force, observers={1: good})
    with pytest.raises(TypeError, match=r"must be a cbfkit\.sim\.batch\.BatchObserver"):
        simulate_batch(*args, disturbance=force, observers={0: object()})
    with pytest.raises(TypeError, match=r"lacks \['predict', 'correct'"):
        simulate_batch(
            *args, disturbance=force, observers={0: BatchObserver(sensors.exact, object())}
        )
    plain = BatchObserver(good.measurement, _kalman(batch=3), lambda *a: np.zeros((3, 2)))
    with pytest.raises(cbfkit.ParameterError, match="controller 0 is not a SafetyFilter"):
        simulate_batch(
            bolt.plant(P),
            lambda t, X: np.zeros((len(X), 1)),
            bolt.equilibrium(P),
            0.01,
            DT,
            disturbance=force,
            observers={0: plain},
        )
    short = BatchObserver(lambda t, X, W: sensors.exact(X, W)[:2], _kalman(batch=3))
    with pytest.raises(cbfkit.SimulationError, match=r"the sensors failed at step 0.*\(3, ny\)"):
        simulate_batch(*args, disturbance=force, observers={0: short})

    class Adapted(KalmanFilter):  # a batched estimator that hands the rows a parameter
        @property
        def filter_params(self) -> dict[str, np.ndarray]:
            return {"stiffness": np.ones(3)}

    lin = bolt.linearisation(P)
    wrong = Adapted(
        lin.at(np.zeros(4)),
        DT,
        bolt.SensorNoise().sigmas() ** 2,
        disturbance=bolt.wave_force_model(1.5, 10.0, P),
        x0=bolt.equilibrium(P),
        batch=3,
    )
    with pytest.raises(cbfkit.SimulationError, match=r"filter_params name 'stiffness'.*'k2'"):
        simulate_batch(
            *args, disturbance=force, observers={0: BatchObserver(good.measurement, wrong)}
        )
