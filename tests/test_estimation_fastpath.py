"""The observed loop on plain floats: the same answers as the general path, bit for bit.

And the adaptive-k2 mechanism: the margin's parameter term, the stiffness estimate's prior and
confidence, the rate-limited model updates, the output-preserving model change.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import cbfkit
from cbfkit.estimation import KalmanFilter, LinearModel, RecursiveLeastSquares, RobustMargin
from cbfkit.filter import fastpath
from cbfkit.models import bolt, waves

P = bolt.Params()
S = bolt.symbols


class ArraysOnly:
    """An estimator, margin or sensor seen through its array interface only (no float path)."""

    def __init__(self, inner):
        self._inner = inner

    def __call__(self, *args):
        return self._inner(*args)

    def predict(self, u):
        self._inner.predict(u)

    def correct(self, y):
        self._inner.correct(y)

    @property
    def x_hat(self):
        return self._inner.x_hat

    @property
    def w_hat(self):
        return self._inner.w_hat

    @property
    def covariance(self):
        return self._inner.covariance


def test_observed_step_equals_solve_bit_for_bit(rng):
    flt = bolt.safety_filter(P, disturbance="known")
    step = fastpath.observed_step(flt)
    assert step is not None and step is fastpath.observed_step(flt)  # built once
    x0 = bolt.equilibrium(P)
    decided = filtered = 0
    for _ in range(3000):
        x = x0 + rng.normal(0.0, [0.3, 0.3, 1.0, 1.0])
        w = [rng.normal(0.0, 3e5)]
        mu = np.abs(rng.normal(0.0, 1e5, 2)).tolist()
        r = step(x.tolist(), w, mu)
        if r is None:  # an empty interval: the general path decides
            continue
        res = flt.solve(x, w=w, margin=mu)
        decided += 1
        filtered += r[3] == 1
        assert r[0] == res.u[0] and r[1] == res.u_nominal[0]
        assert r[2] == tuple(res.psi.tolist()) and r[3] == res.status.value
    assert decided > 2000 and 0 < filtered < decided
    # new parameters are picked up at the next call
    flt.update_params({S.k2: 0.8 * P.k2})
    x = x0 + 0.01
    r = step(x.tolist(), [1e4], [0.0, 0.0])
    res = flt.solve(x, w=[1e4], margin=[0.0, 0.0])
    assert r is not None and (r[0], r[1]) == (res.u[0], res.u_nominal[0])


def test_observed_step_only_where_it_applies():
    assert fastpath.observed_step(bolt.safety_filter(P, solver="interval", slack=1e3)) is None
    est = cbfkit.Estimated(lambda t, x: [0.0])
    assert fastpath.observed_step(bolt.safety_filter(P, disturbance=est)) is None
    assert fastpath.observed_step(bolt.safety_filter(P)) is not None  # quasi-static: w folded


def observed_run(adapt: bool, float_path: bool, T: float = 25.0):
    dt = 1e-3
    pc = bolt.Params(k2=1.3 * P.k2) if adapt else P
    sea = waves.irregular_sea(waves.SeaState(2.0, 9.0), T, dt, seed=3, k1=P.k1)
    kf = bolt.kalman_estimator(pc, dt, bolt.SensorNoise(), 2.0, 9.0)
    flt = bolt.safety_filter(pc, solver="interval", disturbance="known")
    mg = RobustMargin.for_filter(flt, 2.0, uncertain=[S.k2] if adapt else ())
    est = kf
    if adapt:
        st = bolt.StiffnessEstimator(pc.k2, dt)
        est = bolt.AdaptiveStiffness(kf, bolt.linearisation(pc), st, users=[flt, mg])
    sens = bolt.Sensors(P, bolt.SensorNoise(), seed=3)
    kw = {"measurement": sens, "estimator": est, "margin": mg}
    if not float_path:
        kw = {k: ArraysOnly(v) for k, v in kw.items()}
    return cbfkit.simulate(
        bolt.plant(P), flt, bolt.equilibrium(P), T, dt, disturbance=sea.force, **kw
    )


@pytest.mark.parametrize("adapt", [False, True])
def test_the_float_path_gives_the_general_paths_trajectory_bit_for_bit(adapt):
    a, b = observed_run(adapt, True), observed_run(adapt, False)
    for name in ("x", "u", "u_nominal", "psi", "x_hat", "w_hat", "y", "margin"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(a.status, b.status)
    assert np.any(a.status == cbfkit.Status.FILTERED)
    if adapt:  # the k2 uncertainty tightened the rows beyond the state-error margin
        assert a.margin[0, 0] > 3 * a.margin[-1, 0]  # and it shrinks as k2 is learnt


def test_known_w_without_observer_fused_equals_general(monkeypatch):
    dt, T = 1e-3, 20.0
    sea = waves.irregular_sea(waves.SeaState(2.0, 9.0), T, dt, seed=4, k1=P.k1)

    def run():
        flt = bolt.safety_filter(P, disturbance="known")
        return cbfkit.simulate(
            bolt.plant(P), flt, bolt.equilibrium(P), T, dt, disturbance=sea.force
        )

    a = run()
    monkeypatch.setattr(fastpath, "observed_step", lambda flt: None)
    b = run()
    for name in ("x", "u", "u_nominal", "psi"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(a.status, b.status) and np.any(a.status == cbfkit.Status.FILTERED)


def test_kalman_float_methods_equal_the_array_ones(rng):
    a, b = bolt.kalman_estimator(P), bolt.kalman_estimator(P)
    for _ in range(500):
        y = (np.array([0.05, 0.0, 25e3, 0.0]) + rng.normal(0, [0.1, 0.5, 5e3, 1])).tolist()
        a.correct(np.array(y))
        xb, wb = b.correct_floats(y)
        assert np.array_equal(a.x_hat, xb) and np.array_equal(a.w_hat, wb)
        u = [rng.normal(0, 3e4)]
        a.predict(np.array(u))
        b.predict_floats(u)
        assert np.array_equal(a.z, b.z)  # the pending predict runs when the estimate is read
    assert np.array_equal(a.covariance, b.covariance)
    with pytest.raises(cbfkit.DimensionError, match=r"u must have 1 entries; got \[1.0, 2.0\]"):
        b.predict_floats([1.0, 2.0])
    with pytest.raises(cbfkit.DimensionError, match=r"y must have 4 entries; got \[1.0\]"):
        b.correct_floats([1.0])


def test_set_model_keeping_the_outputs():
    lin = bolt.linearisation(P)
    kf = bolt.kalman_estimator(P)
    kf.correct([-0.03, 0.1, 30e3, 0.5])
    kf.predict([20e3])
    z = kf.z
    y_old = z @ kf._Cz.T + kf._cy
    lin.update_params({S.k2: 1.1 * P.k2})
    kf.set_model(lin.at(np.zeros(4)), keep="outputs")
    z_new = kf.z
    # the new model predicts what the old one did: the line force stays, the stretch shrinks
    assert np.allclose(z_new @ kf._Cz.T + kf._cy, y_old, rtol=1e-9, atol=1e-9)
    assert (z_new[0] - z_new[1]) * 1.1 == pytest.approx(z[0] - z[1], rel=1e-9)
    assert z_new[1] == pytest.approx(z[1], abs=1e-9)  # the encoder's reading is kept
    kf.set_model(lin.at(np.zeros(4)))  # keep="estimate": z unchanged
    assert np.array_equal(kf.z, z_new)
    with pytest.raises(cbfkit.ParameterError, match="keep must be 'estimate' or 'outputs'"):
        kf.set_model(lin.at(np.zeros(4)), keep="state")


def test_robust_margin_parameter_term_against_finite_differences(rng):
    flt = bolt.safety_filter(P, solver="interval", disturbance="known")
    mg = RobustMargin.for_filter(flt, 2.0, uncertain=["k2"])
    x = bolt.equilibrium(P) + np.array([0.05, -0.02, 0.3, -0.4])
    w, u = [2e4], [30e3]

    def rows(k2: float) -> np.ndarray:  # r_i = A_i u + c_i at the state, as the filter has it
        flt.update_params({S.k2: k2})
        G, h = flt.constraints(x, w=w)
        return h - G @ u

    d = 1e-3 * P.k2
    grad = (rows(P.k2 + d) - rows(P.k2 - d)) / (2 * d)
    flt.update_params({S.k2: P.k2})
    Sigma = np.diag([1e-8, 1e-8, 1e-6, 1e-6, 1e6])
    base = mg(x, u, w, Sigma)
    sd = 0.1 * P.k2
    mg.set_parameter_std({S.k2: sd})
    want = 2.0 * np.sqrt((base / 2.0) ** 2 + (grad * sd) ** 2)
    assert np.allclose(mg(x, u, w, Sigma), want, rtol=1e-6)
    cov = np.array(Sigma)
    cov.flags.writeable = False
    assert mg.floats(x.tolist(), u, w, cov) == tuple(mg(x, u, w, cov).tolist())
    with pytest.raises(cbfkit.ParameterError, match=r"'m1' is not an uncertain parameter"):
        mg.set_parameter_std({"m1": 1.0})
    with pytest.raises(cbfkit.ParameterError, match="standard deviation of k2 must be finite"):
        mg.set_parameter_std({S.k2: -1.0})
    with pytest.raises(cbfkit.ParameterError, match="'L0' is not a parameter of"):
        RobustMargin.for_filter(flt, 2.0, uncertain=["L0"])


def test_rls_update_scalar_is_update(rng):
    a = RecursiveLeastSquares([3.0], P0=1e4, forgetting=0.99)
    b = RecursiveLeastSquares([3.0], P0=1e4, forgetting=0.99)
    for _ in range(300):
        ph = rng.normal()
        y = 2.0 * ph + 0.1 * rng.normal()
        a.update([ph], y)
        assert b.update_scalar(ph, y) == a.theta[0]
    assert np.array_equal(a.P, b.P) and a.samples == b.samples
    with pytest.raises(cbfkit.DimensionError, match="update_scalar is for one parameter"):
        RecursiveLeastSquares([1.0, 2.0]).update_scalar(1.0, 1.0)


def test_stiffness_estimate_starts_at_its_prior_and_gains_confidence(rng):
    dt, k2 = 1e-3, 437e3
    est = bolt.StiffnessEstimator(500e3, dt, prior_std=0.2)
    assert (est.k2, est.std) == (500e3, pytest.approx(0.2 * 500e3))
    t = np.arange(0.0, 120.0, dt)
    f = rng.uniform(0.07, 0.3, size=12)
    ph = rng.uniform(0, 2 * np.pi, size=12)
    amp = rng.uniform(0.05, 0.3, size=12) / 12**0.5
    x1 = (amp * np.sin(2 * np.pi * f * t[:, None] + ph)).sum(axis=1)
    a1 = -(amp * (2 * np.pi * f) ** 2 * np.sin(2 * np.pi * f * t[:, None] + ph)).sum(axis=1)
    stretch = 0.1 + 0.04 * np.sin(2 * np.pi * 0.11 * t + 1.0)
    Y = np.column_stack([x1 - stretch, np.zeros_like(t), k2 * stretch, a1])
    Y += rng.normal(size=Y.shape) * bolt.SensorNoise().sigmas()
    stds = []
    for k, y in enumerate(Y):
        est.update(y)
        if k == round(19.0 / dt):  # still settling (1 / f_low = 20 s): the prior alone
            assert (est.k2, est.std) == (500e3, pytest.approx(0.2 * 500e3))
        if k % 10_000 == 0:
            stds.append(est.std)
    assert est.k2 == pytest.approx(k2, rel=0.02)
    assert est.std < 0.02 * k2 and stds[-1] < stds[2]
    # the posterior mean lies between the prior and the regression, by their precisions
    i0, i1 = 1 / est.std_prior**2, 1 / est.std**2 - 1 / est.std_prior**2
    assert est.k2 == pytest.approx((i0 * 500e3 + i1 * est.k2_regression) / (i0 + i1), rel=1e-12)


class FixedStiffness:
    """A stiffness estimate that says 1.3 times the design value with a 1 % std."""

    def __init__(self, k2_0: float):
        self.k2_0, self.k2, self.std = k2_0, 1.3 * k2_0, 0.013 * k2_0

    def update(self, y):
        return self.k2


class StdUser:
    def __init__(self):
        self.k2, self.std = [], []

    def update_params(self, params):
        self.k2.append(params[S.k2])

    def set_parameter_std(self, std):
        self.std.append(std[S.k2])


def test_adaptive_k2_moves_the_model_at_most_max_step_per_update_and_the_margin_covers_the_rest():
    dt = 1e-3
    kf = bolt.kalman_estimator(P, dt)
    user = StdUser()
    ad = bolt.AdaptiveStiffness(
        kf, bolt.linearisation(P), FixedStiffness(P.k2), users=[user], update_every=0.01
    )
    assert user.std == [0.013 * P.k2]  # told at once: the margin covers the prior from step 0
    y = [bolt.equilibrium(P)[1], 0.0, P.F_min, 0.0]
    for _ in range(100):  # 10 updates
        ad.correct_floats(y)
        ad.predict_floats([P.F_min])
    steps = np.diff([P.k2, *user.k2]) / np.array([P.k2, *user.k2[:-1]])
    assert np.allclose(steps[:5], 0.05, rtol=1e-12) and user.k2[-1] == pytest.approx(1.3 * P.k2)
    # the std sent with each step includes the part of the way still to go
    assert user.std[1] == pytest.approx(math.hypot(0.013 * P.k2, 1.3 * P.k2 - 1.05 * P.k2))
    assert user.std[-1] == pytest.approx(0.013 * P.k2)
    assert kf.model.C[2, 0] == pytest.approx(1.3 * P.k2)  # the Kalman filter's model follows


@pytest.mark.parametrize(
    "kw, msg",
    [
        ({"tolerance": -1.0}, "tolerance must be a finite relative change >= 0"),
        ({"max_step": 0.0}, "max_step must be a positive relative change per update"),
        ({"keep": "z"}, "keep must be 'estimate' or 'outputs'"),
    ],
)
def test_adaptive_stiffness_bad_values(kw, msg):
    with pytest.raises(cbfkit.ParameterError, match=msg):
        bolt.AdaptiveStiffness(
            bolt.kalman_estimator(P), bolt.linearisation(P), FixedStiffness(P.k2), **kw
        )
    with pytest.raises(cbfkit.ParameterError, match="prior_std must be a positive relative"):
        bolt.StiffnessEstimator(P.k2, 1e-3, prior_std=0.0)


def test_unused_scalar_model_is_a_linear_model():  # the float kernels on a plain LinearModel
    one = np.ones((1, 1))
    m = LinearModel(
        -one, one, np.zeros((1, 0)), np.zeros(1), one, 0 * one, np.zeros((1, 0)), np.zeros(1)
    )
    a, b = (
        KalmanFilter(m, 0.1, 1.0, process_noise=1.0),
        KalmanFilter(m, 0.1, 1.0, process_noise=1.0),
    )
    for k in range(20):
        a.correct([math.sin(k)])
        b.correct_floats([math.sin(k)])
        a.predict([0.5])
        b.predict_floats([0.5])
    assert np.array_equal(a.x_hat, b.x_hat) and b.w_hat.shape == (0,)


def test_kalman_kernels_against_the_matrix_form(rng):
    # the generated step against the textbook products (numpy), over a long sequence
    kf = bolt.kalman_estimator(P)
    K, C, Ad = kf.gain, kf._Cz, kf._Ad
    Bd = kf._BdT.T
    z = kf.z
    for _ in range(5000):
        y = (np.array([0.05, 0.0, 25e3, 0.0]) + rng.normal(0, [0.1, 0.5, 5e3, 1])).tolist()
        u = [rng.normal(0, 3e4)]
        z = z + K @ (np.array(y) - C @ z)
        kf.correct_floats(y)
        assert np.allclose(kf.z, z, rtol=1e-12, atol=1e-12 * np.abs(z).max())
        z = Ad @ z + Bd @ np.array(u)
        kf.predict_floats(u)
    assert np.allclose(kf.z, z, rtol=1e-12, atol=1e-12 * np.abs(z).max())
