"""Many closed loops at once: :func:`simulate_batch`.

B copies of one plant, each with its own initial state, disturbance record and (optionally)
parameter values, run in lockstep: at every control step the states are one (B, n) array, the
controller is called once on all of them (a :class:`~cbfkit.SafetyFilter` through
``solve_batch``, vectorised for the exact solvers; a plain controller as ``(t, X) -> U``), and
one explicit Runge-Kutta step advances them all. The per-step Python overhead is paid once
for the batch instead of once per run, which is what makes parameter and seed sweeps fast.

The step is the same as :func:`cbfkit.simulate`'s: the input is held over ``[t_k, t_k+1)``,
disturbance samples are held over each step, and the Runge-Kutta stages are combined in the
same order, so member i equals the single run of its own initial state, disturbance and
parameters to rounding.

**With observers** (``observers={j: BatchObserver(...)}``) the members of controller ``j`` run
the loop of a device, as :func:`cbfkit.simulate` does with ``measurement=`` and
``estimator=``: at each step the sensors sample the true states, a batched estimator fuses
the measurements, the controller sees only the estimates (a filter with
``disturbance="known"`` gets the estimated ``w``, and each row is tightened by the observer's
margin), and the estimator is moved on with the applied inputs. A batched estimator may also
hold the filter's parameters per member (an adapted stiffness, say): the rows are then
evaluated with one value per member.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import codegen
from ..errors import DimensionError, ParameterError, SimulationError
from ..filter.safety_filter import SafetyFilter, Status
from ..symbolic.systems import ControlAffineSystem
from .simulate import Tableau, Trajectory, _method

__all__ = ["BatchObserver", "BatchTrajectory", "SpilledRecord", "simulate_batch"]

#: What :func:`simulate_batch` can record, one array per name (the last four for the members
#: that have an observer only).
RECORDABLE = ("x", "u", "u_nominal", "w", "status", "x_hat", "w_hat", "y", "margin")
_OBSERVED = ("x_hat", "w_hat", "y", "margin")


@dataclass(frozen=True)
class BatchObserver:
    """Sensors, estimator and robust margin of the b members one controller drives.

    Every array has one row per member, in the order of the members (their indices in the
    batch, ascending).

    Attributes:
        measurement: ``(t, X (b, n), W (b, q)) -> Y (b, ny)``: the sensors on the true states
            and disturbances at ``t`` [s].
        estimator: A batched estimator: ``correct(Y)``, ``predict(U (b, m))``, ``x_hat``
            (b, n), ``w_hat`` (b, q) and ``covariance`` (e.g. a
            :class:`~cbfkit.estimation.KalmanFilter` built with ``batch=b``). It may have
            ``filter_params``: a mapping of the filter's parameters (symbols or names) to (b,)
            arrays, the values each member's rows use now.
        margin: ``(X_hat, U_prev, W_hat, covariance) -> (b, nb)``, the tightening of each row
            [row units] (``U_prev`` is the previous step's input, zeros at the first step), or
            None.
    """

    measurement: Callable[[float, np.ndarray, np.ndarray], Any]
    estimator: Any
    margin: Callable[..., Any] | None = None


_STATUS = np.array(list(Status), dtype=object)
_CODE = {s: s.value for s in Status}


class SpilledRecord:
    """A per-step record of shape ``(rows, B) + width`` kept in a file instead of memory.

    Rows are buffered in memory ``chunk`` at a time and each full buffer is appended to the
    file member by member, so that :meth:`column` reads one member's rows with one read per
    chunk. Memory stays at one buffer, whatever the duration; the file is removed by
    :meth:`close` (or with the folder it was made in).

    Args:
        path: The file to write.
        rows: Number of rows (steps).
        B: Number of members.
        width: The shape of one member's entry per row (``()`` for one number).
        dtype: The numbers' type.
        chunk: Rows per buffer.
    """

    def __init__(
        self,
        path: Any,
        rows: int,
        B: int,
        width: tuple[int, ...],
        dtype: Any = float,
        chunk: int = 4096,
    ) -> None:
        self.path, self.shape, self.dtype = path, (rows, B, *width), np.dtype(dtype)
        self.chunk = max(1, min(int(chunk), rows))
        self._buf = np.empty((self.chunk, B, *width), dtype=self.dtype)
        self._file = open(path, "wb")  # closed once the last row is written
        self._starts: list[tuple[int, int, int]] = []  # (first row, rows, byte offset)
        self._first = 0
        self._offset = 0

    def __setitem__(self, k: int, value: Any) -> None:
        j = k - self._first
        if j >= self.chunk:
            self._flush()
            j = k - self._first
        self._buf[j] = value
        if k == self.shape[0] - 1:
            self._flush(j + 1)
            self._file.close()

    def _flush(self, used: int | None = None) -> None:
        used = self.chunk if used is None else used
        block = np.ascontiguousarray(np.swapaxes(self._buf[:used], 0, 1))  # member-major
        self._file.write(block.tobytes())
        self._starts.append((self._first, used, self._offset))
        self._offset += block.nbytes
        self._first += used

    def column(self, i: int) -> np.ndarray:
        """Member ``i``'s rows, shape ``(rows,) + width`` (read from the file)."""
        rows, _, *width = self.shape
        per_row = int(np.prod(width, dtype=int)) * self.dtype.itemsize
        out = np.empty((rows, *width), dtype=self.dtype)
        with open(self.path, "rb") as f:
            for first, used, offset in self._starts:
                f.seek(offset + i * used * per_row)
                out[first : first + used] = np.frombuffer(
                    f.read(used * per_row), dtype=self.dtype
                ).reshape(used, *width)
        return out

    def close(self) -> None:
        """Remove the file."""
        import os

        self._file.close()
        if os.path.exists(self.path):
            os.remove(self.path)


def _column(rec: Any, i: int) -> np.ndarray:
    """Member ``i`` of a record in memory ((rows, B, ...) array) or in a file."""
    return rec.column(i) if isinstance(rec, SpilledRecord) else rec[:, i]


@dataclass(frozen=True)
class BatchTrajectory:
    """B closed-loop runs in lockstep; fields not recorded are None.

    With ``simulate_batch(..., spill=folder)`` the per-step records ``x``, ``u``,
    ``u_nominal``, ``status`` and the observer fields are :class:`SpilledRecord` files of the
    same shapes (read one member with :meth:`member` or ``record.column(i)``).

    Attributes:
        t: Times [s], shape (N+1,).
        x: States, shape (N+1, B, n).
        u: Applied inputs, shape (N, B, m).
        u_nominal: Nominal inputs, shape (N, B, m).
        w: True disturbances at ``t_k``, shape (N, B, q), or (N, D, q) with ``w_index``.
        w_index: The column of ``w`` of each member (members sharing one record), or None.
        status: :class:`~cbfkit.Status` codes (``Status.value``), shape (N, B), int8.
        x_final: The last states, shape (B, n) (always kept).
        observed: The members that have an observer, ascending, shape (B_o,); the observer
            fields below have one column per entry.
        x_hat: The state estimates the controllers used, shape (N, B_o, n).
        w_hat: The disturbance estimates, shape (N, B_o, q).
        y: The measurements, shape (N, B_o, ny).
        margin: The row tightenings, shape (N, B_o, nb).
        step_time: Wall time of each batched controller call [s], shape (N,).
        solver: The solver of each member's controller ("" for a plain controller).
        state_names, input_names, disturbance_names: Labels of the columns.
    """

    t: np.ndarray
    x: Any
    u: Any
    u_nominal: Any
    w: np.ndarray | None
    status: Any
    x_final: np.ndarray
    step_time: np.ndarray
    observed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    x_hat: Any = None
    w_hat: Any = None
    y: Any = None
    margin: Any = None
    w_index: np.ndarray | None = None
    solver: tuple[str, ...] = ()
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    disturbance_names: tuple[str, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def size(self) -> int:
        """The number of members B."""
        return int(self.x_final.shape[0])

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return float(self.t[1] - self.t[0])

    def close(self) -> None:
        """Remove the files of spilled records (nothing for records in memory)."""
        for name in ("x", "u", "u_nominal", "status", *_OBSERVED):
            rec = getattr(self, name)
            if isinstance(rec, SpilledRecord):
                rec.close()

    def member(self, i: int) -> Trajectory:
        """Member ``i`` as a :class:`~cbfkit.Trajectory` (views, no copies, of records in
        memory; read from the files of spilled ones; needs every field recorded but ``w`` and
        the observer's). Its ``solve_time`` is the batched call's time
        divided by B; an observed member has the observer fields that were recorded (the
        others are (N, 0))."""
        missing = [n for n in ("x", "u", "u_nominal", "status") if getattr(self, n) is None]
        if missing:
            raise ParameterError(
                f"member() needs the fields {missing}, which this batch did not record; pass "
                f"record={RECORDABLE} to simulate_batch."
            )
        n_steps = self.t.shape[0] - 1
        if self.w is None:
            w = np.zeros((n_steps, 0))
        else:  # members may share a disturbance record (w_index)
            w = self.w[:, i if self.w_index is None else self.w_index[i]]
        observer: dict[str, Any] = {}
        pos = np.flatnonzero(self.observed == i)
        if pos.size:
            for name in _OBSERVED:
                rec = getattr(self, name)
                observer[name] = _column(rec, pos[0]) if rec is not None else np.zeros((n_steps, 0))
        return Trajectory(
            t=self.t,
            x=_column(self.x, i),
            u=_column(self.u, i),
            u_nominal=_column(self.u_nominal, i),
            w=w,
            psi=np.zeros((n_steps, 0)),
            status=_STATUS[_column(self.status, i)],
            solve_time=self.step_time / self.size,
            slack=np.zeros((n_steps, 0)),
            state_names=self.state_names,
            input_names=self.input_names,
            disturbance_names=self.disturbance_names,
            meta={"solver": self.solver[i] if self.solver else "", "batch_size": self.size},
            **observer,
        )


def _plant_rhs(
    plant: ControlAffineSystem, params: Mapping[Any, Any] | None, B: int
) -> tuple[Callable[..., np.ndarray], list[Any]]:
    """The vectorised vector field ``f(X (n, B), U (m, B), W (q, B), p) -> (n, B)``."""
    symbols = tuple(plant.params)
    values: dict[Any, Any] = dict(plant.params)
    by_name = {str(s): s for s in symbols}
    for key, value in (params or {}).items():
        sym = by_name.get(key, key) if isinstance(key, str) else key
        if sym not in values:
            raise ParameterError(
                f"the plant has no parameter {key!r}; its parameters are {sorted(by_name)}."
            )
        arr = np.asarray(value, dtype=float)
        if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] != B):
            raise DimensionError(
                f"parameter {key!r} must be a number or an array of shape ({B},) (one value per "
                f"member); got shape {arr.shape}."
            )
        if not np.all(np.isfinite(arr)):
            raise ParameterError(f"parameter {key!r} must be finite; got {value!r}.")
        values[sym] = arr if arr.ndim else float(arr)
    fn = codegen.compile_batch(
        list(plant.xdot),
        [plant.states, plant.inputs, plant.disturbances, symbols],
        name="plant_batch",
    )
    return fn, [values[s] for s in symbols]


def _disturbance(value: Any, B: int, q: int, n_steps: int, index: np.ndarray | None = None):
    """``(at(t, k) -> (q, B), staged, samples)``: the disturbance at a time and step, whether it
    is a callable evaluated at every Runge-Kutta stage time (samples are held over each step),
    and the samples as an (N, B, q) view when it is sampled (the record of ``w`` is then that
    view, not a copy). With ``index`` the samples are (N, D, q) and member i takes column
    ``index[i]``."""
    if value is None:
        zero = np.zeros((q, B))
        return (lambda t, k: zero), False, None
    if callable(value) and not isinstance(value, np.ndarray):

        def at(t: float, k: int) -> np.ndarray:
            w = np.asarray(value(t), dtype=float)
            if w.shape not in ((q,), (B, q)) and not (q == 1 and w.shape in ((), (B,))):
                raise DimensionError(
                    f"disturbance(t={t}) has shape {w.shape}; expected ({B}, {q}) or ({q},)."
                )
            w = w.reshape(B, q) if w.size == B * q and w.ndim else np.broadcast_to(w, (B, q))
            return np.ascontiguousarray(w.T)

        return at, True, None
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 2 and q == 1:
        arr = arr[:, :, None]
    D = B if index is None else int(arr.shape[1]) if arr.ndim == 3 else -1
    if arr.ndim != 3 or arr.shape[0] not in (n_steps, n_steps + 1) or arr.shape[1:] != (D, q):
        what = "B" if index is None else "D (the columns disturbance_index refers to)"
        raise DimensionError(
            f"batched disturbance samples must have shape (N, {what}, q) or (N+1, {what}, q) "
            f"(or (N, {what}) for one disturbance) with N = {n_steps}, B = {B}, q = {q}; got "
            f"{np.shape(value)}."
        )
    if index is not None and (index.min() < 0 or index.max() >= D):
        raise DimensionError(
            f"disturbance_index must index the {D} columns of the samples; got values from "
            f"{index.min()} to {index.max()}."
        )
    if not np.all(np.isfinite(arr)):
        raise DimensionError("disturbance samples contain NaN or inf.")
    # (N, q, D); a view when q = 1 (a unit dimension does not break contiguity)
    per_step = np.ascontiguousarray(arr[:n_steps].transpose(0, 2, 1))
    if index is None:
        return (lambda t, k: per_step[k]), False, arr[:n_steps]
    return (lambda t, k: per_step[k][:, index]), False, arr[:n_steps]


def _controllers(
    controller: Any, groups: Any, B: int, n: int
) -> list[tuple[int, Any, slice | np.ndarray]]:
    """``[(index, controller, members)]``: which members each controller drives."""
    ctrls = list(controller) if isinstance(controller, (list, tuple)) else [controller]
    if groups is None:
        if len(ctrls) != 1:
            raise ParameterError(
                f"{len(ctrls)} controllers need groups= (one controller index per member)."
            )
        out: list[tuple[int, Any, slice | np.ndarray]] = [(0, ctrls[0], slice(0, B))]
    else:
        g = np.asarray(groups)
        if g.shape != (B,) or not np.issubdtype(g.dtype, np.integer):
            raise DimensionError(
                f"groups must be integers of shape ({B},); got {g.shape} {g.dtype}."
            )
        if g.min() < 0 or g.max() >= len(ctrls):
            raise ParameterError(f"groups must index the {len(ctrls)} controllers; got {set(g)}.")
        out = []
        for j, c in enumerate(ctrls):
            idx = np.flatnonzero(g == j)
            if idx.size == 0:
                continue
            contiguous = idx[-1] - idx[0] + 1 == idx.size
            out.append((j, c, slice(int(idx[0]), int(idx[-1]) + 1) if contiguous else idx))
    for _, c, _ in out:
        if isinstance(c, SafetyFilter) and c.n != n:
            raise DimensionError(f"a filter has {c.n} states but the plant has {n}.")
        if not (isinstance(c, SafetyFilter) or callable(c)):
            raise TypeError(f"a controller must be a SafetyFilter or a callable; got {c!r}.")
    return out


def _observers(
    observers: Mapping[int, BatchObserver] | None, ctrls: list[Any], n_ctrl: int
) -> dict[int, BatchObserver]:
    """The observers by controller index, checked."""
    out: dict[int, BatchObserver] = {}
    present = {j: c for j, c, _ in ctrls}
    for j, obs in (observers or {}).items():
        if not (isinstance(j, (int, np.integer)) and 0 <= j < n_ctrl):
            raise ParameterError(
                f"observers must be keyed by controller index (0 .. {n_ctrl - 1}); got {j!r}."
            )
        if not isinstance(obs, BatchObserver):
            raise TypeError(
                f"observers[{j}] must be a cbfkit.sim.batch.BatchObserver; got {obs!r}."
            )
        missing = [
            a for a in ("predict", "correct", "x_hat", "w_hat") if not hasattr(obs.estimator, a)
        ]
        if missing:
            raise TypeError(
                f"observers[{j}].estimator lacks {missing}; a batched estimator has "
                "correct(Y), predict(U), x_hat and w_hat with one row per member."
            )
        if obs.margin is not None and not isinstance(present.get(int(j)), SafetyFilter):
            raise ParameterError(
                f"observers[{j}] has a margin, which tightens a SafetyFilter's rows; controller "
                f"{j} is not a SafetyFilter."
            )
        if int(j) in present:
            out[int(j)] = obs
    return out


def simulate_batch(
    plant: ControlAffineSystem,
    controller: SafetyFilter | Callable[..., Any] | Sequence[Any],
    x0: Any,
    t_final: float,
    dt: float,
    *,
    disturbance: Any = None,
    params: Mapping[Any, Any] | None = None,
    groups: Any = None,
    size: int | None = None,
    observers: Mapping[int, BatchObserver] | None = None,
    disturbance_index: Any = None,
    spill: Any = None,
    method: str | Tableau = "rk4",
    substeps: int = 1,
    t0: float = 0.0,
    record: Sequence[str] = RECORDABLE,
) -> BatchTrajectory:
    """Simulate B copies of ``plant`` in lockstep (module docstring).

    Args:
        plant: A :class:`~cbfkit.ControlAffineSystem`.
        controller: A :class:`~cbfkit.SafetyFilter`, a vectorised callable
            ``(t, X) -> U`` (X of shape (b, n), U of shape (b, m)), or a sequence of them with
            ``groups``.
        x0: Initial states, shape (B, n), or (n,) for the same start (then ``size`` or another
            argument gives B).
        t_final: Duration [s]; a whole multiple of ``dt``.
        dt: Control period [s].
        disturbance: The true ``w``: None (zero), a callable ``t -> w`` of shape (B, q) or
            (q,), or samples at ``dt`` of shape (N, B, q) or (N+1, B, q) ((N, B) or (N+1, B)
            for one disturbance), held over each step.
        params: Plant parameter values by symbol or name: a number, or an array of shape (B,)
            (one value per member: e.g. an added-mass error per run). Controllers keep theirs.
        groups: With several controllers, the index of each member's controller, shape (B,).
        size: B, when nothing else gives it.
        observers: By controller index, a :class:`BatchObserver` for the members that
            controller drives: it then sees the estimates only (module docstring).
        disturbance_index: With samples of shape (N, D, q) or (N+1, D, q), the column each
            member takes, shape (B,) (members sharing one record, e.g. a nominal and a
            filtered run on the same sea, without a copy).
        spill: A folder: keep the per-step records in files there (:class:`SpilledRecord`),
            so that the memory no longer grows with the duration; None keeps them in memory.
        method: Integrator name (as for :func:`cbfkit.simulate`) or a :class:`Tableau`.
        substeps: Plant integration steps per control period.
        t0: Start time [s].
        record: The fields to keep per step, from :data:`RECORDABLE`; leave out what is not
            needed to bound the memory (8 B per number). A sampled ``w`` costs nothing: its
            record is a view of the samples.

    Returns:
        A :class:`BatchTrajectory`.

    Raises:
        SimulationError: a non-finite state or a controller, sensor or estimator error (names
            the step, the time and the first member concerned).
        DimensionError, ParameterError: bad arguments.
    """
    if not isinstance(plant, ControlAffineSystem):
        raise TypeError(
            f"simulate_batch needs a ControlAffineSystem plant (its vector field is compiled for "
            f"arrays); got {type(plant).__name__}."
        )
    bad = sorted(set(record) - set(RECORDABLE))
    if bad:
        raise ParameterError(f"cannot record {bad}; choose from {RECORDABLE}.")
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
    n, m, q = plant.n, plant.m, plant.q
    X0 = np.asarray(x0, dtype=float)
    B = (
        int(np.shape(disturbance_index)[0])
        if disturbance_index is not None and X0.ndim == 1
        else _batch_size(X0, disturbance, params, groups, size, n)
    )
    X0 = np.broadcast_to(X0, (B, n)) if X0.ndim == 1 else X0
    if X0.shape != (B, n):
        raise DimensionError(f"x0 must have shape ({B}, {n}) or ({n},); got {X0.shape}.")
    if not np.all(np.isfinite(X0)):
        raise DimensionError("x0 must be finite.")
    rhs, p = _plant_rhs(plant, params, B)
    w_index = None if disturbance_index is None else np.asarray(disturbance_index)
    if w_index is not None and (
        w_index.shape != (B,) or not np.issubdtype(w_index.dtype, np.integer)
    ):
        raise DimensionError(
            f"disturbance_index must be integers of shape ({B},); got {w_index.shape} "
            f"{w_index.dtype}."
        )
    w_at, staged, w_samples = _disturbance(disturbance, B, q, n_steps, w_index)
    new = _recorder(spill, n_steps)
    n_ctrl = len(controller) if isinstance(controller, (list, tuple)) else 1
    ctrls = _controllers(controller, groups, B, n)
    obs = _observers(observers, ctrls, n_ctrl)
    fasts = [_interval_rows(c) if isinstance(c, SafetyFilter) else None for _, c, _ in ctrls]

    keep = set(record)
    xs = new("x", n_steps + 1, (B, n), float) if "x" in keep else None
    us = new("u", n_steps, (B, m), float) if "u" in keep else None
    ks = new("u_nominal", n_steps, (B, m), float) if "u_nominal" in keep else None
    ws = np.empty((n_steps, B, q)) if "w" in keep and w_samples is None else None
    sts = new("status", n_steps, (B,), np.int8) if "status" in keep else None
    loops = [
        _ObservedLoop(obs[j], c, np.arange(B)[members], m, n_steps, keep, new, j)
        if j in obs
        else None
        for j, c, members in ctrls
    ]
    step_time = np.empty(n_steps)
    if xs is not None:
        xs[0] = X0
    Xt = np.ascontiguousarray(X0.T)  # (n, B): one row per state, as the generated code wants
    U = np.empty((B, m))
    K = np.empty((B, m))
    S = np.zeros(B, dtype=np.int8)
    a_mat = tab.padded()
    h = dt / substeps
    # dt times each tableau coefficient, formed once (as the generated scalar step does)
    ha = [[a * h for a in row] for row in a_mat]
    hb = [b * h for b in tab.b]
    clock = time.perf_counter
    k = 0
    # a blow-up is reported by the finiteness check below, not by numpy's overflow warnings
    with np.errstate(over="ignore", invalid="ignore"):
        try:
            for k in range(n_steps):
                t = t0 + k * dt
                Wt = w_at(t, k)
                c0 = clock()
                for (_, ctrl, members), fast, loop in zip(ctrls, fasts, loops, strict=True):
                    if loop is None:
                        _control(ctrl, fast, t, Xt[:, members], Wt[:, members], None, None,
                                 members, U, K, S)  # fmt: skip
                    else:
                        loop.step(k, t, Xt[:, members], Wt[:, members], fast, members, U, K, S)
                step_time[k] = clock() - c0
                if us is not None:
                    us[k] = U
                if ks is not None:
                    ks[k] = K
                if ws is not None:
                    ws[k] = Wt.T
                if sts is not None:
                    sts[k] = S
                Ut = np.ascontiguousarray(U.T)
                for j in range(substeps):
                    if staged:
                        tj = t + j * h
                        Ws = [w_at(tj + ci * h, k) for ci in tab.c]
                    else:
                        Ws = [Wt] * len(tab.b)
                    Xt = _rk_step(rhs, Xt, Ut, Ws, p, ha, hb, tab.b)
                if not math.isfinite(Xt.sum()) and not np.all(np.isfinite(Xt)):
                    i = int(np.flatnonzero(~np.all(np.isfinite(Xt), axis=0))[0])
                    raise SimulationError(
                        f"the state of member {i} became non-finite at step {k} (t = {t + dt:.6g} "
                        f"s): x = {Xt[:, i].tolist()}. Fix: reduce dt, add substeps, or check the "
                        "plant model.",
                        step=k,
                        t=t + dt,
                    )
                if xs is not None:
                    xs[k + 1] = Xt.T
        except SimulationError:
            raise
        except Exception as exc:
            where = next((lp.phase for lp in loops if lp is not None and lp.phase), "controller")
            raise SimulationError(
                f"the {where} failed at step {k} (t = {t0 + k * dt:.6g} s): {exc}",
                step=k,
                t=t0 + k * dt,
            ) from exc
    solver = ["" for _ in range(B)]
    for _, ctrl, members in ctrls:
        for i in np.arange(B)[members]:
            solver[i] = ctrl.solver if isinstance(ctrl, SafetyFilter) else ""
    done = [lp for lp in loops if lp is not None]
    observed = np.concatenate([lp.members for lp in done]) if done else np.zeros(0, np.intp)
    order = np.argsort(observed, kind="stable")
    fields: dict[str, Any] = {}
    for name in _OBSERVED:  # one column per observed member, in the members' order
        parts = [lp.records[name] for lp in done if name in lp.records]
        recorded = bool(parts) and len(parts) == len(done)
        if not recorded:
            fields[name] = None
        elif len(parts) == 1:  # one observer (the common case): its records as they are
            fields[name] = parts[0]
        elif any(isinstance(r, SpilledRecord) for r in parts):
            raise ParameterError(
                "spill= keeps the records of one observer only; give observers to one "
                "controller, or spill=None."
            )
        else:
            fields[name] = np.concatenate(parts, 1)[:, order]
    return BatchTrajectory(
        t=t0 + dt * np.arange(n_steps + 1),
        x=xs,
        u=us,
        u_nominal=ks,
        w=w_samples if "w" in keep and w_samples is not None else ws,
        status=sts,
        x_final=np.ascontiguousarray(Xt.T),
        step_time=step_time,
        observed=observed[order],
        **fields,
        w_index=w_index if w_samples is not None and "w" in keep else None,
        solver=tuple(solver),
        state_names=tuple(map(str, plant.states)),
        input_names=tuple(map(str, plant.inputs)),
        disturbance_names=tuple(map(str, plant.disturbances)),
    )


def _recorder(spill: Any, n_steps: int) -> Callable[..., Any]:
    """``new(name, rows, shape, dtype)``: an empty record, in memory or spilled to a file."""
    if spill is None:

        def in_memory(name: str, rows: int, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
            return np.empty((rows, *shape), dtype=dtype)

        return in_memory
    from pathlib import Path

    folder = Path(spill)
    if not folder.is_dir():
        raise ParameterError(f"spill must be an existing folder; got {str(spill)!r}.")
    budget = 8 * 2**20  # bytes of buffer per record: a few MB, whatever the duration

    def spilled(name: str, rows: int, shape: tuple[int, ...], dtype: Any) -> SpilledRecord:
        row = int(np.prod(shape, dtype=int)) * np.dtype(dtype).itemsize
        path = folder / f"{name}-{id(folder)}-{time.perf_counter_ns()}.bin"
        return SpilledRecord(path, rows, shape[0], shape[1:], dtype, chunk=max(1, budget // row))

    return spilled


class _ObservedLoop:
    """Sensors -> estimator -> controller -> estimator for the members of one controller."""

    def __init__(
        self,
        obs: BatchObserver,
        ctrl: Any,
        members: np.ndarray,
        m: int,
        n_steps: int,
        keep: set[str],
        new: Callable[..., Any],
        index: int,
    ) -> None:
        self.obs, self.ctrl, self.members = obs, ctrl, members
        self.new, self.index = new, index
        self.b = members.size
        self.is_filter = isinstance(ctrl, SafetyFilter)
        self.known = self.is_filter and ctrl.disturbance_known
        self.u_prev = np.zeros((self.b, m))
        self.phase = ""
        self.keep = keep
        self.n_steps = n_steps
        self.records: dict[str, np.ndarray] = {}
        self.param_index = (
            {str(s): i for i, s in enumerate(ctrl._rows.param_syms)} if self.is_filter else {}
        )

    def _record(self, name: str, k: int, value: np.ndarray) -> None:
        if name not in self.keep:
            return
        rec = self.records.get(name)
        if rec is None:
            rec = self.records[name] = self.new(name, self.n_steps, value.shape, float)
        rec[k] = value

    def _params(self) -> list[Any] | None:
        """The filter's parameter values with the estimator's per-member ones, or None."""
        given = getattr(self.obs.estimator, "filter_params", None)
        if not given or not self.is_filter:
            return None
        p = list(self.ctrl._rows.p)
        for key, value in given.items():
            name = str(key)
            if name not in self.param_index:
                raise ParameterError(
                    f"the estimator's filter_params name {name!r}, which is not a parameter of "
                    f"the filter; its parameters are {sorted(self.param_index)}."
                )
            p[self.param_index[name]] = np.asarray(value, dtype=float)
        return p

    def step(self, k, t, Xm, Wm, fast, members, U, K, S) -> None:
        obs, est = self.obs, self.obs.estimator
        self.phase = "sensors"
        Y = np.asarray(obs.measurement(t, Xm.T, Wm.T), dtype=float)
        # a sum is finite only if every entry is (the single loop's check, without a mask)
        if Y.ndim != 2 or Y.shape[0] != self.b or not math.isfinite(Y.sum()):
            raise DimensionError(
                f"the sensors returned shape {Y.shape} (or non-finite values); expected "
                f"({self.b}, ny) finite numbers, one row per observed member."
            )
        self.phase = "estimator"
        est.correct(Y)
        Xh = np.asarray(est.x_hat, dtype=float)
        Wh = np.asarray(est.w_hat, dtype=float)
        if not math.isfinite(Xh.sum() + Wh.sum()):
            bad = ~(np.all(np.isfinite(Xh), axis=1) & np.all(np.isfinite(Wh), axis=1))
            i = int(np.flatnonzero(bad)[0]) if bad.any() else 0
            raise DimensionError(
                f"the estimate of observed member {i} is not finite: x_hat = {Xh[i].tolist()}, "
                f"w_hat = {Wh[i].tolist()}."
            )
        MG = None
        self.phase = "controller"
        if obs.margin is not None:
            MG = np.asarray(obs.margin(Xh, self.u_prev, Wh, getattr(est, "covariance", None)))
        P = self._params()
        _control(self.ctrl, fast, t, np.ascontiguousarray(Xh.T), Wh.T if self.known else Wm,
                 MG, P, members, U, K, S)  # fmt: skip
        Um = U[members]
        self.u_prev = Um
        self.phase = "estimator"
        est.predict(Um)
        self.phase = ""
        self._record("x_hat", k, Xh)
        self._record("w_hat", k, Wh)
        self._record("y", k, Y)
        if MG is not None:
            self._record("margin", k, MG)


def _batch_size(X0, disturbance, params, groups, size, n) -> int:
    """B from the first argument that has a batch dimension."""
    if X0.ndim == 2:
        return int(X0.shape[0])
    if X0.shape != (n,):
        raise DimensionError(f"x0 must have shape (B, {n}) or ({n},); got {X0.shape}.")
    if disturbance is not None and not callable(disturbance):
        return int(np.shape(disturbance)[1])
    for v in (params or {}).values():
        if np.ndim(v) == 1:
            return int(np.shape(v)[0])
    if groups is not None:
        return int(np.shape(groups)[0])
    if size is None:
        raise ParameterError(
            "the batch size is not given: pass x0 of shape (B, n), batched disturbance samples, "
            "a parameter array, groups, or size=B."
        )
    return int(size)


def _interval_rows(flt: SafetyFilter) -> Callable[..., Any] | None:
    """For a one-input filter on the exact ``interval`` solver with a symbolic nominal law, and
    either no runtime disturbance or one known disturbance: ``rows(Xt (n, b), Wt (q, b), MG
    (b, nb) or None, p) -> (U, K, feasible)`` from one evaluation of the compiled rows
    (``solve_batch`` evaluates them again for the status, and loops over the states for a
    known ``w``); None otherwise. ``p`` is the parameter list (entries may be (b,) arrays, one
    value per member), None for the filter's own. A known ``w`` enters each row's offset as
    ``c + Le w`` and a margin as ``- margin``, the arithmetic of ``solve``."""
    try:
        known = flt._w_runtime and flt.disturbance_known
        applies = (
            flt.solver == "interval"
            and flt.m == 1
            and not flt._solver.soft
            and flt._k_symbolic
            and not flt.clfs
            and (not flt._w_runtime or (known and flt._rows.qe == 1))
        )
        compiled = flt._rows  # the filter's compiled rows (cbfkit.filter.rows.CompiledRows)
        rows_batch, sl_A, sl_c, solve, param_syms = (
            compiled.batch,
            compiled.sl_A,
            compiled.sl_c,
            flt._solver.solve_batch,
            compiled.param_syms,
        )
    except AttributeError:  # a filter built differently: the public solve_batch serves
        return None
    if not applies:
        return None
    # the batched rows hold no Le terms: compile them (one per barrier row, q = 1)
    le_batch = (
        codegen.compile_batch(
            [row.Le_psi[0] for row in flt.rows], [flt.system.states, param_syms], name="le_batch"
        )
        if known
        else None
    )

    def rows(Xt: np.ndarray, Wt: np.ndarray, MG: Any, p: Any) -> tuple[np.ndarray, ...]:
        pv = compiled.p if p is None else p
        with np.errstate(all="ignore"):  # non-finite rows are checked by the caller
            V = rows_batch(Xt, pv)
            C = V[sl_c] + le_batch(Xt, pv) * Wt[0] if le_batch is not None else V[sl_c]
            if MG is not None:
                C = C - MG.T
        U, feasible = solve(V[0], V[sl_A], C)
        feasible &= np.isfinite(U)
        return U, V[0], feasible

    return rows


def _solve_one(ctrl: SafetyFilter, x, w, t, mg, p, i) -> Any:
    """``ctrl.solve`` for one member, with that member's parameter values when ``p`` has any."""
    if p is None:
        return ctrl.solve(x, w=w, t=t, margin=mg)
    syms = ctrl._rows.param_syms
    own = dict(zip(syms, ctrl._rows.p, strict=True))
    mine = {s: float(v[i]) if np.ndim(v) else float(v) for s, v in zip(syms, p, strict=True)}
    ctrl.update_params(mine)
    try:
        return ctrl.solve(x, w=w, t=t, margin=mg)
    finally:
        ctrl.update_params(own)


def _control(ctrl, fast, t, Xc, Wc, MG, P, members, U, K, S) -> None:
    """Fill ``U``, ``K`` (nominal) and ``S`` (status codes) for ``members``, whose controller
    sees the states ``Xc`` (n, b) and disturbances ``Wc`` (q, b) (true or estimated); ``MG``
    (b, nb) tightens the rows and ``P`` holds per-member parameter values (both may be None)."""
    if fast is not None:
        u, k, ok = fast(Xc, Wc, MG, P)
        U[members, 0], K[members, 0] = u, k
        S[members] = u != k  # NOMINAL = 0, FILTERED = 1, as the single-run step reports it
        if not ok.all():  # infeasible or non-finite: the filter's own solve says what happened
            for j in np.flatnonzero(~ok).tolist():
                i = int(np.arange(U.shape[0])[members][j])
                w = Wc[:, j] if ctrl.disturbance_known else None
                res = _solve_one(ctrl, Xc[:, j], w, t, None if MG is None else MG[j], P, j)
                U[i], K[i], S[i] = res.u, res.u_nominal, res.status.value
        return
    Xm = Xc.T
    if not isinstance(ctrl, SafetyFilter):
        Um = np.asarray(ctrl(t, Xm), dtype=float)
        U[members] = Um.reshape(U[members].shape)
        K[members] = U[members]
        S[members] = 0
        return
    w = Wc.T if ctrl.disturbance_known else None
    if ctrl._k_symbolic and w is None and MG is None and P is None:
        # solve_batch: vectorised for the exact solvers, a loop of solve() otherwise
        Um, st = ctrl.solve_batch(Xm, t=t, return_status=True)
        U[members] = Um
        S[members] = np.fromiter(map(_CODE.__getitem__, st), dtype=np.int8, count=len(st))
        K[members] = ctrl._rows.batch(np.ascontiguousarray(Xm.T), ctrl._rows.p)[: ctrl.m].T
        return
    for j, (i, x) in enumerate(zip(np.arange(U.shape[0])[members].tolist(), Xm, strict=True)):
        res = _solve_one(
            ctrl, x, None if w is None else w[j], t, None if MG is None else MG[j], P, j
        )
        U[i], K[i], S[i] = res.u, res.u_nominal, res.status.value


def _rk_step(rhs, Xt, Ut, Ws, p, ha, hb, b) -> np.ndarray:
    """One explicit Runge-Kutta step of all members, stages combined as the scalar step does."""
    ks: list[np.ndarray] = []
    for i in range(len(b)):
        Xi = Xt
        for j in range(i):
            if ha[i][j] != 0:
                Xi = Xi + ha[i][j] * ks[j]
        ks.append(rhs(Xi, Ut, Ws[i], p))
    out = Xt
    for j in range(len(b)):
        if b[j] != 0:
            out = out + hb[j] * ks[j]
    return out
