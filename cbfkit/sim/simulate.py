"""Fixed-step closed-loop simulation with a zero-order-hold controller.

The controller is sampled at ``t_k = t0 + k dt`` and its input held on ``[t_k, t_{k+1})``; the
plant is integrated over each step by an explicit Runge-Kutta method (``substeps`` steps of
``dt / substeps``). The plant always sees the true disturbance ``w``:

- a callable ``t -> w`` is evaluated at every Runge-Kutta stage time;
- samples at ``dt`` (N or N+1 of them, shape (N,) or (N, q)) are held over each step.

A :class:`~cbfkit.SafetyFilter` controller with ``disturbance="known"`` receives ``w(t_k)``;
any other filter uses its own model (an estimate, a bound, or ``w = 0``).

**With an observer** (``measurement=`` and ``estimator=``) the loop is the one a device runs:
plant -> sensors -> estimator -> controller. At each ``t_k`` the sensors sample the true state
and disturbance (``y_k = measurement(t_k, x_k, w_k)``), the estimator fuses ``y_k``
(:meth:`~cbfkit.estimation.Estimator.correct`), the controller is called on the estimates
``x_hat``, ``w_hat`` (a filter with ``disturbance="known"`` receives ``w_hat``, never the true
``w``; with ``margin=`` each barrier row is tightened by ``margin(x_hat, u_prev, w_hat,
covariance)``), and the estimator is moved on with the applied input
(:meth:`~cbfkit.estimation.Estimator.predict`). The :class:`Trajectory` then records ``x_hat``,
``w_hat``, the measurements ``y`` and the margins beside the true ``x`` and ``w``. When the
estimator, the margin and the sensors offer methods on plain floats (``correct_floats`` /
``predict_floats``, ``floats``; :mod:`cbfkit.estimation.base`) and the filter has a fused observed
step (one input, ``solver="interval"``, :func:`cbfkit.filter.fastpath.observed_step`), a step
runs on plain floats with the same results; a filter with ``disturbance="known"`` without an
observer takes the same fused step with the true ``w``.

For a :class:`~cbfkit.ControlAffineSystem` plant the Runge-Kutta step is generated code (fully
unrolled, on plain floats; :func:`cbfkit.codegen.compile_rk_step`), so a step of a small plant
costs a few microseconds. A plant given as a callable ``rhs(t, x, u, w) -> xdot`` is integrated
with numpy arrays.
"""

from __future__ import annotations

import gc
import itertools
import math
import operator
import sys
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import codegen
from ..errors import DimensionError, ParameterError, SimulationError, SolverError
from ..filter import checks, fastpath
from ..filter.safety_filter import SafetyFilter, Status
from ..symbolic.systems import ControlAffineSystem

__all__ = ["METHODS", "Tableau", "Trajectory", "simulate"]


@dataclass(frozen=True)
class Tableau:
    """Butcher tableau ``(c, A, b)`` of an explicit Runge-Kutta method of order ``order``."""

    c: tuple[float, ...]
    A: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    order: int
    name: str = ""

    def __post_init__(self) -> None:
        s = len(self.b)
        ok = len(self.c) == s and len(self.A) == s
        ok = ok and all(
            len(row) <= i or all(v == 0 for v in row[i:]) for i, row in enumerate(self.A)
        )
        if not ok or not math.isclose(sum(self.b), 1.0, rel_tol=1e-12):
            raise ParameterError(
                f"tableau {self.name!r} is not a consistent explicit method (s = {s}, sum(b) = "
                f"{sum(self.b)}); A must be strictly lower triangular and sum(b) = 1."
            )

    def padded(self) -> list[list[float]]:
        """``A`` as s full rows (missing entries are zero)."""
        s = len(self.b)
        return [list(row) + [0.0] * (s - len(row)) for row in self.A]


#: Integrators by name, like ``scipy.integrate.solve_ivp``'s ``method=``.
METHODS: dict[str, Tableau] = {
    "euler": Tableau((0.0,), ((),), (1.0,), 1, "euler"),
    "midpoint": Tableau((0.0, 0.5), ((), (0.5,)), (0.0, 1.0), 2, "midpoint"),
    "heun": Tableau((0.0, 1.0), ((), (1.0,)), (0.5, 0.5), 2, "heun"),
    "rk4": Tableau(
        (0.0, 0.5, 0.5, 1.0),
        ((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
        (1 / 6, 1 / 3, 1 / 3, 1 / 6),
        4,
        "rk4",
    ),
    "rk38": Tableau(
        (0.0, 1 / 3, 2 / 3, 1.0),
        ((), (1 / 3,), (-1 / 3, 1.0), (1.0, -1.0, 1.0)),
        (1 / 8, 3 / 8, 3 / 8, 1 / 8),
        4,
        "rk38",
    ),
}


_OBSERVER_FIELDS = ("x_hat", "w_hat", "y", "margin")
_STEP_FIELDS = ("u", "u_nominal", "w", "psi", "status", "solve_time", "slack", *_OBSERVER_FIELDS)


@dataclass(frozen=True)
class Trajectory:
    """A closed-loop run.

    States are samples at the N+1 times ``t``; everything the controller produced is one row
    per step k, held on ``[t_k, t_{k+1})``.

    Attributes:
        t: Times [s], shape (N+1,).
        x: States, shape (N+1, n).
        u: Applied inputs, shape (N, m).
        u_nominal: Nominal inputs, shape (N, m) (equal to ``u`` for a plain controller).
        w: True disturbance at ``t_k``, shape (N, q).
        psi: The filter's ``psi`` values at ``t_k``, shape (N, n_psi) (n_psi = 0 without one).
        status: A :class:`~cbfkit.Status` per step, shape (N,) (object array; NOMINAL for a
            plain controller).
        slack: The filter's slack per barrier, shape (N, n_barriers) (zeros without slack).
        solve_time: Wall time of each controller call [s], shape (N,).
        x_hat: The estimator's state estimate the controller used at ``t_k``, shape (N, n)
            ((N, 0) without an observer).
        w_hat: The estimator's disturbance estimate at ``t_k``, shape (N, q) ((N, 0) without).
        y: The measurement at ``t_k``, shape (N, ny) ((N, 0) without an observer).
        margin: The tightening of each barrier row at ``t_k``, shape (N, n_barriers) ((N, 0)
            without ``margin=``).
        psi_names: Labels of the ``psi`` columns.
        state_names, input_names, disturbance_names, output_names: Labels of the other columns.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    u_nominal: np.ndarray
    w: np.ndarray
    psi: np.ndarray
    status: np.ndarray
    solve_time: np.ndarray
    slack: np.ndarray
    psi_names: tuple[str, ...] = ()
    barrier_names: tuple[str, ...] = ()
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    disturbance_names: tuple[str, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)
    x_hat: np.ndarray = None  # type: ignore[assignment]
    w_hat: np.ndarray = None  # type: ignore[assignment]
    y: np.ndarray = None  # type: ignore[assignment]
    margin: np.ndarray = None  # type: ignore[assignment]
    output_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        n_steps = self.u.shape[0]
        for name in _OBSERVER_FIELDS:  # absent without an observer: (N, 0)
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros((n_steps, 0)))

    @property
    def observed(self) -> bool:
        """True when the run had an estimator (``x_hat`` and ``w_hat`` are filled)."""
        return self.x_hat.shape[1] > 0

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return float(self.t[1] - self.t[0]) if self.t.size > 1 else math.nan

    def every(self, k: int) -> Trajectory:
        """Every k-th sample (states at ``t[::k]``, per-step rows at the same step starts)."""
        if not (isinstance(k, int) and k >= 1):
            raise ParameterError(f"k must be a positive integer; got {k!r}.")
        cut = {name: getattr(self, name)[::k] for name in ("t", "x", *_STEP_FIELDS)}
        return Trajectory(
            **cut,
            psi_names=self.psi_names,
            barrier_names=self.barrier_names,
            state_names=self.state_names,
            input_names=self.input_names,
            disturbance_names=self.disturbance_names,
            output_names=self.output_names,
            meta={**self.meta, "every": k},
        )

    def status_counts(self) -> dict[str, int]:
        """Number of steps per status name."""
        return {str(s): int(np.sum(self.status == s)) for s in Status}

    def to_xarray(self) -> Any:
        """The run as a labelled ``xarray.Dataset`` (needs the optional dependency xarray).

        Per-step variables are on the dimension ``step`` with coordinate ``t_step`` (= t[:-1]);
        states on ``time``. A run with an observer adds ``x_hat`` (step, state), ``w_hat``
        (step, disturbance), ``y`` (step, output) and ``margin`` (step, barrier).
        """
        try:
            import xarray as xr
        except ImportError as exc:
            raise ImportError(
                "Trajectory.to_xarray needs xarray: pip install 'cbfkit[xarray]'."
            ) from exc
        n_steps = self.u.shape[0]
        ds = xr.Dataset(
            {
                "x": (("time", "state"), self.x),
                "u": (("step", "input"), self.u),
                "u_nominal": (("step", "input"), self.u_nominal),
                "w": (("step", "disturbance"), self.w),
                "psi": (("step", "psi_name"), self.psi),
                "status": (("step",), np.array([s.value for s in self.status], dtype=np.int8)),
                "solve_time": (("step",), self.solve_time),
                "slack": (("step", "barrier"), self.slack),
                **self._observer_vars(),
            },
            coords={
                "time": self.t,
                "t_step": (("step",), self.t[:n_steps]),
                "state": list(self.state_names) or list(range(self.x.shape[1])),
                "input": list(self.input_names) or list(range(self.u.shape[1])),
                "disturbance": list(self.disturbance_names) or list(range(self.w.shape[1])),
                "psi_name": list(self.psi_names),
                "barrier": list(self.barrier_names) or list(range(self.slack.shape[1])),
                **(
                    {"output": list(self.output_names) or list(range(self.y.shape[1]))}
                    if self.observed
                    else {}
                ),
            },
            attrs={
                "status_codes": ", ".join(f"{s.value}={s.name}" for s in Status),
                **{k: v for k, v in self.meta.items() if isinstance(v, (str, int, float))},
            },
        )
        ds["time"].attrs["units"] = "s"
        return ds

    def _observer_vars(self) -> dict[str, Any]:
        if not self.observed:
            return {}
        out = {
            "x_hat": (("step", "state"), self.x_hat),
            "w_hat": (("step", "disturbance"), self.w_hat),
            "y": (("step", "output"), self.y),
        }
        if self.margin.shape[1]:
            out["margin"] = (("step", "barrier"), self.margin)
        return out

    def save(self, path: str) -> str:
        """Write the run to ``path``: netCDF (``.nc``, via xarray) or ``.npz``; returns the path.

        netCDF files are netCDF4 with zlib compression when h5netcdf is installed (the
        ``cbfkit[xarray]`` extra), else netCDF3 through scipy (uncompressed).
        """
        if str(path).endswith(".nc"):
            ds = self.to_xarray()
            try:
                import h5netcdf  # noqa: F401
            except ImportError:
                ds.to_netcdf(path, engine="scipy")
            else:
                enc = {v: {"zlib": True, "complevel": 4} for v in ds.data_vars}
                ds.to_netcdf(path, engine="h5netcdf", encoding=enc)
            return str(path)
        arrays: dict[str, Any] = {
            "t": self.t,
            "x": self.x,
            "u": self.u,
            "u_nominal": self.u_nominal,
            "w": self.w,
            "psi": self.psi,
            "status": np.array([s.value for s in self.status], dtype=np.int8),
            "solve_time": self.solve_time,
            "slack": self.slack,
            "psi_names": np.array(self.psi_names, dtype=str),
            "state_names": np.array(self.state_names, dtype=str),
            "input_names": np.array(self.input_names, dtype=str),
        }
        if self.observed:
            arrays.update(
                x_hat=self.x_hat,
                w_hat=self.w_hat,
                y=self.y,
                margin=self.margin,
                output_names=np.array(self.output_names, dtype=str),
            )
        np.savez_compressed(path, **arrays)
        return str(path) if str(path).endswith(".npz") else f"{path}.npz"


def _method(method: str | Tableau) -> Tableau:
    if isinstance(method, Tableau):
        return method
    if method not in METHODS:
        raise ParameterError(
            f"unknown integration method {method!r}; choose one of {sorted(METHODS)} or pass a "
            f"cbfkit.simulate.Tableau."
        )
    return METHODS[method]


class _Disturbance:
    """The true disturbance: ``at(k)`` at step starts and ``stages(k, c)`` at stage times."""

    def __init__(self, value: Any, q: int | None, n_steps: int, t0: float, dt: float) -> None:
        self.t0, self.dt = t0, dt
        self.fn: Callable[[float], Any] | None = None
        self.samples: list[tuple[float, ...]] | None = None
        if value is None:
            self.q = q or 0
            self.samples = [(0.0,) * self.q] * n_steps
        elif callable(value) and not isinstance(value, np.ndarray):
            self.fn = value
            first = np.atleast_1d(np.asarray(value(t0), dtype=float))
            self.q = first.size
        else:
            arr = np.asarray(value, dtype=float)
            if arr.ndim == 1:
                arr = arr[:, None]
            if arr.ndim != 2 or arr.shape[0] not in (n_steps, n_steps + 1):
                raise DimensionError(
                    f"disturbance samples must have N = {n_steps} or N + 1 rows (one per step "
                    f"of dt), shape (N,) or (N, q); got shape {np.shape(value)}. Fix: sample it "
                    f"at the control period dt, or pass a callable t -> w."
                )
            if not np.all(np.isfinite(arr)):
                raise DimensionError("disturbance samples contain NaN or inf.")
            self.q = arr.shape[1]
            self.samples = arr[:n_steps].tolist()  # one list per step: unpacked like a tuple
        if q is not None and self.q != q:
            raise DimensionError(
                f"the plant has {q} disturbance(s) but the disturbance gives {self.q} value(s)."
            )

    def at(self, k: int) -> tuple[float, ...]:
        if self.samples is not None:
            return self.samples[k]
        return self._eval(self.t0 + k * self.dt)

    def _eval(self, t: float) -> tuple[float, ...]:
        assert self.fn is not None
        w = np.atleast_1d(np.asarray(self.fn(t), dtype=np.float64)).tolist()
        if len(w) != self.q:
            raise DimensionError(f"disturbance(t={t}) gave {len(w)} values; expected {self.q}.")
        return tuple(w)

    def stages(self, t: float, h: float, c: Sequence[float], held: tuple[float, ...]) -> list:
        if self.fn is None:
            return [held] * len(c)
        return [self._eval(t + ci * h) for ci in c]


def _compiled_plant(plant: ControlAffineSystem, tab: Tableau) -> tuple[Callable[..., Any], list]:
    """The generated step ``step(x, h, u, w_stages, p)`` and the parameter values ``p``."""
    params = tuple(plant.params)
    groups = [plant.inputs, plant.disturbances, params]
    step = codegen.compile_rk_step(
        list(plant.xdot), plant.states, groups, (tab.c, tab.padded(), tab.b), staged=1
    )
    return step, [plant.params[s] for s in params]


def _numpy_plant(rhs: Callable[..., Any], tab: Tableau, n: int) -> Callable[..., tuple[float, ...]]:
    a_mat = tab.padded()

    def step(x, h, u, ws, t):
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        ks: list[np.ndarray] = []
        for i, ci in enumerate(tab.c):
            xi = x + h * sum((a_mat[i][j] * ks[j] for j in range(i) if a_mat[i][j]), np.zeros(n))
            ki = np.asarray(rhs(t + ci * h, xi, u, np.asarray(ws[i], dtype=float)), dtype=float)
            if ki.shape != (n,):
                raise DimensionError(f"rhs(t, x, u, w) must return shape ({n},); got {ki.shape}.")
            ks.append(ki)
        return tuple((x + h * sum(bi * ki for bi, ki in zip(tab.b, ks, strict=True))).tolist())

    return step


class _Progress:
    """A minimal progress line on stderr (only when attached to a terminal, by default)."""

    def __init__(self, total: int, enabled: bool | None) -> None:
        self.enabled = (sys.stderr.isatty() and total >= 50_000) if enabled is None else enabled
        self.total, self.next, self.t0 = total, 0, time.perf_counter()

    def update(self, k: int) -> None:
        if k >= self.next:
            self.next = k + max(1, self.total // 100)
            frac = k / self.total
            elapsed = time.perf_counter() - self.t0
            eta = elapsed / frac - elapsed if frac > 0 else math.nan
            sys.stderr.write(f"\rsimulate: {100 * frac:5.1f}%  eta {eta:6.1f} s ")
            sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write(f"\rsimulate: done in {time.perf_counter() - self.t0:.1f} s        \n")


def simulate(
    plant: ControlAffineSystem | Callable[..., Any],
    controller: SafetyFilter | Callable[[float, np.ndarray], Any],
    x0: Any,
    t_final: float,
    dt: float,
    *,
    disturbance: Any = None,
    method: str | Tableau = "rk4",
    substeps: int = 1,
    t0: float = 0.0,
    progress: bool | None = None,
    measurement: Callable[[float, np.ndarray, np.ndarray], Any] | None = None,
    estimator: Any = None,
    margin: Callable[..., Any] | None = None,
) -> Trajectory:
    """Simulate ``plant`` under ``controller`` from ``x0`` for ``t_final`` seconds.

    Args:
        plant: A :class:`~cbfkit.ControlAffineSystem` (its own parameter values), or a callable
            ``rhs(t, x, u, w) -> xdot`` on numpy arrays.
        controller: A :class:`~cbfkit.SafetyFilter`, or a callable ``(t, x) -> u`` (with an
            observer it receives ``x_hat``).
        x0: Initial state, shape (n,).
        t_final: Duration [s]; a whole multiple of ``dt``.
        dt: Control period [s] (the input is held over each period).
        disturbance: The true ``w``: None (``w = 0``), a callable ``t -> w``, or samples at
            ``dt`` of shape (N,), (N, q), (N+1,) or (N+1, q) held over each step.
        method: Integrator name from :data:`METHODS` or a :class:`Tableau`.
        substeps: Plant integration steps per control period.
        t0: Start time [s].
        progress: Show a progress line on stderr; default: when stderr is a terminal and the
            run has at least 50k steps.
        measurement: The sensors, ``(t, x, w) -> y`` (numpy arrays in, ny numbers out): what the
            estimator sees, sampled at each ``t_k`` (with the noise it models). Needs
            ``estimator``.
        estimator: An :class:`~cbfkit.estimation.Estimator` (e.g. a
            :class:`~cbfkit.estimation.KalmanFilter`) started at its own prior; the controller
            then sees only its estimates. Needs ``measurement``.
        margin: ``(x_hat, u_prev, w_hat, covariance) -> (n_barriers,)``: the tightening of each
            barrier row passed to the filter's ``margin=`` at each step (e.g. a
            :class:`~cbfkit.estimation.RobustMargin`); ``u_prev`` is the input applied at the
            previous step (zeros at the first). Needs an estimator and a filter.

    Returns:
        A :class:`Trajectory`.

    Raises:
        SimulationError: a non-finite state, or an exception in the controller, the plant
            (including an overflow or a math domain error inside a symbolic plant), the
            disturbance, the sensors or the estimator, or a controller output of the wrong
            length; names the step and time and carries the trajectory computed so far
            (``exc.trajectory``: states up to ``t_k``; the inputs of the steps whose controller
            returned, including the failing step's when the plant failed), chained to the cause.
        KeyboardInterrupt: re-raised as it came (Ctrl-C), with the partial trajectory attached
            as ``exc.trajectory`` (and ``exc.step``, ``exc.t``), so a caller can save it.
        DimensionError, ParameterError: bad arguments.
    """
    tab = _method(method)
    if not (isinstance(substeps, int) and substeps >= 1):
        raise ParameterError(f"substeps must be a positive integer; got {substeps!r}.")
    if not (dt > 0 and math.isfinite(dt)) or not (t_final > 0 and math.isfinite(t_final)):
        raise ParameterError(f"dt and t_final must be positive and finite; got {dt}, {t_final}.")
    n_steps = round(t_final / dt)
    if n_steps < 1 or abs(n_steps * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ParameterError(
            f"t_final = {t_final} s is not a whole multiple of dt = {dt} s; Fix: choose "
            f"t_final = {max(1, n_steps) * dt:g}."
        )
    x: Any = [float(v) for v in np.asarray(x0, dtype=float).ravel()]
    symbolic = isinstance(plant, ControlAffineSystem)
    q: int | None
    m: int | None = None
    if isinstance(plant, ControlAffineSystem):
        n, q, m = plant.n, plant.q, plant.m
        if len(x) != n:
            raise DimensionError(f"x0 must have shape ({n},); got {np.shape(x0)}.")
        step, p = _compiled_plant(plant, tab)
    elif callable(plant):
        n, q = len(x), None
        step, p = _numpy_plant(plant, tab, n), None
    else:
        raise TypeError(f"plant must be a ControlAffineSystem or a callable rhs; got {plant!r}.")
    if not all(math.isfinite(v) for v in x):
        raise DimensionError(f"x0 must be finite; got {x}.")
    dist = _Disturbance(disturbance, q if symbolic else None, n_steps, t0, dt)
    if isinstance(controller, SafetyFilter):
        if controller.n != n:
            raise DimensionError(f"the filter has {controller.n} states but the plant has {n}.")
        if m is not None and controller.m != m:
            raise DimensionError(f"the filter has {controller.m} inputs but the plant has {m}.")
        m = controller.m
    observer = _check_observer(measurement, estimator, margin, controller, n, m)
    known = isinstance(controller, SafetyFilter) and controller.disturbance_known

    ctrl = _controller(controller, known, m)
    stages = dist.stages
    samples = dist.samples
    nst = len(tab.c)
    xs_rec: list[Any] = [tuple(x)]
    rec: list[tuple[Any, ...]] = []
    obs_rec = _ObservedRecord()
    h = dt / substeps
    bar = _Progress(n_steps, progress)
    clock = time.perf_counter
    isfinite = math.isfinite
    k = 0
    phase = "disturbance"

    def trajectory() -> Trajectory:
        return _assemble(xs_rec, rec, t0, dt, plant, controller, obs_rec, observer)

    def partial(message: str, exc: BaseException | None = None) -> SimulationError:
        err = SimulationError(message, trajectory=trajectory(), step=k, t=t0 + k * dt)
        if exc is not None:
            err.__cause__ = exc
        return err

    # The loop allocates only tuples of floats, which cannot form reference cycles; the cyclic
    # collector would rescan the growing records again and again (measured: 2x slower runs).
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        held = samples is not None and symbolic  # the common case: one generated step call
        extra = range(substeps - 1)
        show = bar.enabled
        if observer is not None:
            observe = observer.step
            obs_put = obs_rec.put
        for k in range(n_steps):
            t = t0 + k * dt
            phase = "disturbance"
            w = samples[k] if samples is not None else dist.at(k)
            if observer is not None:
                phase = "estimator"
                c0 = clock()
                try:
                    u, knom, psi, status, slack, ob = observe(t, x, w)
                except Exception as exc:
                    raise partial(
                        f"the {observer.phase} failed at step {k} (t = {t:.6g} s, x = {list(x)}): "
                        f"{exc}",
                        exc,
                    ) from exc
                obs_put(ob)
            else:
                phase = "controller"
                c0 = clock()
                try:
                    u, knom, psi, status, slack = ctrl(x, t, w)
                except Exception as exc:
                    raise partial(
                        f"the controller failed at step {k} (t = {t:.6g} s, x = {list(x)}): {exc}",
                        exc,
                    ) from exc
            rec.append((u, knom, w, psi, status, clock() - c0, slack))
            phase = "plant"
            if held:
                ws = (w,) * nst
                x = step(x, h, u, ws, p)
                for _ in extra:
                    x = step(x, h, u, ws, p)
            else:
                for j in range(substeps):
                    tj = t + j * h
                    phase = "disturbance"
                    wj = stages(tj, h, tab.c, w)
                    phase = "plant"
                    x = step(x, h, u, wj, tj) if not symbolic else step(x, h, u, wj, p)
            if not isfinite(sum(x)):
                raise partial(
                    f"the state became non-finite at step {k} (t = {t + dt:.6g} s): x = {list(x)} "
                    f"after u = {u}. Fix: reduce dt, add substeps, or check the plant model."
                )
            xs_rec.append(x)
            if show:
                bar.update(k)
        return trajectory()
    except SimulationError:
        raise
    except KeyboardInterrupt as exc:
        exc.trajectory = trajectory()  # type: ignore[attr-defined]
        exc.step, exc.t = k, t0 + k * dt  # type: ignore[attr-defined]
        raise
    except Exception as exc:
        x_now = list(xs_rec[-1])
        fix = {
            "plant": "Fix: check the plant model at this state and input (a slack or singular "
            "term, an overflow), reduce dt or add substeps.",
            "disturbance": "Fix: check the disturbance function at this time.",
        }.get(phase, "")
        u_now = f", u = {rec[-1][0]}" if phase == "plant" and rec else ""
        raise partial(
            f"the {phase} failed at step {k} (t = {t0 + k * dt:.6g} s, x = {x_now}{u_now}): "
            f"{type(exc).__name__}: {exc}. {fix}".rstrip(),
            exc,
        ) from exc
    finally:
        if gc_was_enabled:
            gc.enable()
        if bar.enabled:
            bar.close()


def _controller(controller: Any, known: bool, m: int | None) -> Callable[..., tuple[Any, ...]]:
    """``ctrl(x, t, w) -> (u, u_nominal, psi, status code, slack)`` on lists of floats."""
    if isinstance(controller, SafetyFilter):
        general = controller._simulation_step(known)
        fused = fastpath.observed_step(controller) if known else None
        if fused is None:
            return general
        no_margin = no_slack = (0.0,) * controller.nb

        def known_w(x, t, w):  # the true w given to the filter: the fused step with w
            r = fused(x, w, no_margin)
            if r is None:
                return general(x, t, w)  # raises the precise error, or reports infeasibility
            return [r[0]], [r[1]], r[2], r[3], no_slack

        return known_w
    width = [m]

    def ctrl(x, t, w):
        u = _plain_output(controller(t, np.array(x)), width)
        return u, u, (), 0, ()

    return ctrl


def _plain_output(value: Any, width: list[int | None]) -> list[float]:
    """A plain controller's output as m floats; the first output sets m when it is unknown.

    Raises:
        DimensionError: not a flat sequence of m finite numbers (None, a matrix, a wrong
            length, NaN or inf).
    """
    arr = None if value is None else np.asarray(value, dtype=float)
    if arr is None or arr.ndim > 1:
        shape = "None" if arr is None else f"shape {arr.shape}"
        raise DimensionError(
            f"the controller returned {value!r} ({shape}); it must return one number per "
            "input, a flat sequence (shape (m,))."
        )
    u = np.atleast_1d(arr).tolist()
    if width[0] is None:  # a callable plant: the first output sets m
        width[0] = len(u)
    if len(u) != width[0]:
        raise DimensionError(
            f"the controller returned {len(u)} value(s) {u}; the plant has {width[0]} input(s). "
            "Fix: return one number per input."
        )
    if not math.isfinite(sum(u)):
        raise DimensionError(f"the controller returned non-finite input(s) {u}.")
    return u


def _check_observer(
    measurement: Any, estimator: Any, margin: Any, controller: Any, n: int, m: int | None
) -> _Observer | None:
    if measurement is None and estimator is None:
        if margin is not None:
            raise ParameterError(
                "margin= needs an estimator (it is computed from the estimator's covariance); "
                "pass measurement= and estimator=, or drop margin=."
            )
        return None
    if measurement is None or estimator is None:
        raise ParameterError(
            "an observer needs both measurement= (the sensors, (t, x, w) -> y) and estimator= "
            "(e.g. a cbfkit.estimation.KalmanFilter); got only "
            f"{'measurement' if estimator is None else 'estimator'}."
        )
    if not callable(measurement):
        raise TypeError(f"measurement must be a callable (t, x, w) -> y; got {measurement!r}.")
    missing = [
        name
        for name in ("predict", "correct", "x_hat", "w_hat", "covariance")
        if not hasattr(estimator, name)
    ]
    if missing:
        raise TypeError(
            f"estimator {estimator!r} lacks {missing}; an estimator has predict(u), correct(y), "
            "x_hat, w_hat and covariance (cbfkit.estimation.Estimator)."
        )
    if getattr(estimator, "batch", None):
        raise ParameterError(
            "simulate runs one copy of the estimator; this one has a batch dimension "
            f"(batch = {estimator.batch}). Fix: build it without batch=."
        )
    xh = np.asarray(estimator.x_hat)
    if xh.shape != (n,):
        raise DimensionError(f"the estimator's x_hat has shape {xh.shape}; the plant has {n}.")
    if margin is not None:
        if not isinstance(controller, SafetyFilter):
            raise ParameterError(
                "margin= tightens a SafetyFilter's rows; the controller is a plain callable."
            )
        if not callable(margin):
            raise TypeError(
                f"margin must be a callable (x_hat, u, w_hat, cov) -> (nb,); got {margin!r}."
            )
    return _Observer(measurement, estimator, margin, controller, m)


class _Observer:
    """Sensors -> estimator -> controller at one step, on the estimates only.

    Two paths with the same results: the general one (arrays, :meth:`SafetyFilter.solve`) and,
    when every piece offers one, a path on plain floats: the estimator's ``correct_floats`` /
    ``predict_floats``, the margin's ``floats`` and the filter's fused observed step
    (:func:`cbfkit.filter.fastpath.observed_step`); a step the fused code cannot decide (an
    empty interval, a non-finite value) goes through :meth:`SafetyFilter.solve`, which reports.
    """

    def __init__(
        self, measurement: Any, estimator: Any, margin: Any, controller: Any, m: int | None
    ) -> None:
        self.measurement, self.estimator, self.margin = measurement, estimator, margin
        self.controller = controller
        self.is_filter = isinstance(controller, SafetyFilter)
        self.known = self.is_filter and controller.disturbance_known
        self.phase = "sensors"
        self.ny: int | None = None
        self.u_prev: np.ndarray | None = None
        self.width: list[int | None] = [m]
        fused = fastpath.observed_step(controller) if self.is_filter else None
        floats = all(
            callable(getattr(estimator, f, None)) for f in ("correct_floats", "predict_floats")
        )
        self.fused = fused if floats else None
        self.step: Callable[..., tuple[Any, ...]] = self._general_step
        if self.fused is not None:
            nb = controller.nb
            self._no_slack = (0.0,) * nb
            self._zero_margin = (0.0,) * nb
            self._u_floats: list[float] = [0.0] * controller.m
            mf = getattr(margin, "floats", None)
            self._margin_floats = mf if callable(mf) else None
            self._margin_checked: Any = None
            self.step = self._float_step_function()

    def _measure(self, t: float, x: Any, w: Any) -> list[float]:
        self.phase = "sensors"
        y = self.measurement(t, np.array(x), np.array(w))
        yl = y if type(y) is list else np.asarray(y, dtype=float).ravel().tolist()
        if len(yl) != self.ny or not math.isfinite(sum(yl)):
            return self._checked(yl)
        return yl

    def _checked(self, yl: list[float]) -> list[float]:
        """The first measurement sets ny; later ones must have ny finite numbers."""
        if self.ny is None:
            self.ny = len(yl)
        if len(yl) != self.ny or not math.isfinite(sum(yl)):
            raise DimensionError(f"the sensors returned {yl}; expected {self.ny} finite number(s).")
        return yl

    def _general_step(self, t: float, x: Any, w: Any) -> tuple[Any, ...]:
        """``(u, u_nominal, psi, status code, slack, (x_hat, w_hat, y, margin))``."""
        est = self.estimator
        yl = self._measure(t, x, w)
        self.phase = "estimator"
        est.correct(np.array(yl))
        xh, wh = est.x_hat, est.w_hat
        xl, wl = xh.tolist(), wh.tolist()
        if not math.isfinite(sum(xl) + sum(wl)):
            raise DimensionError(f"the estimate is not finite: x_hat = {xl}, w_hat = {wl}.")
        self.phase = "controller"
        mg: Any = ()
        if self.is_filter:
            flt = self.controller
            if self.margin is not None:
                u_prev = self.u_prev if self.u_prev is not None else np.zeros(flt.m)
                mg = self.margin(xh, u_prev, wh, est.covariance)
            out, ua = self._solve(t, xh, wh, mg if self.margin else None)
        else:
            u = _plain_output(self.controller(t, xh), self.width)
            ua = np.array(u)
            out = (u, u, (), 0, ())
        self.phase = "estimator"
        est.predict(ua)
        mgl = tuple(mg.tolist()) if isinstance(mg, np.ndarray) else tuple(mg)
        return (*out, (tuple(xl), tuple(wl), tuple(yl), mgl))

    def _solve(self, t: float, xh: Any, wh: Any, mg: Any) -> tuple[tuple[Any, ...], np.ndarray]:
        """The general filter step: ``((u, k, psi, status code, slack), u array)``."""
        res = self.controller.solve(xh, w=wh if self.known else None, t=t, margin=mg)
        if res.status is Status.FAILED:  # a failed solve never reaches the plant silently
            raise SolverError(
                f"the filter's solver failed (status FAILED) at x_hat = {np.asarray(xh).tolist()}."
            )
        ua = res.u
        self.u_prev = ua
        out = (ua.tolist(), res.u_nominal.tolist(), tuple(res.psi.tolist()))
        return (*out, res.status.value, tuple(res.slack.tolist())), ua

    def _float_step_function(self) -> Callable[..., tuple[Any, ...]]:
        """:meth:`_general_step` on plain floats (the same values), as one closure: every
        name it needs is bound once, and the phase is set only when a stage fails (a ``try``
        costs nothing until it raises)."""
        est, fused, known = self.estimator, self.fused, self.known
        assert fused is not None
        correct, predict = est.correct_floats, est.predict_floats
        measure = getattr(self.measurement, "floats", None)
        measure = measure if callable(measure) else None
        zero, no_slack, has_margin = self._zero_margin, self._no_slack, self.margin is not None
        margin = self._margin
        isfinite = math.isfinite
        state = self
        no_w = ()

        def step(t: float, x: Any, w: Any) -> tuple[Any, ...]:
            try:
                if measure is not None:
                    yl = measure(t, x, w)
                    if type(yl) is not list:
                        yl = np.asarray(yl, dtype=float).ravel().tolist()
                    if len(yl) != state.ny or not isfinite(sum(yl)):
                        yl = state._checked(yl)
                else:
                    yl = state._measure(t, x, w)
            except Exception:
                state.phase = "sensors"
                raise
            try:
                xl, wl = correct(yl)
                if not isfinite(sum(xl) + sum(wl)):
                    raise DimensionError(
                        f"the estimate is not finite: x_hat = {list(xl)}, w_hat = {wl}."
                    )
            except Exception:
                state.phase = "estimator"
                raise
            try:
                mg = margin(xl, wl) if has_margin else zero
                r = fused(xl, wl if known else no_w, mg)
                if r is not None:
                    u = [r[0]]
                    out: tuple[Any, ...] = (u, [r[1]], r[2], r[3], no_slack)
                else:  # the general path decides (and reports)
                    mga = np.array(mg) if has_margin else None
                    out, _ = state._solve(t, np.array(xl), np.array(wl), mga)
                    u = out[0]
                state._u_floats = u
            except Exception:
                state.phase = "controller"
                raise
            try:
                predict(u)
            except Exception:
                state.phase = "estimator"
                raise
            return (*out, (xl, wl, tuple(yl), mg if has_margin else no_w))

        return step

    def _margin(self, xl: Any, wl: Any) -> tuple[float, ...]:
        """This step's margin as nb floats, checked (finite, >= 0) unless it is the very
        tuple checked at the previous step (a margin that reuses its value)."""
        cov = self.estimator.covariance
        if self._margin_floats is not None:
            mg = self._margin_floats(xl, self._u_floats, wl, cov)
            if mg is self._margin_checked:
                return mg
        else:
            arr = self.margin(np.array(xl), np.array(self._u_floats), np.array(wl), cov)
            mg = tuple(np.asarray(arr, dtype=float).ravel().tolist())
        if len(mg) != len(self._zero_margin) or not (min(mg) >= 0.0 and math.isfinite(sum(mg))):
            # the filter's own check gives the precise message
            checks.margin(np.array(mg, dtype=float), (len(self._zero_margin),))
            raise ParameterError(f"the margin must be finite and >= 0; got {list(mg)}.")
        self._margin_checked = mg
        return mg


class _ObservedRecord:
    """What the observer saw at each step, ``(x_hat, w_hat, y, margin)``, as raw doubles: the
    values are copied out of their tuples at once (no float objects kept per step)."""

    def __init__(self) -> None:
        self.arrays = tuple(array("d") for _ in range(4))
        xh, wh, ys, mg = (a.extend for a in self.arrays)

        def put(ob: tuple[Any, ...]) -> None:
            xh(ob[0])
            wh(ob[1])
            ys(ob[2])
            mg(ob[3])

        self.put = put

    def rows(self, j: int, width: int, n_rows: int) -> np.ndarray:
        """Field ``j`` as an (n_rows, width) array."""
        if not width:
            return np.zeros((n_rows, 0))
        return np.frombuffer(self.arrays[j], dtype=float).reshape(n_rows, width).copy()


def _flat(rows: Sequence[Sequence[float]], width: int) -> np.ndarray:
    """Rows of equal length as an (N, width) float array, without a per-row conversion."""
    n = len(rows)
    out = np.fromiter(itertools.chain.from_iterable(rows), dtype=float, count=n * width)
    return out.reshape(n, width)


def _assemble(xs, rec, t0, dt, plant, controller, obs=None, observer=None) -> Trajectory:
    n_done = len(rec)
    n = len(xs[0])
    is_filter = isinstance(controller, SafetyFilter)
    us, ks, ws, psis, sts, times, slacks = (
        list(map(operator.itemgetter(j), rec)) for j in range(7)
    )
    m = len(us[0]) if us else (controller.m if is_filter else 0)
    q = len(ws[0]) if ws else 0
    npsi = len(controller.psi_names) if is_filter else 0
    nb = controller.nb if is_filter else 0
    status_of = np.array(list(Status), dtype=object)
    names: dict[str, Any] = {}
    if isinstance(plant, ControlAffineSystem):
        names = {
            "state_names": tuple(map(str, plant.states)),
            "input_names": tuple(map(str, plant.inputs)),
            "disturbance_names": tuple(map(str, plant.disturbances)),
        }
    extra: dict[str, Any] = {}
    if observer is not None:
        est = observer.estimator
        nq = np.asarray(est.w_hat).size
        ny = observer.ny or 0
        nmg = nb if observer.margin is not None else 0
        n_obs = len(obs.arrays[0]) // n
        extra = {
            "x_hat": obs.rows(0, n, n_obs),
            "w_hat": obs.rows(1, nq, n_obs),
            "y": obs.rows(2, ny, n_obs),
            "margin": obs.rows(3, nmg, n_obs),
            "output_names": tuple(getattr(observer.measurement, "names", ())),
        }
        if n_obs < n_done:  # a failure after the observer's record: keep rows aligned
            for key in ("x_hat", "w_hat", "y", "margin"):
                extra[key] = np.vstack(
                    [extra[key], np.full((n_done - n_obs, extra[key].shape[1]), np.nan)]
                )
    return Trajectory(
        t=t0 + dt * np.arange(len(xs)),
        x=_flat(xs, n),
        u=_flat(us, m),
        u_nominal=_flat(ks, m),
        w=_flat(ws, q),
        psi=_flat(psis, npsi),
        status=status_of[np.fromiter(sts, dtype=np.int64, count=n_done)],
        solve_time=np.fromiter(times, dtype=float, count=n_done),
        slack=_flat(slacks, nb),
        psi_names=controller.psi_names if is_filter else (),
        barrier_names=tuple(b.name for b in controller.barriers) if is_filter else (),
        **names,
        meta={"solver": controller.solver} if is_filter else {},
        **extra,
    )
