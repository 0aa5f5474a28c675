"""The Bolt Lifesaver wave energy converter and its CBF mooring-force filter.

Reference: the seed paper, "Mitigating force oscillations in a wave energy converter using
control barrier functions" (control design model after [16] of that paper; Bolt Lifesaver by
Fred. Olsen Ltd.). Table 1 (plant) and Table 2 (controller) give every number in :class:`Params`.

States ``x = (x1, x2, x3, x4)``: floater heave [m], line coordinate ``x2 = L - L0`` [m], and
their velocities [m/s]. Input ``u = F_g`` (generator force [N]), disturbance ``w = F_w``
(wave excitation force [N]). Physics, eqs. (16)-(18):

    m1 x3' = F_w - d1 x3 - k1 x1 - F_m         (floater heave)
    m2 x4' = F_m - F_g - d2 x4                  (drum and gearbox)
    F_m    = k2 (x1 - x2) if x1 >= x2 else 0    (mooring line, eq. 17: it goes slack)

**Two printed signs of the paper disagree with these physics; the physics win.**

1. Eq. (20) prints ``g = +e_4 / m2``. From eq. (18), ``m2 x4' = F_m - F_g - d2 x4``, the
   generator force enters with a minus sign: ``g = -e_4 / m2``. (With the printed sign, a larger
   generator force would speed the drum up; the nominal law, eq. 21, would then pump energy
   into the PTO instead of extracting it.)
2. The quasi-static estimate prints ``phi(x) = -d1 x3 - k1 x1 - k2 (x1 - x2)``. The estimate is
   the ``w`` that makes ``x3' = 0`` in eq. (16): ``w = d1 x3 + k1 x1 + k2 (x1 - x2)``, the
   opposite sign. (The printed one would double the floater's restoring force in the
   filter's model instead of cancelling its acceleration.)

The filter uses the linear design model (eqs. 19-20, valid while the line is taut) and the
quasi-static estimate; the simulated plant keeps eq. (17)'s slack line. Undamped periods of the
design model: 2.7 s (floater) and 0.48 s (PTO), :func:`undamped_periods`.

Barriers (eqs. 23-24, with ``h = -B``): ``F_m >= F_min`` and ``F_m <= F_max``, both relative
degree 2 in ``F_g`` with the linear class-K gains ``gamma1``, ``gamma2`` (eqs. 26, 31).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import sympy as sp
from scipy.linalg import block_diag as scipy_block_diag

import cbfkit

__all__ = [
    "ESTIMATORS",
    "SENSOR_NAMES",
    "AdaptiveStiffness",
    "Params",
    "SensorNoise",
    "Sensors",
    "StiffnessEstimator",
    "barriers",
    "bounds",
    "closed_loop",
    "equilibrium",
    "estimation_errors",
    "kalman_estimator",
    "linearisation",
    "measured_outputs",
    "mooring_force",
    "nominal",
    "plant",
    "safety_filter",
    "signals",
    "symbols",
    "system",
    "undamped_periods",
    "units",
    "wave_estimate",
    "wave_force_model",
    "wec_metrics",
]


@dataclass(frozen=True)
class Params:
    """Bolt Lifesaver parameters (seed paper, Tables 1 and 2), SI units.

    Attributes:
        m1: Floater mass incl. hydrodynamic added mass [kg] (221 t).
        k1: Hydrostatic stiffness [N/m] (1225 kN/m).
        d1: Linearised hydrodynamic damping [N s/m] (5 kN/(m/s)).
        m2: Lumped PTO inertia (drum and gearbox) [kg] (3 t).
        k2: Mooring line axial stiffness [N/m] (500 kN/m).
        d2: PTO friction coefficient [N s/m] (0.5 kN/(m/s)).
        F_min: Minimum mooring force [N] (10 kN).
        F_max: Maximum mooring force [N] (100 kN).
        b: Damping coefficient of the nominal law [N s/m] (300 kN/(m/s)).
        gamma1: Inverse time constant of the first CBF order [1/s] (10).
        gamma2: Inverse time constant of the second CBF order [1/s] (20).
    """

    m1: float = 221e3
    k1: float = 1225e3
    d1: float = 5e3
    m2: float = 3e3
    k2: float = 500e3
    d2: float = 0.5e3
    F_min: float = 10e3
    F_max: float = 100e3
    b: float = 300e3
    gamma1: float = 10.0
    gamma2: float = 20.0


class _Symbols:
    """The model's sympy symbols (one set, shared by every function here)."""

    x = sp.symbols("x1:5", real=True)
    F_g, F_w = sp.symbols("F_g F_w", real=True)
    m1, k1, d1, m2, k2, d2, F_min, F_max, b = sp.symbols(
        "m1 k1 d1 m2 k2 d2 F_min F_max b", positive=True
    )


symbols = _Symbols
_S = _Symbols
_PARAM_NAMES = ("m1", "k1", "d1", "m2", "k2", "d2", "F_min", "F_max", "b")


def _values(params: Params) -> dict[sp.Symbol, float]:
    return {getattr(_S, name): getattr(params, name) for name in _PARAM_NAMES}


def _mooring(slack_line: bool) -> sp.Expr:
    x1, x2 = _S.x[0], _S.x[1]
    taut = _S.k2 * (x1 - x2)
    return sp.Max(taut, 0) if slack_line else taut


def _model(params: Params, slack_line: bool, name: str) -> cbfkit.ControlAffineSystem:
    x1, _, x3, x4 = _S.x
    F_m = _mooring(slack_line)
    xdot = [
        x3,
        x4,
        (_S.F_w - _S.d1 * x3 - _S.k1 * x1 - F_m) / _S.m1,  # eq. 16
        (F_m - _S.F_g - _S.d2 * x4) / _S.m2,  # eq. 18
    ]
    return cbfkit.ControlAffineSystem.from_equations(
        xdot=xdot,
        states=_S.x,
        inputs=[_S.F_g],
        disturbances=[_S.F_w],
        params=_values(params),
        name=name,
    )


def system(params: Params = Params()) -> cbfkit.ControlAffineSystem:
    """The linear control design model, eqs. (19)-(20) with ``g = -e_4 / m2`` (taut line)."""
    return _model(params, slack_line=False, name="bolt design model")


def plant(params: Params = Params()) -> cbfkit.ControlAffineSystem:
    """The simulated plant: the design model with eq. (17)'s slack line (``F_m = 0`` if slack)."""
    return _model(params, slack_line=True, name="bolt plant")


def barriers(params: Params = Params()) -> list[cbfkit.Barrier]:
    """Eqs. (23)-(24): ``F_m >= F_min`` and ``F_m <= F_max``, gains ``gamma1``, ``gamma2``."""
    F_m = _mooring(slack_line=False)
    alpha = [params.gamma1, params.gamma2]
    return [
        cbfkit.Barrier(F_m >= _S.F_min, alpha=alpha, name="F_min"),
        cbfkit.Barrier(F_m <= _S.F_max, alpha=alpha, name="F_max"),
    ]


def nominal(params: Params = Params()) -> sp.Expr:
    """Eq. (21): ``F_g = F_min + b x4`` clipped to ``[F_min, F_max]`` (a passive damper)."""
    x4 = _S.x[3]
    del params  # the law is written in the parameter symbols; values come with the system
    return sp.Min(sp.Max(_S.F_min + _S.b * x4, _S.F_min), _S.F_max)


def wave_estimate(params: Params = Params()) -> sp.Expr:
    """The quasi-static wave-force estimate: the ``F_w`` that makes ``x3' = 0`` (sign corrected)."""
    x1, x2, x3, _ = _S.x
    del params
    return _S.d1 * x3 + _S.k1 * x1 + _S.k2 * (x1 - x2)


def safety_filter(
    params: Params = Params(), solver: str = "auto", **kwargs: Any
) -> cbfkit.SafetyFilter:
    """The paper's implemented controller: eq. (21) filtered by eqs. (23)-(33).

    Uses the quasi-static estimate by default (``disturbance=`` overrides it); other keyword
    arguments go to :class:`cbfkit.SafetyFilter`.
    """
    kwargs.setdefault("disturbance", cbfkit.Estimated(wave_estimate(params)))
    return cbfkit.SafetyFilter(
        system(params), barriers(params), nominal=nominal(params), solver=solver, **kwargs
    )


def nominal_controller(params: Params = Params()):
    """Eq. (21) as a plain controller ``(t, x) -> [F_g]`` (the baseline of the comparison)."""
    lo, hi, b = params.F_min, params.F_max, params.b

    def control(t: float, x: np.ndarray) -> list[float]:
        return [min(max(lo + b * float(x[3]), lo), hi)]

    return control


def mooring_force(x: np.ndarray, params: Params = Params()) -> np.ndarray:
    """``F_m`` [N] of the plant (slack line) for states of shape (..., 4)."""
    x = np.asarray(x, dtype=float)
    return np.maximum(params.k2 * (x[..., 0] - x[..., 1]), 0.0)


def equilibrium(params: Params = Params()) -> np.ndarray:
    """The state at rest in still water with ``F_m = F_g = F_min`` (a start for simulations)."""
    x1 = -params.F_min / params.k1
    return np.array([x1, x1 - params.F_min / params.k2, 0.0, 0.0])


def undamped_periods(params: Params = Params()) -> tuple[float, float]:
    """The two undamped natural periods [s] of the design model (paper: 2.7 s and 0.48 s)."""
    p = params
    K = np.array([[p.k1 + p.k2, -p.k2], [-p.k2, p.k2]])
    M = np.diag([p.m1, p.m2])
    w2 = np.sort(np.linalg.eigvals(np.linalg.solve(M, K)).real)
    return float(2 * np.pi / np.sqrt(w2[0])), float(2 * np.pi / np.sqrt(w2[1]))


def pto_frequency(params: Params = Params()) -> float:
    """The PTO (drum) mode's undamped frequency [Hz] (about 2.07 Hz)."""
    return 1.0 / undamped_periods(params)[1]


def wec_metrics(
    traj: cbfkit.Trajectory, params: Params = Params(), t_settle: float = 0.0
) -> dict[str, float]:
    """WEC-specific metrics of a run, from ``t_settle`` [s] on.

    Returns:
        ``mean_power`` (``<F_g x4>`` [W], power absorbed by the generator), ``slack_fraction``
        (time with ``x1 < x2``), ``F_m_min``/``F_m_max`` [N], ``F_m_pto_band_rms`` (RMS of
        ``F_m`` in 1.5-3 Hz around the 0.48 s PTO mode [N], Welch PSD), ``F_m_del`` (1 Hz
        damage-equivalent load of ``F_m``, Wöhler exponent 3 [N]), and the violation of
        ``[F_min, F_max]`` by ``F_m``.
    """
    from cbfkit import metrics

    dt = traj.dt
    k0 = round(t_settle / dt)
    x = traj.x[k0:-1]  # states at step starts, aligned with the held inputs
    F_g = traj.u[k0:, 0]
    F_m = mooring_force(x, params)
    viol = metrics.constraint_violation(F_m, dt, lower=params.F_min, upper=params.F_max)
    return {
        "mean_power": float(np.mean(F_g * x[:, 3])),
        "slack_fraction": float(np.mean(x[:, 0] < x[:, 1])),
        "F_m_min": float(F_m.min()),
        "F_m_max": float(F_m.max()),
        "F_m_pto_band_rms": metrics.band_rms(F_m, dt, 1.5, 3.0),
        "F_m_del": metrics.damage_equivalent_load(F_m, dt, m=3.0),
        **{f"F_m_violation_{k}": v for k, v in viol.to_dict().items()},
    }


# --- sensors, state and wave-force estimation, adaptive stiffness (the paper's open problems) ---


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the Bolt's sensors' white noise, one sample per control period.

    Attributes:
        x2: Drum encoder, line coordinate [m] (1 mm).
        x4: Drum encoder, line speed [m/s] (1 mm/s).
        F_m: Load cell on the mooring line [N] (0.5 kN).
        a1: Floater IMU, heave acceleration [m/s^2] (0.02 m/s^2).
    """

    x2: float = 1e-3
    x4: float = 1e-3
    F_m: float = 0.5e3
    a1: float = 0.02

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (value >= 0.0 and np.isfinite(value)):
                raise cbfkit.ParameterError(
                    f"SensorNoise.{name} must be a finite standard deviation >= 0; got {value!r}."
                )

    def sigmas(self) -> np.ndarray:
        """The four standard deviations in the sensors' order (x2, x4, F_m, a1)."""
        return np.array([self.x2, self.x4, self.F_m, self.a1])

    def scaled(self, factor: float) -> SensorNoise:
        """Every level times ``factor`` (0: noise-free sensors)."""
        if not (factor >= 0.0 and np.isfinite(factor)):
            raise cbfkit.ParameterError(
                f"the noise factor must be >= 0 and finite; got {factor!r}."
            )
        return SensorNoise(*(factor * self.sigmas()).tolist())


#: What the sensors measure, in the order of :class:`Sensors`' output.
SENSOR_NAMES = ("x2_encoder", "x4_encoder", "F_m_load_cell", "a1_imu")
SENSOR_UNITS = ("m", "m/s", "N", "m/s^2")


class Sensors:
    """The device's measurements of the true plant: ``(t, x, w) -> y`` for :func:`cbfkit.simulate`.

    ``y = (x2, x4, F_m, a1)``: drum encoder position and speed, mooring line tension (load cell,
    as recorded in the paper's Fig. 3, with eq. 17's slack line) and floater heave acceleration
    (IMU, eq. 16), each with white Gaussian noise of :class:`SensorNoise`, drawn from its own
    seeded generator. The commanded generator force is the controller's own output: it reaches
    the estimator exactly, through ``predict(u)``. Nothing else of the state is measured: the
    floater's heave and velocity and the wave force are what the estimator must infer.

    Args:
        params: The *plant's* parameters (the true physics the sensors sample).
        noise: Noise levels (``SensorNoise().scaled(0)`` for exact sensors).
        seed: Seed of the noise (independent of the sea's).
    """

    names = SENSOR_NAMES
    units = SENSOR_UNITS
    _BLOCK = 4096

    def __init__(
        self, params: Params = Params(), noise: SensorNoise = SensorNoise(), seed: int = 0
    ):
        if not isinstance(noise, SensorNoise):
            raise TypeError(f"noise must be a bolt.SensorNoise; got {type(noise).__name__}.")
        self.params, self.noise = params, noise
        self._sigma = noise.sigmas()
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5E45]))
        self._block: list[list[float]] = []
        self._i = 0

    def _draw(self) -> list[float]:
        if self._i >= len(self._block):  # noise in blocks: one generator call per 4096 steps
            self._block = (self._rng.standard_normal((self._BLOCK, 4)) * self._sigma).tolist()
            self._i = 0
        row = self._block[self._i]
        self._i += 1
        return row

    def exact(self, x: Any, w: Any) -> np.ndarray:
        """The noise-free measurement of state ``x`` (..., 4) under wave force ``w`` [N]."""
        p = self.params
        x = np.asarray(x, dtype=float)
        F_m = mooring_force(x, p)
        a1 = (np.asarray(w, dtype=float)[..., 0] - p.d1 * x[..., 2] - p.k1 * x[..., 0] - F_m) / p.m1
        return np.stack([x[..., 1], x[..., 3], F_m, a1], axis=-1)

    def __call__(self, t: float, x: Any, w: Any) -> list[float]:
        """The noisy measurement at time ``t`` [s] (4 floats; plain floats, per step)."""
        return self.floats(t, x.tolist() if isinstance(x, np.ndarray) else x, w)

    def floats(self, t: float, x: Sequence[float], w: Sequence[float]) -> list[float]:
        """:meth:`__call__` on sequences of plain floats (the float path of cbfkit.simulate)."""
        p = self.params
        x1, x2, x3, x4 = x
        F_m = max(p.k2 * (x1 - x2), 0.0)
        w0 = float(w[0])
        a1 = (w0 - p.d1 * x3 - p.k1 * x1 - F_m) / p.m1
        n2, n4, nf, na = self._draw()
        return [x2 + n2, x4 + n4, F_m + nf, a1 + na]


def measured_outputs(params: Params = Params()) -> list[sp.Expr]:
    """The sensors' outputs in the design model's symbols: ``x2, x4, k2 (x1 - x2), x3'``."""
    x1, x2, _, x4 = _S.x
    return [x2, x4, _S.k2 * (x1 - x2), system(params).xdot[2]]


def linearisation(params: Params = Params()) -> Any:
    """The design model and the sensors' outputs, differentiated once and compiled
    (:class:`cbfkit.estimation.Linearisation`; exact: the design model is linear)."""
    from cbfkit.estimation import Linearisation

    return Linearisation(system(params), measured_outputs(params))


def wave_force_model(hs: float, tp: float, params: Params = Params()) -> Any:
    """The Kalman filter's model of the wave force: narrow-band noise at the peak frequency.

    A second-order oscillator at ``1 / tp`` [Hz] with damping ratio 0.3 (the JONSWAP peak's
    half-width is about 10-30 % of its frequency) and the standard deviation of the hydrostatic
    force of a sea of significant height ``hs``, ``k1 hs / 4`` [N]: a design sea, not the
    realised one.
    """
    from cbfkit.estimation import Oscillator

    return Oscillator(frequency=1.0 / tp, damping=0.3, sigma=params.k1 * hs / 4.0)


def kalman_estimator(
    params: Params = Params(),
    dt: float = 1e-3,
    noise: SensorNoise = SensorNoise(),
    hs: float = 1.5,
    tp: float = 10.0,
    process_noise: float = 1e-6,
) -> Any:
    """A steady-state Kalman filter of the design model plus the wave force (augmented).

    Args:
        params: The *controller's* parameters (its k2 may be wrong: ``--k2-error``).
        dt: Sampling period [s].
        noise: The sensors' noise levels (the measurement covariance ``R``); a level of zero
            is replaced by 1e-3 of the default, since the gain needs ``R > 0``.
        hs, tp: The design sea [m], [s] of the wave-force model (:func:`wave_force_model`).
        process_noise: Intensity of white noise on the floater and drum accelerations
            (model error) [(m/s^2)^2 / s].

    Returns:
        A :class:`cbfkit.estimation.KalmanFilter` started at :func:`equilibrium`.
    """
    from cbfkit.estimation import KalmanFilter

    lin = linearisation(params)
    floor = 1e-3 * SensorNoise().sigmas()
    R = np.maximum(noise.sigmas(), floor) ** 2
    return KalmanFilter(
        lin.at(np.zeros(4)),
        dt,
        R,
        disturbance=wave_force_model(hs, tp, params),
        process_noise=[0.0, 0.0, process_noise, process_noise],
        x0=equilibrium(params),
    )


def _controllable_form(num: Any, den: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, C)`` of the strictly proper ``num(s) / den(s)`` (``den`` monic) in controllable
    canonical form, as ``scipy.signal.tf2ss`` gives them (without importing scipy.signal)."""
    den = np.asarray(den, dtype=float)
    k = den.size
    num = np.concatenate([np.zeros(k - len(num)), np.asarray(num, dtype=float)])
    A = np.vstack([-den[None, 1:], np.eye(k - 2, k - 1)])
    return A, np.eye(k - 1, 1), (num[1:] - num[0] * den[1:])[None, :]


class StiffnessEstimator:
    """An online estimate of the mooring line stiffness k2, and its uncertainty, from the sensors.

    **Why this regression.** The paper (its open problem 2) proposes the time-averaged force
    balance: over a long window the drum's acceleration averages out, so ``<F_m> = <F_g> + d2
    <x4>``, and with ``F_m = k2 (x1 - x2)`` the stiffness follows from the mean stretch. That
    needs the absolute stretch ``x1 - x2``, i.e. the unstretched line length ``L0`` and the
    floater's mean heave, which neither the encoder (a relative length) nor the IMU (an
    acceleration) gives. With the load cell, the line's own constitutive law can be used
    instead, in the wave band where both sides are measured::

        G(s)[F_m] = k2 (G(s)/s^2 [a1] - G(s)[x2])

    where ``G`` is a band-pass (2nd-order high-pass at ``f_low``, 2nd-order low-pass at
    ``f_high``) and ``G / s^2`` applied to the IMU's heave acceleration ``a1`` is the band-passed
    heave ``x1`` (the high-pass removes the unknown mean and the integration drift, so no
    initial position is needed). The same filter on both sides keeps the relation exact for
    any k2, and the regression uses no model of the plant: a wrong k2 in the controller
    cannot bias its own estimate. Scalar recursive least squares with forgetting (memory
    ``memory`` seconds) on the decimated filtered signals gives k2; the noise on the regressor
    (the IMU's, after double integration) biases it low by about ``var(noise) / var(stretch)``,
    a few 1e-3 at the default noise levels.

    **Its uncertainty.** The design value ``k2_0`` is a prior of standard deviation
    ``prior_std * k2_0``; the regression adds the information ``c / (P s^2)``, where ``P`` is
    the least-squares covariance factor, ``s^2`` the running mean square of the a-priori
    residual (same memory) and ``c = min(1, 2 f_high decimate dt)`` the fraction of the
    decimated samples that are independent (the signals are band-limited to ``f_high``). The
    estimate :attr:`k2` is the precision-weighted mean of prior and regression and :attr:`std`
    its standard deviation: before the regression has data (the first ``settle`` seconds) they
    are the prior's, and the regression takes over as its information grows.

    Args:
        k2_0: Design value [N/m] (the controller's), the prior's mean.
        dt: Sampling period [s].
        f_low, f_high: Band edges [Hz] (the wave band; the 2.07 Hz PTO mode is excluded).
        memory: RLS memory [s].
        decimate: Update the regression every ``decimate`` samples (the filtered signals are
            band-limited to ``f_high``).
        settle: Seconds of filtering before the first regression update [s] (default
            ``1 / f_low``): the heave's initial position and velocity are invisible to the IMU
            but not to the encoder, so the first seconds of ``x1_f - x2_f`` carry a transient
            that decays with the high-pass (time constant ``1 / (0.71 * 2 pi f_low)``).
        prior_std: Standard deviation of the design value, relative to it [-] (0.15: the
            design value is trusted to about +-30 % at two standard deviations).
    """

    def __init__(
        self,
        k2_0: float,
        dt: float,
        f_low: float = 0.05,
        f_high: float = 0.5,
        memory: float = 60.0,
        decimate: int = 10,
        settle: float | None = None,
        prior_std: float = 0.15,
    ) -> None:
        from cbfkit.estimation import RecursiveLeastSquares, discretise

        if not (k2_0 > 0 and np.isfinite(k2_0)):
            raise cbfkit.ParameterError(f"k2_0 must be a positive stiffness [N/m]; got {k2_0!r}.")
        if not (0 < f_low < f_high < 0.5 / dt):
            raise cbfkit.ParameterError(
                f"need 0 < f_low < f_high < Nyquist ({0.5 / dt:g} Hz); got {f_low!r}, {f_high!r}."
            )
        if not (memory > 0 and np.isfinite(memory)):
            raise cbfkit.ParameterError(f"memory must be a positive time [s]; got {memory!r}.")
        if not (prior_std > 0 and np.isfinite(prior_std)):
            raise cbfkit.ParameterError(
                f"prior_std must be a positive relative standard deviation; got {prior_std!r}."
            )
        w0, w1 = 2 * np.pi * f_low, 2 * np.pi * f_high
        r2 = np.sqrt(2.0)
        den = np.polymul([1.0, r2 * w0, w0**2], [1.0, r2 * w1, w1**2])
        blocks = []
        for num in ([w1**2, 0.0, 0.0], [w1**2]):  # G for F_m and x2, G / s^2 for a1
            A, B, C = _controllable_form(num, den)
            Ad, Bd, _ = discretise(A, B, np.zeros_like(A), dt)
            blocks.append((Ad, Bd[:, 0], C[0]))
        (Ag, Bg, Cg), (Al, Bl, Cl) = blocks
        self._Ad = scipy_block_diag(Ag, Ag, Al)
        self._Bd = scipy_block_diag(Bg[:, None], Bg[:, None], Bl[:, None])
        self._C = scipy_block_diag(Cg[None, :], Cg[None, :], Cl[None, :])
        self._s: Any = None  # the filters' state (a tuple of floats once started)
        self._step, self._out = self._kernels()
        self.decimate = int(decimate)
        lam = 1.0 - self.decimate * dt / memory
        # the regressor is a stretch [m], ~0.05 m: P0 = (k2_0 / 0.01 m)^2 lets the first
        # seconds move the estimate freely (the prior enters through prior_std instead)
        self._rls = RecursiveLeastSquares([float(k2_0)], P0=(k2_0 / 1e-2) ** 2, forgetting=lam)
        self._count = 0
        self._settle = round((1.0 / f_low if settle is None else settle) / dt)
        self._s2 = math.nan  # running mean square residual [N^2]
        self._indep = min(1.0, 2.0 * f_high * self.decimate * dt)
        self.k2_0, self.prior_std = float(k2_0), float(prior_std)
        self._cache: tuple[float, float] | None = None
        self.dt = float(dt)

    def _kernels(self) -> tuple[Any, Any]:
        """The filters' step ``s -> Ad s + Bd v`` and output ``C s`` on plain floats."""
        from cbfkit.estimation.floats import Kernel

        ns = self._Ad.shape[0]
        s = [f"s{i}" for i in range(ns)]
        v = ["v0", "v1", "v2"]
        step = Kernel("stiffness_filters", ["s", "v"])
        step.lines += [f"{', '.join(s)}, = s", "v0, v1, v2 = v"]
        rows = [f"{step.dot(self._Ad[i], s)} + {step.dot(self._Bd[i], v)}" for i in range(ns)]
        step.lines.append(f"return ({''.join(r + ', ' for r in rows)})")
        out = Kernel("stiffness_outputs", ["s"])
        out.lines += [f"{', '.join(s)}, = s"]
        out.lines.append(f"return ({', '.join(out.dot(self._C[i], s) for i in range(3))})")
        return step.build(), out.build()

    @property
    def k2_regression(self) -> float:
        """The regression's own estimate [N/m] (the design value until it has data)."""
        return float(self._rls.theta[0])

    def _information(self) -> float:
        """The regression's information about k2 [1 / (N/m)^2] (0 before any data)."""
        if self._rls.samples < 2 or not self._s2 > 0.0:
            return 0.0
        return self._indep / (float(self._rls.P[0, 0]) * self._s2)

    def _posterior(self) -> tuple[float, float]:
        """``(k2, std)``, recomputed only after a regression update."""
        if self._cache is None:
            i0, i1 = 1.0 / self.std_prior**2, self._information()
            k2 = (i0 * self.k2_0 + i1 * self.k2_regression) / (i0 + i1)
            self._cache = (k2, 1.0 / math.sqrt(i0 + i1))
        return self._cache

    @property
    def k2(self) -> float:
        """The estimate [N/m]: prior and regression, weighted by their precision."""
        return self._posterior()[0]

    @property
    def std_prior(self) -> float:
        """Standard deviation of the design value [N/m]."""
        return self.prior_std * self.k2_0

    @property
    def std(self) -> float:
        """Standard deviation of :attr:`k2` [N/m]."""
        return self._posterior()[1]

    @property
    def samples(self) -> int:
        """Regression updates so far."""
        return self._rls.samples

    def update(self, y: Any) -> float:
        """Fuse one measurement ``y = (x2, x4, F_m, a1)`` (:class:`Sensors`); returns k2 [N/m]."""
        x2, _, F_m, a1 = y
        v = (float(F_m), float(x2), float(a1))
        if self._s is None:  # start at rest on the first sample (as if it had always been)
            n = self._Ad.shape[0]
            self._s = tuple(np.linalg.solve(np.eye(n) - self._Ad, self._Bd @ v).tolist())
        self._s = self._step(self._s, v)
        self._count += 1
        if self._count >= self._settle and self._count % self.decimate == 0:
            Fm_f, x2_f, x1_f = self._out(self._s)
            phi = x1_f - x2_f
            e = Fm_f - phi * self.k2_regression  # the a-priori residual
            lam = self._rls.forgetting
            self._s2 = e * e if self._s2 != self._s2 else lam * self._s2 + (1.0 - lam) * e * e
            self._rls.update_scalar(phi, Fm_f)
            self._cache = None
        return self.k2


class AdaptiveStiffness:
    """An estimator that adapts k2 online and hands it to its users (the paper's item 2).

    It wraps a state estimator (a :func:`kalman_estimator`) and a :class:`StiffnessEstimator`:
    every measurement goes to both. Every ``update_every`` seconds the stiffness estimate and
    its standard deviation go to the users: the standard deviation to each ``set_parameter_std``
    (a :class:`cbfkit.estimation.RobustMargin` declared ``uncertain=["k2"]``, which then keeps
    the rows under that k2 error too), and k2 itself to the Kalman filter's model
    (re-linearised, its steady-state gain recomputed, nothing re-derived; the estimate moved as
    ``keep`` says, :meth:`cbfkit.estimation.KalmanFilter.set_model`) and to each
    ``update_params`` (the safety filter, the margin). k2 is kept within a factor 2 of the
    design value. ``history`` records (time [s], k2 in use [N/m], std [N/m]) at each change.

    The k2 in use moves toward the estimate by at most ``max_step`` (relative) per update (a
    jump of the model would shake the state estimate), and only by more than the estimate's
    standard deviation (or ``tolerance``, relative): a move within the estimate's own noise
    would cost a re-linearisation and a Riccati solve for nothing. The standard deviation sent
    to the margin is ``hypot(std, k2_estimate - k2_in_use)``, so the rows stay covered for the
    part of the way not taken.

    Before the regression has data the estimate is the design value with the prior's standard
    deviation, so the margin covers the prior uncertainty from the first step; as data comes in,
    k2 moves to the regression's and the margin shrinks with its standard deviation.

    It follows the :class:`cbfkit.estimation.Estimator` interface (and its float path), so
    :func:`cbfkit.simulate` drives it like any estimator.
    """

    def __init__(
        self,
        kalman: Any,
        linearisation: Any,
        stiffness: StiffnessEstimator,
        users: Sequence[Any] = (),
        update_every: float = 1.0,
        tolerance: float = 1e-3,
        max_step: float = 0.05,
        keep: str = "outputs",
    ) -> None:
        if not (tolerance >= 0.0 and np.isfinite(tolerance)):
            raise cbfkit.ParameterError(
                f"tolerance must be a finite relative change >= 0; got {tolerance!r}."
            )
        self.kalman, self.lin, self.stiffness = kalman, linearisation, stiffness
        self.users = tuple(users)
        self.n, self.q = kalman.n, kalman.q
        self._every = max(1, round(update_every / kalman.dt))
        self._tol = float(tolerance)
        if not (max_step > 0.0 and np.isfinite(max_step)):
            raise cbfkit.ParameterError(
                f"max_step must be a positive relative change per update; got {max_step!r}."
            )
        self._max_step = float(max_step)
        if keep not in ("estimate", "outputs"):
            raise cbfkit.ParameterError(f"keep must be 'estimate' or 'outputs'; got {keep!r}.")
        self.keep = keep
        self._k = 0
        self.k2 = self._k2_design = stiffness.k2_0
        self.std = stiffness.std
        self.history: list[tuple[float, float, float]] = [(0.0, self.k2, self.std)]
        self._tell_std(self.std)

    def _tell_std(self, std: float) -> None:
        for user in self.users:
            if hasattr(user, "set_parameter_std"):
                user.set_parameter_std({_S.k2: std})

    def _adapt(self) -> bool:
        """Every ``update_every``: the std to the margin, k2 to the models; True if k2 moved."""
        self._k += 1
        if self._k % self._every:
            return False
        st = self.stiffness
        k2, std = st.k2, st.std
        if not (np.isfinite(k2) and np.isfinite(std)):
            return False
        # a regression gone astray (a fault, a slack-line storm) never reaches the filter
        # as an absurd stiffness: within a factor 2 of the design value
        k2 = min(max(k2, 0.5 * self._k2_design), 2.0 * self._k2_design)
        # the model in use moves toward the estimate by at most max_step per update (a model
        # jump would shake the state estimate), and only by more than the estimate's own std
        # (or tolerance): the margin covers what is left of the way, so a move within the
        # noise of the estimate (a re-linearisation and a Riccati solve) is not needed
        step = self._max_step * self.k2
        k2_used = self.k2 + min(max(k2 - self.k2, -step), step)
        moved = abs(k2_used - self.k2) > max(self._tol * self.k2, std)
        if moved:
            self._push(k2_used)
        std = math.hypot(std, k2 - self.k2)
        if std != self.std:
            self.std = std
            self._tell_std(std)
        if moved or std != self.history[-1][2]:
            self.history.append((self._k * self.kalman.dt, self.k2, self.std))
        return moved

    def correct(self, y: Any) -> None:
        """Fuse ``y`` in the state estimate and the stiffness regression."""
        self.kalman.correct(y)
        self.stiffness.update(y)
        self._adapt()

    def correct_floats(self, y: Sequence[float]) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """:meth:`correct` on plain floats; returns ``(x_hat, w_hat)``."""
        out = self.kalman.correct_floats(y)
        self.stiffness.update(y)
        if self._adapt():  # the model changed, and with keep="outputs" the estimate too
            kf = self.kalman
            return tuple(kf.x_hat.tolist()), tuple(kf.w_hat.tolist())
        return out

    def _push(self, k2: float) -> None:
        self.k2 = k2
        self.lin.update_params({_S.k2: k2})
        # the estimate keeps what the sensors said (the line force stays, the stretch rescales)
        self.kalman.set_model(self.lin.at(np.zeros(4)), keep=self.keep)
        for user in self.users:
            user.update_params({_S.k2: k2})

    def predict(self, u: Any) -> None:
        """Propagate the state estimate."""
        self.kalman.predict(u)

    def predict_floats(self, u: Sequence[float]) -> None:
        """:meth:`predict` on plain floats."""
        self.kalman.predict_floats(u)

    @property
    def x_hat(self) -> np.ndarray:
        """State estimate (4,)."""
        return self.kalman.x_hat

    @property
    def w_hat(self) -> np.ndarray:
        """Wave force estimate (1,) [N]."""
        return self.kalman.w_hat

    @property
    def covariance(self) -> np.ndarray:
        """Covariance of ``[x_hat; w_hat]``."""
        return self.kalman.covariance


def describe(params: Params = Params()) -> dict[str, float]:
    """The parameter values as a plain dict (for metrics files)."""
    return asdict(params)


# --- the scenario behind `cbfkit run bolt` -----------------------------------------------------

#: Wave-force (and state) sources of the CBF run: what the filter is given.
ESTIMATORS = ("kalman", "quasi-static", "true")
#: Seconds at the start of a run that the metrics skip: the sea's ramp-up (waves.DEFAULT_RAMP).
RAMP = 20.0
MIN_DURATION = 120.0
MIN_DURATION_REASON = (
    "the first 20 s are the wave ramp-up, which the metrics skip; the mean power, the mooring "
    "force spectrum and the time outside the bounds need at least about ten 10 s wave periods "
    "after it"
)


def _event_times(
    traj_nominal: cbfkit.Trajectory, params: Params, t_settle: float
) -> tuple[float, float]:
    """A representative window centre (largest nominal F_m) and a slack event (smallest F_m)."""
    t = traj_nominal.t
    F_m = mooring_force(traj_nominal.x, params)
    after = t >= t_settle
    t_peak = float(t[after][np.argmax(F_m[after])])
    t_slack = float(t[after][np.argmin(F_m[after])])
    return t_peak, t_slack


def _bound_lines(ax: Any, lo: float, hi: float, what: str) -> None:
    """The two limits, dotted and labelled inside the axes (``what``: whose limits they are)."""
    for value, name, dy in ((lo, "min", 3), (hi, "max", -11)):
        ax.axhline(value, color="k", ls=":", lw=1)
        ax.annotate(
            f"{what} {name} {value:g} kN",
            xy=(0.99, value),
            xycoords=("axes fraction", "data"),
            xytext=(0, dy),
            textcoords="offset points",
            ha="right",
            fontsize=7,
            bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 0.5},
        )


def _forces_figure(
    path: Any,
    trajs: dict[str, cbfkit.Trajectory],
    params: Params,
    window: tuple[float, float],
    title: str,
    note: str,
    labels: dict[str, str],
) -> Any:
    from cbfkit.plots import _pyplot, color

    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9.5, 10.5))
    lo, hi = window
    for i, (name, tr) in enumerate(trajs.items()):
        sel_x = (tr.t >= lo) & (tr.t <= hi)
        ts = tr.t[:-1]
        sel = (ts >= lo) & (ts <= hi)
        c, lab = color(name, i), labels[name]
        axes[0].plot(
            tr.t[sel_x], 1e-3 * mooring_force(tr.x[sel_x], params), color=c, lw=0.9, label=lab
        )
        axes[1].plot(ts[sel], 1e-3 * tr.u[sel, 0], color=c, lw=0.9, label=lab)
        if name != "nominal":
            axes[2].plot(
                ts[sel], 1e-3 * (tr.u[sel, 0] - tr.u_nominal[sel, 0]), color=c, lw=0.9, label=lab
            )
        power = tr.u[:, 0] * tr.x[:-1, 3]
        k0 = round(RAMP / tr.dt) if tr.t[-1] > 2 * RAMP else 0
        axes[3].plot(
            ts[sel],
            1e-3 * power[sel],
            color=c,
            lw=0.8,
            label=f"{lab} (mean {1e-3 * power[k0:].mean():.1f} kW after the ramp)",
        )
    kn = 1e-3
    _bound_lines(axes[0], params.F_min * kn, params.F_max * kn, "mooring force")
    _bound_lines(axes[1], params.F_min * kn, params.F_max * kn, "generator force")
    axes[0].set_ylabel("mooring line force\nF_m [kN]")
    axes[1].set_ylabel("generator force\nF_g [kN]")
    axes[2].set_ylabel("filter correction\nF_g - nominal F_g [kN]")
    axes[2].axhline(0.0, color="k", lw=0.5)
    axes[3].set_ylabel("absorbed power\nF_g x4 [kW]")
    axes[3].set_xlabel("time t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7)
    axes[0].set_title(title, fontsize=10)
    fig.text(0.01, 0.005, note, fontsize=7, ha="left", va="bottom", wrap=True)
    fig.tight_layout(rect=(0, 0.025, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _estimation_figure(
    path: Any,
    tr: cbfkit.Trajectory,
    params: Params,
    window: tuple[float, float],
    k2_history: np.ndarray,
    label: str,
) -> Any:
    from cbfkit.plots import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(9.5, 10.0))
    ts = tr.t[:-1]
    sel = (ts >= window[0]) & (ts <= window[1])
    rms_w = 1e-3 * float(np.sqrt(np.mean((tr.w_hat[sel, 0] - tr.w[sel, 0]) ** 2)))
    rms_x = 1e3 * float(np.sqrt(np.mean((tr.x_hat[sel, 0] - tr.x[:-1][sel, 0]) ** 2)))
    axes[0].plot(ts[sel], 1e-3 * tr.w[sel, 0], color="k", lw=1.2, label="true wave force")
    axes[0].plot(
        ts[sel],
        1e-3 * tr.w_hat[sel, 0],
        color="tab:red",
        lw=0.8,
        ls="--",
        label=f"estimated ({label}); RMS error {rms_w:.2f} kN",
    )
    axes[0].set_ylabel("wave excitation\nforce F_w [kN]")
    axes[1].plot(ts[sel], tr.x[:-1][sel, 0], color="k", lw=1.2, label="true floater heave")
    axes[1].plot(
        ts[sel],
        tr.x_hat[sel, 0],
        color="tab:red",
        lw=0.8,
        ls="--",
        label=f"estimated ({label}); RMS error {rms_x:.2f} mm",
    )
    axes[1].set_ylabel("floater heave\nx1 [m]")
    F_true = mooring_force(tr.x[:-1][sel], params)
    k2_used = np.interp(ts[sel], k2_history[:, 0], k2_history[:, 1])
    F_hat = k2_used * (tr.x_hat[sel, 0] - tr.x_hat[sel, 1])
    axes[2].plot(
        ts[sel],
        1e-3 * (F_hat - F_true),
        color="tab:red",
        lw=0.8,
        label="estimated - true mooring force",
    )
    axes[2].axhline(0.0, color="k", lw=0.5)
    axes[2].set_ylabel("mooring force\nestimation error [kN]")
    for ax in axes[:3]:
        ax.set_xlabel("time t [s]")
    axes[3].step(
        k2_history[:, 0],
        1e-3 * k2_history[:, 1],
        where="post",
        color="tab:red",
        label="k2 used by the estimator and the filter"
        + (" (adapted online)" if len(k2_history) > 2 else " (fixed: not adapted)"),
    )
    axes[3].axhline(1e-3 * params.k2, color="k", ls=":", lw=1)
    axes[3].annotate(
        f"plant's k2 = {1e-3 * params.k2:g} kN/m",
        xy=(1.0, 1e-3 * params.k2),
        xycoords=("axes fraction", "data"),
        xytext=(-4, 3),
        textcoords="offset points",
        ha="right",
        fontsize=7,
    )
    for f in (0.95, 1.05):
        axes[3].axhline(1e-3 * params.k2 * f, color="0.6", ls="--", lw=0.7)
    axes[3].set_ylabel("mooring stiffness\nk2 [kN/m]")
    axes[3].set_xlabel("time t [s] (whole run; dashed: plant's k2 +-5 %)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7)
    axes[0].set_title(
        f"What the {label} estimator infers from the sensors (encoder, load cell, IMU)\n"
        f"window {window[0]:.0f}-{window[1]:.0f} s, the same as the forces figure",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _figures(
    trajs: dict[str, cbfkit.Trajectory],
    params: Params,
    t_settle: float,
    labels: dict[str, str],
    k2_history: np.ndarray | None,
    estimator: str,
) -> Any:
    def draw(folder: Any) -> list[Any]:
        from pathlib import Path

        from cbfkit.plots import psd_figure

        folder = Path(folder)
        nom = trajs["nominal"]
        t_peak, t_slack = _event_times(nom, params, t_settle)
        span = float(nom.t[-1])
        lo = min(max(t_settle, t_peak - 30.0), max(t_settle, span - 60.0))
        window = (lo, min(lo + 60.0, span))
        note = (
            f"Window: the 60 s around the nominal law's largest mooring force (t = {t_peak:.1f} "
            f"s), after the {t_settle:.0f} s wave ramp. Dotted lines: the limits the filter "
            "keeps (top: mooring force; middle: the generator's own limits, which have the same "
            "values). Power: F_g times the drum speed x4."
        )
        out = [
            _forces_figure(
                folder / "fig5_forces.png",
                trajs,
                params,
                window,
                "Mooring and generator force: nominal law vs CBF filter (seed paper Fig. 5)",
                note,
                labels,
            )
        ]
        F_m_nom = mooring_force(nom.x, params)
        after = nom.t >= t_settle
        if F_m_nom[after].min() < params.F_min:
            zoom = (max(0.0, t_slack - 2.0), min(span, t_slack + 4.0))
            what = "the nominal law's smallest mooring force (the line goes slack below 0 kN)"
            if F_m_nom[after].min() > 0.0:
                what = "the nominal law's smallest mooring force (below F_min, line still taut)"
            out.append(
                _forces_figure(
                    folder / "fig6_zoom.png",
                    trajs,
                    params,
                    zoom,
                    f"Zoom on {what}",
                    f"Window: 6 s around t = {t_slack:.1f} s, where the nominal law's mooring "
                    "force is smallest. Dotted lines as in fig5_forces.png.",
                    labels,
                )
            )
        k0 = round(t_settle / nom.dt)
        out.append(
            psd_figure(
                folder / "psd_mooring_force.png",
                {labels[k]: mooring_force(tr.x[k0:], params) * 1e-3 for k, tr in trajs.items()},
                nom.dt,
                ylabel="PSD of the mooring force F_m [kN^2/Hz]",
                marks={
                    f"PTO mode {pto_frequency(params):.2f} Hz": pto_frequency(params),
                    f"floater {1 / undamped_periods(params)[0]:.2f} Hz": 1
                    / undamped_periods(params)[0],
                },
                fmax=5.0,
                title="Mooring force spectrum after the ramp: the 0.48 s PTO mode",
            )
        )
        cbf = trajs["cbf"]
        if cbf.observed and k2_history is not None:
            out.append(
                _estimation_figure(
                    folder / "fig_estimation.png", cbf, params, window, k2_history, estimator
                )
            )
        return out

    return draw


def _check_run_options(
    estimator: str, k2_error: float, adapt_k2: bool, noise: float, kappa: float
) -> None:
    if estimator not in ESTIMATORS:
        raise cbfkit.ParameterError(
            f"estimator must be one of {list(ESTIMATORS)}; got {estimator!r}."
        )
    if not (np.isfinite(k2_error) and k2_error > -1.0):
        raise cbfkit.ParameterError(
            f"k2_error must be a finite number > -1 (the controller's k2 is (1 + E) times the "
            f"plant's); got {k2_error!r}."
        )
    if adapt_k2 and estimator != "kalman":
        raise cbfkit.ParameterError(
            f"adapt_k2 needs the sensors of estimator='kalman'; got estimator={estimator!r}."
        )
    if not (np.isfinite(noise) and noise >= 0.0):
        raise cbfkit.ParameterError(
            f"noise must be a finite multiple >= 0 of the default sensor noise; got {noise!r}."
        )
    if not (np.isfinite(kappa) and kappa >= 0.0):
        raise cbfkit.ParameterError(
            f"kappa must be a finite number of standard deviations >= 0; got {kappa!r}."
        )


def closed_loop(
    estimator: str,
    params: Params,
    controller_params: Params,
    sea: Any,
    duration: float,
    dt: float,
    *,
    solver: str = "auto",
    seed: int = 0,
    noise: float = 1.0,
    kappa: float = 2.0,
    adapt_k2: bool = False,
) -> tuple[cbfkit.Trajectory, dict[str, Any]]:
    """The CBF run with the given wave-force source (``estimator``, one of :data:`ESTIMATORS`).

    - ``"kalman"``: the filter sees only :class:`Sensors` (noise ``noise`` times the defaults,
      seeded by ``seed``); a :func:`kalman_estimator` gives it the state and wave force, and
      each row is tightened by ``kappa`` standard deviations
      (:class:`cbfkit.estimation.RobustMargin`); with ``adapt_k2`` the stiffness is adapted
      online (:class:`AdaptiveStiffness`).
    - ``"quasi-static"``: the paper's controller: the true state and the quasi-static wave
      estimate (:func:`wave_estimate`).
    - ``"true"``: the oracle: the true state and the true wave force.

    Returns:
        The trajectory and ``{"k2_history": (K, 2) array of (t [s], k2 [N/m]), "k2": final}``.
    """
    from cbfkit.estimation import RobustMargin

    plant_ = plant(params)
    x0 = equilibrium(params)
    info: dict[str, Any] = {"k2_history": np.array([[0.0, controller_params.k2]])}
    if estimator == "quasi-static":
        flt = safety_filter(controller_params, solver=solver)
        tr = cbfkit.simulate(plant_, flt, x0, duration, dt, disturbance=sea.force)
    elif estimator == "true":
        flt = safety_filter(controller_params, solver=solver, disturbance="known")
        tr = cbfkit.simulate(plant_, flt, x0, duration, dt, disturbance=sea.force)
    else:
        levels = SensorNoise().scaled(noise)
        kf = kalman_estimator(controller_params, dt, levels, sea.sea.hs, sea.sea.tp)
        flt = safety_filter(controller_params, solver=solver, disturbance="known")
        # adapting k2, the margin also covers the k2 estimate's uncertainty (its std)
        margin = RobustMargin.for_filter(flt, kappa, uncertain=[_S.k2] if adapt_k2 else ())
        est: Any = kf
        if adapt_k2:
            est = AdaptiveStiffness(
                kf,
                linearisation(controller_params),
                StiffnessEstimator(controller_params.k2, dt),
                users=[flt, margin],
            )
        tr = cbfkit.simulate(
            plant_,
            flt,
            x0,
            duration,
            dt,
            disturbance=sea.force,
            measurement=Sensors(params, levels, seed=seed),
            estimator=est,
            margin=margin,
        )
        if adapt_k2:
            info["k2_history"] = np.array(est.history)[:, :2]
            info["k2_std"] = est.std
    hist = info["k2_history"]
    info["k2"] = float(hist[-1, 1])
    if hist[-1, 0] < duration:  # the last value holds to the end
        info["k2_history"] = np.vstack([hist, [[duration, hist[-1, 1]]]])
    return tr, info


def estimation_errors(
    tr: cbfkit.Trajectory, estimator: str, controller_params: Params, t_settle: float
) -> dict[str, float]:
    """RMS errors of the estimates the filter used, from ``t_settle`` on.

    Returns:
        ``x1_hat_rms_error`` [m], ``x3_hat_rms_error`` [m/s], ``w_hat_rms_error`` [N] (zero for
        ``"true"``; for ``"quasi-static"``, the quasi-static wave force at the true state).
    """
    k0 = round(t_settle / tr.dt)
    x = tr.x[k0:-1]
    if estimator == "kalman":
        xh, wh = tr.x_hat[k0:], tr.w_hat[k0:, 0]
    else:
        xh = x
        p = controller_params
        wh = (
            p.d1 * x[:, 2] + p.k1 * x[:, 0] + p.k2 * (x[:, 0] - x[:, 1])
            if estimator == "quasi-static"
            else tr.w[k0:, 0]
        )

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.square(e))))

    return {
        "x1_hat_rms_error": rms(xh[:, 0] - x[:, 0]),
        "x3_hat_rms_error": rms(xh[:, 2] - x[:, 2]),
        "w_hat_rms_error": rms(wh - tr.w[k0:, 0]),
    }


#: Units of the Bolt's own metrics (by key); :func:`units` adds the shared ones.
_UNITS = {
    "mean_power": "W",
    "slack_fraction": "1",
    "F_m_min": "N",
    "F_m_max": "N",
    "F_m_pto_band_rms": "N",
    "F_m_del": "N",
    "F_m_violation_max_violation": "N",
    "F_m_violation_integral": "N s",
    "F_m_violation_time_fraction": "1",
    "F_m_violation_n_episodes": "1",
    "F_m_violation_longest_episode": "s",
    "F_g_at_F_min_fraction": "1",
    "F_g_at_F_max_fraction": "1",
    "estimator": "",
    "k2_estimate": "N/m",
    "k2_error_after_300s": "1",
    "x1_hat_rms_error": "m",
    "x3_hat_rms_error": "m/s",
    "w_hat_rms_error": "N",
    "wall_time_s": "s",
    "pto_band_rms_reduction": "1",
    "power_loss_fraction": "1",
    "del_reduction": "1",
    "sea.hs_m": "m",
    "sea.tp_s": "s",
    "sea.seed": "",
    "sea.gamma": "1",
    "sea.ramp_s": "s",
    "sea.hm0_realised_m": "m",
    "t_settle_s": "s",
    "undamped_periods_s": "s",
    "k2_error": "1",
    "adapt_k2": "",
    "noise": "1",
    "kappa": "1",
    "params.m1": "kg",
    "params.k1": "N/m",
    "params.d1": "N s/m",
    "params.m2": "kg",
    "params.k2": "N/m",
    "params.d2": "N s/m",
    "params.F_min": "N",
    "params.F_max": "N",
    "params.b": "N s/m",
    "params.gamma1": "1/s",
    "params.gamma2": "1/s",
}


def bounds(params: Params = Params()) -> dict[str, tuple[float, float, str]]:
    """The bounds the filter keeps: the mooring line force in ``[F_min, F_max]`` [N]."""
    return {"F_m": (params.F_min, params.F_max, "N")}


def units(params: Params = Params()) -> dict[str, str]:
    """The unit of every metric :func:`run` reports (keys as in :attr:`cbfkit.Report.units`)."""
    from cbfkit.scenario import bound_units, filter_units

    return {**_UNITS, **filter_units("N"), **bound_units(bounds(params))}


def signals(params: Params = Params()) -> dict[str, Any]:
    """The quantities stored in the trajectory files of ``cbfkit run bolt``."""
    from cbfkit.scenario import Signal

    return {
        "x1": Signal("m", "floater heave", "x1"),
        "x2": Signal("m", "line coordinate at the drum, L - L0", "x2"),
        "x3": Signal("m/s", "floater heave velocity", "x3"),
        "x4": Signal("m/s", "line speed at the drum", "x4"),
        "F_g": Signal("N", "generator force", "F_g"),
        "F_w": Signal("N", "wave excitation force", "F_w"),
        "F_m": Signal("N", "mooring line force", lambda tr: mooring_force(tr.x, params)),
        "power": Signal(
            "W", "power absorbed by the generator, F_g x4", lambda tr: tr.u[:, 0] * tr.x[:-1, 3]
        ),
    }


def run(
    duration: float = 600.0,
    dt: float = 1e-3,
    seed: int = 0,
    hs: float = 1.5,
    tp: float = 10.0,
    solver: str = "auto",
    estimator: str = "kalman",
    k2_error: float = 0.0,
    adapt_k2: bool = False,
    noise: float = 1.0,
    kappa: float = 2.0,
    params: Params = Params(),
) -> cbfkit.Report:
    """Nominal law and CBF filter side by side on the same irregular sea (paper Figs. 5-6).

    Args:
        duration: Simulated time [s].
        dt: Control period and integration step [s] (also the sensors' sampling period).
        seed: Seed of the random wave phases (and of the sensor noise).
        hs: Significant wave height [m] (default 1.5 m: the nominal law saturates at F_max
            about 17 % of the time and slackens the line about 10 % of the time).
        tp: Peak period [s] (the paper's 10 s).
        solver: The filter's solver name.
        estimator: What the CBF filter is given (:func:`closed_loop`): ``"kalman"`` (the
            default: only the sensors the device has, a Kalman filter of the state and wave
            force, and rows tightened by its uncertainty), ``"quasi-static"`` (the paper: the
            true state and the quasi-static wave estimate) or ``"true"`` (an oracle).
        k2_error: The controller's (filter's and estimator's) k2 is ``(1 + k2_error)`` times the
            plant's [-].
        adapt_k2: Estimate k2 online from the sensors (:class:`StiffnessEstimator`; ``kalman``
            only).
        noise: Sensor noise as a multiple of :class:`SensorNoise`'s defaults (0: exact sensors).
        kappa: Robust margin of the ``kalman`` filter, in standard deviations of each row.
        params: The plant's parameters.
    """
    import time as _time
    from dataclasses import replace

    from cbfkit import metrics
    from cbfkit.models import waves
    from cbfkit.scenario import bound_rows, filter_rows, filter_summary, outside_bounds

    _check_run_options(estimator, k2_error, adapt_k2, noise, kappa)
    pc = replace(params, k2=params.k2 * (1.0 + k2_error))
    sea = waves.irregular_sea(waves.SeaState(hs, tp), duration, dt, seed=seed, k1=params.k1)
    t_settle = min(sea.ramp, 0.5 * duration)
    x0 = equilibrium(params)
    sim_plant = plant(params)
    nominal_traj = cbfkit.simulate(
        sim_plant, nominal_controller(params), x0, duration, dt, disturbance=sea.force
    )
    c0 = _time.perf_counter()
    cbf_traj, est_info = closed_loop(
        estimator,
        params,
        pc,
        sea,
        duration,
        dt,
        solver=solver,
        seed=seed,
        noise=noise,
        kappa=kappa,
        adapt_k2=adapt_k2,
    )
    wall = _time.perf_counter() - c0
    trajs = {"nominal": nominal_traj, "cbf": cbf_traj}
    k0 = round(t_settle / dt)
    safe = bounds(params)
    per: dict[str, Any] = {}
    for name, tr in trajs.items():
        sat = metrics.saturation(tr.u[k0:, 0], dt, params.F_min, params.F_max)
        per[name] = {
            **wec_metrics(tr, params, t_settle),
            "F_g_at_F_min_fraction": sat.fraction_at_min[0],
            "F_g_at_F_max_fraction": sat.fraction_at_max[0],
            "outside_bounds": outside_bounds(safe, {"F_m": mooring_force(tr.x[k0:-1], params)}, dt),
        }
    per["cbf"].update(filter_summary(cbf_traj, t_settle))
    hist = est_info["k2_history"]
    after_300 = hist[:, 0] >= 300.0
    if duration > 300.0:  # the k2 in use from 300 s on: the last value set before, and any after
        used = np.concatenate([hist[~after_300][-1:, 1], hist[after_300, 1]])
        k2_err_300 = float(np.max(np.abs(used / params.k2 - 1.0)))
    else:
        k2_err_300 = math.nan
    per["cbf"].update(
        {
            "estimator": estimator,
            "k2_estimate": est_info["k2"],
            "k2_error_after_300s": k2_err_300,
            **estimation_errors(cbf_traj, estimator, pc, t_settle),
            "wall_time_s": wall,
        }
    )
    n, c = per["nominal"], per["cbf"]
    comparison = {
        "pto_band_rms_reduction": 1.0 - c["F_m_pto_band_rms"] / n["F_m_pto_band_rms"],
        "power_loss_fraction": 1.0 - c["mean_power"] / n["mean_power"],
        "del_reduction": 1.0 - c["F_m_del"] / n["F_m_del"],
    }
    info = {
        "sea": {
            "hs_m": hs,
            "tp_s": tp,
            "seed": seed,
            "gamma": sea.sea.gamma,
            "ramp_s": sea.ramp,
            "hm0_realised_m": float(4 * np.std(sea.eta[k0:])),
        },
        "t_settle_s": t_settle,
        "undamped_periods_s": undamped_periods(params),
        "params": describe(params),
        "estimator": estimator,
        "k2_error": k2_error,
        "adapt_k2": adapt_k2,
        "noise": noise,
        "kappa": kappa,
    }
    kn = 1e-3
    table: list[Any] = [
        ("metric (after the ramp)", "nominal", f"cbf ({estimator})", "change"),
        *(
            (*row, "")
            for row in bound_rows(
                safe, n["outside_bounds"], c["outside_bounds"], display={"F_m": ("kN", 1e-3)}
            )
        ),
        (
            "line slack [% time]",
            f"{100 * n['slack_fraction']:.2f}",
            f"{100 * c['slack_fraction']:.2f}",
            "",
        ),
        (
            "mean power [kW]",
            f"{n['mean_power'] * kn:.2f}",
            f"{c['mean_power'] * kn:.2f}",
            f"{-100 * comparison['power_loss_fraction']:+.1f} %",
        ),
        (
            "F_m PTO-band RMS [kN]",
            f"{n['F_m_pto_band_rms'] * kn:.2f}",
            f"{c['F_m_pto_band_rms'] * kn:.2f}",
            f"{-100 * comparison['pto_band_rms_reduction']:+.1f} %",
        ),
        (
            "F_m min / max [kN]",
            f"{n['F_m_min'] * kn:.1f} / {n['F_m_max'] * kn:.1f}",
            f"{c['F_m_min'] * kn:.1f} / {c['F_m_max'] * kn:.1f}",
            "",
        ),
        (
            "F_m DEL, m=3 [kN]",
            f"{n['F_m_del'] * kn:.1f}",
            f"{c['F_m_del'] * kn:.1f}",
            f"{-100 * comparison['del_reduction']:+.1f} %",
        ),
        (
            "k2 used at the end / plant's [-]",
            "",
            f"{c['k2_estimate'] / params.k2:.4f}",
            "adapted" if adapt_k2 else "",
        ),
        (
            "RMS error x1 [mm] / x3 [mm/s] / F_w [kN]",
            "",
            f"{1e3 * c['x1_hat_rms_error']:.2f} / {1e3 * c['x3_hat_rms_error']:.2f} / "
            f"{kn * c['w_hat_rms_error']:.2f}",
            "",
        ),
        *((*row, "") for row in filter_rows(None, c)),
    ]
    labels = {"nominal": "nominal law", "cbf": f"CBF filter ({estimator})"}
    return cbfkit.Report(
        trajectories=trajs,
        metrics={"nominal": n, "cbf": c, "comparison": comparison, "run": info},
        table=table,
        figures=_figures(trajs, params, t_settle, labels, hist, estimator),
        units=units(params),
        bounds=safe,
        signals=signals(params),
    )


scenario = cbfkit.Scenario(
    name="bolt",
    description="Bolt Lifesaver WEC: nominal PTO law vs CBF mooring-force filter, irregular sea",
    run=run,
    options=(
        cbfkit.Option("duration", 600.0, "simulated time [s]"),
        cbfkit.Option("dt", 1e-3, "control period, sensor sampling and integration step [s]"),
        cbfkit.Option("seed", 0, "seed of the random wave phases and of the sensor noise"),
        cbfkit.Option("hs", 1.5, "significant wave height [m]"),
        cbfkit.Option("tp", 10.0, "peak period [s]"),
        cbfkit.Option("solver", "auto", "the filter's solver (see `cbfkit solvers`)"),
        cbfkit.Option(
            "estimator",
            "kalman",
            "what the CBF filter is given: kalman (sensors only: Kalman filter of the state and "
            "wave force, robust margins), quasi-static (the paper: true state, quasi-static "
            "wave estimate), true (oracle: true state and wave force)",
            choices=ESTIMATORS,
        ),
        cbfkit.Option(
            "k2_error", 0.0, "the controller's k2 is (1 + E) times the plant's [-] (e.g. 0.3)"
        ),
        cbfkit.Option("adapt_k2", False, "estimate k2 online from the sensors (kalman only)"),
        cbfkit.Option(
            "noise",
            1.0,
            "sensor noise, a multiple of the defaults (encoder 1 mm and 1 mm/s, load cell "
            "0.5 kN, IMU 0.02 m/s^2); 0 for exact sensors",
        ),
        cbfkit.Option(
            "kappa", 2.0, "robust margin of the kalman filter [standard deviations of each row]"
        ),
    ),
    min_duration=MIN_DURATION,
    min_duration_reason=MIN_DURATION_REASON,
    run_batch=__import__("cbfkit.models.bolt_batch", fromlist=["run_batch"]).run_batch,
)
