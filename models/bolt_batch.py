"""The Bolt scenario's cells many at once: the batched runner behind ``cbfkit sweep bolt``.

Each cell of a sweep is one ``cbfkit run bolt``: the nominal law and the CBF filter on one
irregular sea. Here the cells of a task share one vectorised closed loop
(:func:`cbfkit.simulate_batch`): every cell contributes two members (nominal and CBF) driven by
its own sea's force record, and the filter solves all CBF members of a step in one batch.
Then ``bolt.run`` itself runs for each cell with its simulations *served* from the batch
(:func:`_replay`): the run's own code computes every metric, so a cell's metrics are the
single run's by construction (the batched loop's arithmetic is the single loop's; the tests
compare every metric), and they follow any change of ``bolt.run``. Only the wall-clock
figures differ: ``solve_time`` is the batched call's time per member, ``wall_time_s`` the
loop's time per member.

**The Kalman loop** (``estimator="kalman"``, the default of ``cbfkit run bolt``) batches too:
the CBF members are observed members of the batch (:class:`cbfkit.sim.batch.BatchObserver`).
Their sensors (:class:`_Sensors`) are the cells' :class:`~cbfkit.models.bolt.Sensors`
vectorised, each cell drawing its noise from its own generator in the same blocks as a single
run, so each cell sees the same noise stream; the steady-state Kalman filter of each cell
(:class:`_Kalman`) is the one ``bolt.kalman_estimator`` builds, its matrices stacked over the
members (each cell's own wave-force model, hence its own gain); each row's robust margin is
the cell's :class:`~cbfkit.estimation.RobustMargin` (constant for the Bolt's linear rows).
With ``adapt_k2`` every member adapts its own stiffness (:class:`_Adaptive`), by the rules
of :class:`~cbfkit.models.bolt.AdaptiveStiffness`: the
:class:`~cbfkit.models.bolt.StiffnessEstimator` batched (:class:`_Stiffness`: one recursive
least squares and running residual per member, the band-pass filters summed term by term as
the single estimator's float kernels, so each member's k2 and std are its single estimator's
bit for bit on the same measurements); every ``update_every`` each member's k2 std goes to its
margin (:class:`_UncertainMargins`: the margin ``uncertain=[k2]``, its parameter gradients at
each member's estimate and k2 in one vectorised call a step), and when the step-limited k2 in
use moves, the member's Kalman model is re-linearised with the estimate moved so that the new
model predicts the same measurements (``KalmanFilter.set_model(keep="outputs")`` of a scratch
filter started from the member's estimate), its gain and margin recomputed, and its k2 handed
to the filter's rows as a per-member parameter (``BatchObserver``'s ``filter_params``: the
rows are evaluated with one k2 per member). The replay hands each cell's run the member's
history (time, k2, std) and final std.

Which cells batch: those whose options this runner knows (the Bolt scenario's, and
``m1_error`` for :data:`added_mass`), with an exact solver (``auto`` picks ``interval``).
QP backends and any option the scenario gains later run by ``bolt.run`` one at a time, as does
a cell whose run asks for a simulation the batch did not make.

Memory: a member keeps its states, inputs, statuses (and an observed member its estimates),
a cell its sea (its force record shared by its two members). When a task's records would
exceed :data:`TASK_MEMORY`, they go to files in a temporary folder (``simulate_batch``'s
``spill``) and each cell's are read back for its replay only, and of the seas only the force
records stay (``bolt.run`` makes each sea again in the replay), so a task holds its cells'
force records, a few MB of buffers and one cell's trajectories at a time, whatever the
duration.

:data:`added_mass` is the Bolt with an added-mass error, for the paper's robustness claim: the
plant's m1 is ``(1 + m1_error)`` times Table 1's, the controller's is not (the paper's filter
rows do not contain m1 at all; the oracle's do).
"""

from __future__ import annotations

import functools
import math
import tempfile
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import sympy as sp

import cbfkit
from cbfkit.sweep import CellMetrics

from . import waves

if TYPE_CHECKING:  # bolt imports this module to register the runner: import it late here
    from . import bolt

__all__ = [
    "TASK_MEMORY",
    "BoltBatch",
    "adaptation_reproduced",
    "run_batch",
]  # and added_mass (built on first use)

#: Bytes of records one batched task may hold in memory (beyond that they go to files).
TASK_MEMORY = 512 * 2**20

#: Options the batched loop reproduces; a cell with any other goes to ``bolt.run``.
_HANDLED = frozenset(
    {
        "duration",
        "dt",
        "seed",
        "hs",
        "tp",
        "solver",
        "estimator",
        "k2_error",
        "adapt_k2",
        "noise",
        "kappa",
    }
)
#: The CBF loops with the true state: the paper's (quasi-static wave estimate) and the oracle
#: (true wave force); the added-mass scenario runs only these.
_ESTIMATORS = frozenset({"quasi-static", "true"})
#: Every CBF loop of the Bolt: those and the Kalman loop (sensors, estimator, margins).
_ALL_ESTIMATORS = _ESTIMATORS | {"kalman"}
_EXACT_SOLVERS = frozenset({"auto", "interval"})
#: Bytes per simulated step and cell: two members of x (4 numbers), u, u_nominal (8 B each)
#: and a status byte, and the force record both share; the Kalman loop's CBF member adds
#: x_hat and w_hat (5 numbers).
_BYTES_PER_STEP = 2 * (6 * 8 + 1) + 8
_KALMAN_BYTES_PER_STEP = 5 * 8
#: Each cell's sea (t, eta, force), kept for the replay while the records are in memory.
_SEA_BYTES_PER_STEP = 3 * 8
#: With the records in files: the force record, and half as much again for the buffers and
#: the replay's arrays.
_SPILLED_BYTES_PER_STEP = 12


#: The fingerprint of the adaptation code :class:`_Adaptive` reproduces step for step
#: (``bolt.AdaptiveStiffness`` and ``bolt.StiffnessEstimator``, :func:`_adaptation_source`).
_ADAPTATION_REPRODUCED = "fea0fc343897cfad"


def _adaptation_source() -> str:
    """A fingerprint of the source of ``bolt.AdaptiveStiffness`` and ``StiffnessEstimator``."""
    import hashlib
    import inspect

    from . import bolt

    text = "".join(inspect.getsource(c) for c in (bolt.AdaptiveStiffness, bolt.StiffnessEstimator))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def adaptation_reproduced() -> bool:
    """True if the batched adaptation (:class:`_Adaptive`) is the algorithm ``bolt.run`` runs
    with ``adapt_k2``: any change to those two classes sends adapt_k2 cells to ``bolt.run``
    one at a time (never a batched answer from another algorithm) until :class:`_Adaptive`
    follows it and :data:`_ADAPTATION_REPRODUCED` is updated."""
    try:
        return _adaptation_source() == _ADAPTATION_REPRODUCED
    except (OSError, TypeError):  # no source to compare: do not batch the adaptation
        return False


class BoltBatch:
    """``run_batch(cells) -> [CellMetrics or None]`` for the Bolt scenario (module docstring).

    Args:
        extra: Options beyond the Bolt scenario's that the cells may carry (``m1_error`` for
            :data:`added_mass`).
        estimators: The CBF loops batched (the Kalman loop and adaptation among them).
    """

    def __init__(
        self, extra: Sequence[str] = (), estimators: frozenset[str] = _ALL_ESTIMATORS
    ) -> None:
        self.handled = _HANDLED | set(extra)
        self.estimators = estimators

    def supports(self, options: Mapping[str, Any]) -> bool:
        """True if the batched loop reproduces ``bolt.run(**options)``."""
        return (
            set(options) <= self.handled
            and options.get("solver", "auto") in _EXACT_SOLVERS
            and options.get("estimator") in self.estimators
            and (
                not options.get("adapt_k2", False)
                or (options.get("estimator") == "kalman" and adaptation_reproduced())
            )
        )

    def max_cells(self, options: Mapping[str, Any]) -> int:
        """How many cells of these options fit in :data:`TASK_MEMORY` (records in files)."""
        steps = round(float(options["duration"]) / float(options["dt"])) + 1
        return max(1, int(TASK_MEMORY // (_SPILLED_BYTES_PER_STEP * steps)))

    def __call__(self, cells: Sequence[Mapping[str, Any]]) -> list[CellMetrics | None]:
        """Run ``cells`` (full option sets of the Bolt scenario); None for those not supported."""
        out: list[CellMetrics | None] = [None] * len(cells)
        groups: dict[tuple[Any, ...], list[int]] = {}
        for i, c in enumerate(cells):
            if self.supports(c):
                key = tuple(c[k] for k in _GROUP_KEYS)
                groups.setdefault(key, []).append(i)
        for members in groups.values():
            for i, cell in zip(members, _run_group([cells[i] for i in members]), strict=True):
                out[i] = cell
        return out


#: Options the cells of one batched loop share (the others vary per member).
_GROUP_KEYS = ("duration", "dt", "solver", "estimator", "k2_error", "adapt_k2", "noise", "kappa")

run_batch = BoltBatch()


def _nominal_batch(params: bolt.Params) -> Any:
    """Eq. (21) on a batch of states: ``(t, X (b, 4)) -> U (b, 1)``, as ``nominal_controller``."""
    lo, hi, b = params.F_min, params.F_max, params.b

    def control(t: float, X: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(lo + b * X[:, 3], lo), hi)[:, None]

    return control


class _Mismatch(Exception):
    """``bolt.run`` asked for a simulation the batch did not make (the replay cannot serve it)."""


class _Memo:
    """Builders memoised by their arguments, for the replays of one group of cells."""

    def __init__(self) -> None:
        self.built: dict[Any, Any] = {}

    def wrap(self, name: str, fn: Any) -> Any:
        def memoised(*args: Any, **kwargs: Any) -> Any:
            try:
                key = (name, args, tuple(sorted(kwargs.items())))
                hash(key)
            except TypeError:  # an unhashable argument: build it
                return fn(*args, **kwargs)
            if key not in self.built:
                self.built[key] = fn(*args, **kwargs)
            return self.built[key]

        return memoised


def _metrics_only(report: cbfkit.Report) -> CellMetrics:
    """What a sweep keeps of a batched cell: its metrics and the controllers' names."""
    return CellMetrics(report.metrics, tuple(report.trajectories), batched=True)


def _run_group(cells: Sequence[Mapping[str, Any]], keep: Any = _metrics_only) -> list[Any]:
    """Cells that share :data:`_GROUP_KEYS`: one closed loop of 2 x len(cells) members
    (nominal and CBF per cell), then ``bolt.run`` of each cell with its two simulations served
    from the batch (:func:`_replay`); ``keep(report)`` of each cell (by default its metrics:
    the trajectories go at once), None for a cell whose run asked for a simulation the
    batch did not make (it then runs for real)."""
    from dataclasses import replace

    from . import bolt

    first = cells[0]
    duration, dt, estimator = float(first["duration"]), float(first["dt"]), first["estimator"]
    for c in cells:  # bolt.run's checks first, so that a bad value fails the same way
        bolt._check_run_options(
            c["estimator"], c["k2_error"], c["adapt_k2"], c["noise"], c["kappa"]
        )
    params = bolt.Params()
    pc = replace(params, k2=params.k2 * (1.0 + first["k2_error"]))  # the controller's
    B = len(cells)
    plants = [replace(params, m1=params.m1 * (1.0 + c.get("m1_error", 0.0))) for c in cells]
    steps = round(duration / dt) + 1
    per_cell = _BYTES_PER_STEP + (_KALMAN_BYTES_PER_STEP if estimator == "kalman" else 0)
    spilling = B * (per_cell + _SEA_BYTES_PER_STEP) * steps > TASK_MEMORY
    force = np.empty((steps, B))
    seas: list[Any] = []
    for j, c in enumerate(cells):
        sea = waves.irregular_sea(
            waves.SeaState(c["hs"], c["tp"]), duration, dt, seed=c["seed"], k1=params.k1
        )
        force[:, j] = sea.force
        # kept for the replay while the records are in memory; else bolt.run makes it again
        seas.append(None if spilling else sea)
        del sea
    kwargs = {"disturbance": "known"} if estimator != "quasi-static" else {}
    flt = bolt.safety_filter(pc, solver=first["solver"], **kwargs)
    observers, record, observer = {}, ["x", "u", "u_nominal", "w", "status"], None
    if estimator == "kalman":
        observer = _KalmanObserver(cells, plants, pc, flt, dt)
        observers = {1: observer.batch_observer()}
        record += ["x_hat", "w_hat"]
    with tempfile.TemporaryDirectory(prefix="cbfkit-batch-") as folder:
        t0 = time.perf_counter()
        batch = cbfkit.simulate_batch(
            bolt.plant(params),
            [_nominal_batch(params), flt],
            bolt.equilibrium(params),
            duration,
            dt,
            disturbance=force,
            disturbance_index=np.tile(np.arange(B), 2),  # a cell's two members: one sea
            params={"m1": np.array([p.m1 for p in plants] * 2)},
            groups=np.repeat([0, 1], B),
            observers=observers,
            record=record,
            spill=folder if spilling else None,
        )
        wall = (time.perf_counter() - t0) / (2 * B)
        memo = _Memo()
        out: list[cbfkit.Report | None] = []
        for j, c in enumerate(cells):
            served = {"nominal": batch.member(j), "cbf": batch.member(B + j)}
            options = {k: v for k, v in c.items() if k != "m1_error"}
            checks = observer.checks(j) if observer is not None else None
            try:
                report = _replay(
                    served,
                    flt,
                    (pc, first["solver"], kwargs),
                    plants[j],
                    wall,
                    options,
                    checks,
                    memo,
                    seas[j],
                )
            except _Mismatch:
                report = None
            out.append(None if report is None else keep(report))
            seas[j] = None
            del served, report  # a cell's trajectories go once its metrics are out
        batch.close()
    return out


def _replay(
    served: dict[str, cbfkit.Trajectory],
    flt: cbfkit.SafetyFilter,
    built: tuple[Any, str, dict[str, Any]],
    plant_params: Any,
    wall: float,
    options: Mapping[str, Any],
    observed: _CellChecks | None = None,
    memo: _Memo | None = None,
    sea: Any = None,
) -> cbfkit.Report:
    """``bolt.run(**options)`` (plant ``plant_params``) with its simulations served from the
    batch: the run's own code computes every metric, so they are its metrics by construction.

    While it runs, ``waves.irregular_sea`` returns ``sea`` (when given) for the arguments it
    was made with, ``bolt.safety_filter`` the batch's filter for the arguments it was built
    with, and ``cbfkit.simulate`` the member that the batch simulated for the same plant,
    controller, start, duration and disturbance record (and, for the Kalman loop, sensors,
    estimator and margin as the batch had them: ``observed``); any other call raises
    :class:`_Mismatch` (the cell then runs for real). With ``memo``, the builders of the
    plant, the Kalman filter, the linearisation and the robust margin return the object they
    built for the same arguments in an earlier cell of the group (the objects are only built
    here, never stepped: the simulations are served). A worker runs one task at a time in one
    thread, so the names are swapped for that call only.
    """
    from dataclasses import replace

    from cbfkit.estimation import RobustMargin

    from . import bolt

    pc, solver0, kwargs = built

    def irregular_sea(state: Any, duration: float, dt: float, **kw: Any) -> Any:
        if (state, duration, dt, kw) != (
            sea.sea,
            sea.duration,
            sea.dt,
            {"seed": sea.seed, "k1": plant_params.k1},
        ):
            raise _Mismatch(f"irregular_sea({state}, {duration}, {dt}, {kw})")
        return sea

    def safety_filter(params: Any, solver: str = "auto", **kw: Any) -> Any:
        # the controller's parameters: the batch's, with the plant's m1 (added-mass cells)
        if replace(pc, m1=params.m1) != params or solver != solver0 or kw != kwargs:
            raise _Mismatch(f"safety_filter({params}, {solver!r}, {kw})")
        return flt

    def simulate(plant: Any, controller: Any, x0: Any, t_final: float, dt: float, **kw: Any):
        name = "cbf" if controller is flt else "nominal"
        tr = served[name]
        loop: dict[str, Any] = {
            k: kw.pop(k) for k in ("measurement", "estimator", "margin") if k in kw
        }
        same = (
            set(kw) <= {"disturbance"}
            and (name == "cbf" or not isinstance(controller, cbfkit.SafetyFilter))
            and all(getattr(plant_params, str(k)) == v for k, v in plant.params.items())
            and np.array_equal(np.asarray(x0, dtype=float), tr.x[0])
            and round(t_final / dt) == tr.u.shape[0]
            and dt == tr.dt
            and np.array_equal(np.asarray(kw.get("disturbance"))[: tr.w.shape[0]], tr.w[:, 0])
            and (name == "cbf" or not loop)
            and (not loop if observed is None or name == "nominal" else observed.serve(loop))
        )
        if not same:
            raise _Mismatch(f"simulate(..., {controller!r}, ...) is not a member of the batch")
        return tr

    swaps: list[tuple[Any, str, Any]] = [
        (bolt, "safety_filter", safety_filter),
        (cbfkit, "simulate", simulate),
    ]
    if sea is not None:
        swaps.append((waves, "irregular_sea", irregular_sea))
    if memo is not None:  # the builders of the loop's parts, each built once per group
        swaps += [
            (bolt, name, memo.wrap(name, getattr(bolt, name)))
            for name in ("plant", "kalman_estimator", "linearisation")
        ]
        real = RobustMargin.for_filter
        swaps.append((RobustMargin, "for_filter", staticmethod(memo.wrap("for_filter", real))))
    saved = [(obj, name, obj.__dict__[name]) for obj, name, _ in swaps]
    for obj, name, value in swaps:
        setattr(obj, name, value)
    try:
        report = bolt.run(**options, params=plant_params)
    finally:
        for obj, name, value in saved:
            setattr(obj, name, value)
    if "wall_time_s" in report.metrics.get("cbf", {}):  # the batch's time per member
        report.metrics["cbf"]["wall_time_s"] = wall
    return report


# --- the Kalman loop, batched ------------------------------------------------------------------


def _noise_block(sensors: Any) -> np.ndarray:
    """The next block of ``sensors``' noise, as :meth:`bolt.Sensors._draw` draws it (one
    generator call per block), so that a batched cell sees the single run's stream."""
    return sensors._rng.standard_normal((sensors._BLOCK, 4)) * sensors._sigma


class _Sensors:
    """The cells' :class:`bolt.Sensors`, vectorised: ``(t, X (b, 4), W (b, 1)) -> Y (b, 4)``
    with the arithmetic of ``Sensors.__call__`` and each cell's own noise stream."""

    def __init__(self, sensors: Sequence[Any]) -> None:
        self.sensors = list(sensors)
        ps = [s.params for s in sensors]
        self.k2, self.d1, self.k1, self.m1 = (
            np.array([getattr(p, name) for p in ps]) for name in ("k2", "d1", "k1", "m1")
        )
        self.block_size = int(sensors[0]._BLOCK)
        self._block = np.zeros((0, len(sensors), 4))
        self._i = 0

    def __call__(self, t: float, X: np.ndarray, W: np.ndarray) -> np.ndarray:
        if self._i >= len(self._block):  # every cell's next block, as its single run draws it
            self._block = np.stack([_noise_block(s) for s in self.sensors], axis=1)
            self._i = 0
        noise = self._block[self._i]
        self._i += 1
        x1, x2, x3, x4 = X[:, 0], X[:, 1], X[:, 2], X[:, 3]
        F_m = np.maximum(self.k2 * (x1 - x2), 0.0)
        a1 = (W[:, 0] - self.d1 * x3 - self.k1 * x1 - F_m) / self.m1
        Y = np.empty((len(F_m), 4))
        Y[:, 0], Y[:, 1], Y[:, 2], Y[:, 3] = x2, x4, F_m, a1
        Y += noise
        return Y


def _matrices(kf: Any) -> dict[str, np.ndarray]:
    """A steady-state :class:`~cbfkit.estimation.KalmanFilter`'s step matrices (the arrays its
    ``correct`` and ``predict`` multiply by) and its corrected covariance of [x_hat; w_hat]."""
    zero = np.zeros
    return {
        "AdT": kf._AdT,
        "BdT": kf._BdT,
        "bd": kf._bd if kf._has_bd else zero(kf.nz),
        "CzT": kf._CzT,
        "DT": kf._DT if kf._has_D else zero(kf._DT.shape),
        "cy": kf._cy if kf._has_cy else zero(kf.ny),
        "KT": kf._KT,
        "HwT": np.ascontiguousarray(kf._Hw.T),
        "cov": kf._cov_corr,
    }


class _Kalman:
    """Steady-state Kalman filters of b members, one step for all: ``correct(Y)``,
    ``predict(U)``, ``x_hat``, ``w_hat``, ``covariance`` with one row per member. The matrices
    of member i are those of ``filters[i]`` (stacked; one product per member, in the order of
    :class:`~cbfkit.estimation.KalmanFilter`'s step), and :meth:`load` replaces them (a new
    model after an adapted stiffness)."""

    def __init__(self, filters: Sequence[Any]) -> None:
        kf = filters[0]
        self.n, self.q, self.dt = kf.n, kf.q, kf.dt
        self.z = np.stack([f.z for f in filters])
        mats = [_matrices(f) for f in filters]
        self.m = {k: np.stack([mt[k] for mt in mats]) for k in mats[0]}
        self.has_bd = bool(np.any(self.m["bd"]))
        self.has_D = bool(np.any(self.m["DT"]))
        self.has_cy = bool(np.any(self.m["cy"]))
        self._u = np.zeros((len(filters), self.m["BdT"].shape[1]))

    def load(self, i: int, kf: Any) -> None:
        """Member ``i`` takes the matrices of ``kf`` (same sizes), keeping its estimate."""
        for k, v in _matrices(kf).items():
            self.m[k][i] = v
        self.has_bd = self.has_bd or bool(np.any(self.m["bd"][i]))
        self.has_D = self.has_D or bool(np.any(self.m["DT"][i]))
        self.has_cy = self.has_cy or bool(np.any(self.m["cy"][i]))

    @staticmethod
    def _mul(v: np.ndarray, M: np.ndarray) -> np.ndarray:
        """Row i of ``v`` times ``M[i]`` (or ``M``): one vector-matrix product per member,
        the arithmetic of the single filter's ``z @ M``."""
        return np.matmul(v[:, None, :], M)[:, 0, :]

    def correct(self, Y: np.ndarray) -> None:
        r = Y - self._mul(self.z, self.m["CzT"])
        if self.has_D:
            r -= self._mul(self._u, self.m["DT"])
        if self.has_cy:
            r -= self.m["cy"]
        self.z = self.z + self._mul(r, self.m["KT"])

    def predict(self, U: np.ndarray) -> None:
        self._u = U
        z = self._mul(self.z, self.m["AdT"])
        z += self._mul(U, self.m["BdT"])
        if self.has_bd:
            z += self.m["bd"]
        self.z = z

    @property
    def x_hat(self) -> np.ndarray:
        return self.z[:, : self.n].copy()

    @property
    def w_hat(self) -> np.ndarray:
        return self._mul(self.z[:, self.n :], self.m["HwT"])

    @property
    def covariance(self) -> np.ndarray:
        return self.m["cov"]


def _dot(S: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``S @ M.T`` for a batch of rows ``S`` (b, k), each output summed term by term from left
    to right as the single filters' generated float kernels do (``Kernel.dot``: bitwise the
    same sums; the band-pass filters of the stiffness regression amplify rounding)."""
    out = S[:, :1] * M[:, 0]
    for j in range(1, M.shape[1]):
        out = out + S[:, j : j + 1] * M[:, j]
    return out


class _Stiffness:
    """b :class:`bolt.StiffnessEstimator` at once (the same band-pass filters, one recursive
    least squares and one running residual per member), updated as
    ``StiffnessEstimator.update`` does; :attr:`k2` and :attr:`std` are each member's posterior
    (design prior and regression weighted by their precision)."""

    def __init__(self, estimators: Sequence[Any]) -> None:
        from cbfkit.estimation import RecursiveLeastSquares

        e = estimators[0]
        self.Ad, self.Bd, self.C = e._Ad, e._Bd, e._C
        self.settle, self.decimate = e._settle, e.decimate
        self.rls = RecursiveLeastSquares(
            np.stack([s._rls.theta for s in estimators]), forgetting=e._rls.forgetting
        )
        self.rls.P = np.stack([s._rls.P for s in estimators])
        self.s = np.zeros((len(estimators), self.Ad.shape[0]))
        self.s2 = np.full(len(estimators), np.nan)  # running mean square residual [N^2]
        self.indep = e._indep
        self.k2_0 = np.array([s.k2_0 for s in estimators])
        self.std_prior = np.array([s.std_prior for s in estimators])
        self.count = 0
        self._posterior()

    def _posterior(self) -> None:
        """Each member's ``(k2, std)`` as ``StiffnessEstimator._posterior`` computes them."""
        i0 = 1.0 / self.std_prior**2
        if self.rls.samples < 2:
            i1 = np.zeros_like(i0)
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                i1 = np.where(self.s2 > 0.0, self.indep / (self.rls.P[:, 0, 0] * self.s2), 0.0)
        self.k2 = (i0 * self.k2_0 + i1 * self.rls.theta[:, 0]) / (i0 + i1)
        self.std = 1.0 / np.sqrt(i0 + i1)

    def update(self, Y: np.ndarray) -> None:
        V = np.ascontiguousarray(Y[:, [2, 0, 3]])  # (F_m, x2, a1), the single update's order
        if self.count == 0:  # each starts at rest on its first sample
            eye = np.eye(self.Ad.shape[0])
            self.s = np.stack([np.linalg.solve(eye - self.Ad, self.Bd @ v) for v in V])
        self.s = _dot(self.s, self.Ad) + _dot(V, self.Bd)
        self.count += 1
        if self.count >= self.settle and self.count % self.decimate == 0:
            F = _dot(self.s, self.C)
            phi = F[:, 2] - F[:, 1]
            e = F[:, 0] - phi * self.rls.theta[:, 0]  # the a-priori residual
            lam = self.rls.forgetting
            self.s2 = np.where(np.isnan(self.s2), e * e, lam * self.s2 + (1.0 - lam) * e * e)
            self.rls.update(phi[:, None], F[:, 0])
            self._posterior()


class _Adaptive:
    """b :class:`bolt.AdaptiveStiffness` at once: the Kalman filters and the stiffness
    estimates of the members, and every ``update_every`` (the same rules: the clipping, the
    step limit, the move only beyond the estimate's std) each member's k2 std sent to its
    margin and, when its k2 moves, the new k2 pushed to its Kalman model (the estimate moved
    as ``keep`` says), its margin and its rows (``filter_params``)."""

    def __init__(
        self,
        kalman: _Kalman,
        stiffness: _Stiffness,
        template: Any,
        scratch: Sequence[Any],
        margins: _UncertainMargins,
    ) -> None:
        from . import bolt

        self.kalman, self.stiffness, self.margins = kalman, stiffness, margins
        self.scratch = list(scratch)  # per member, a KalmanFilter to compute new models with
        self.lin = template.lin
        self.every, self.tol, self.max_step = template._every, template._tol, template._max_step
        self.keep = template.keep
        self.design = template._k2_design
        self.k = 0
        b = len(scratch)
        self.k2 = np.full(b, float(template.k2))
        self.std = stiffness.std.copy()
        self.history: list[list[tuple[float, float, float]]] = [
            [(0.0, float(self.k2[i]), float(self.std[i]))] for i in range(b)
        ]
        self.margins.set_std(self.std)
        self.filter_params = {str(bolt.symbols.k2): self.k2}
        self.n, self.q = kalman.n, kalman.q

    def correct(self, Y: np.ndarray) -> None:
        self.kalman.correct(Y)
        self.stiffness.update(Y)
        self.k += 1
        if self.k % self.every == 0:
            self._adapt()

    def _adapt(self) -> None:
        """``AdaptiveStiffness._adapt`` for each member, on its floats."""
        est, sd = self.stiffness.k2.tolist(), self.stiffness.std.tolist()
        lo, hi = 0.5 * self.design, 2.0 * self.design
        changed = False
        for i in range(len(self.k2)):
            k2, std = est[i], sd[i]
            if not (math.isfinite(k2) and math.isfinite(std)):
                continue
            k2 = min(max(k2, lo), hi)
            used = float(self.k2[i])
            step = self.max_step * used
            k2_used = used + min(max(k2 - used, -step), step)
            moved = abs(k2_used - used) > max(self.tol * used, std)
            if moved:
                self._push(i, k2_used)
            std = math.hypot(std, k2 - float(self.k2[i]))
            if std != self.std[i]:
                self.std[i] = std
                changed = True
            if moved or std != self.history[i][-1][2]:
                self.history[i].append((self.k * self.kalman.dt, float(self.k2[i]), std))
        if changed:
            self.margins.set_std(self.std)

    def _push(self, i: int, k2: float) -> None:
        """Member ``i``'s new k2: its Kalman model (``KalmanFilter.set_model`` of its scratch
        filter, started from the member's estimate), its margin and its rows."""
        from . import bolt

        kf = self.scratch[i]
        kf._z, kf._u = self.kalman.z[i].copy(), self.kalman._u[i].copy()
        kf._zl = kf._ul = kf._pending = None
        kf._corrected = True  # the update comes after the correct of the step
        self.lin.update_params({bolt.symbols.k2: k2})
        kf.set_model(self.lin.at(np.zeros(4)), keep=self.keep)
        self.kalman.load(i, kf)
        self.kalman.z[i] = kf._z
        self.k2[i] = k2
        self.margins.update(i, k2, self.kalman.m["cov"][i])

    def predict(self, U: np.ndarray) -> None:
        self.kalman.predict(U)

    @property
    def x_hat(self) -> np.ndarray:
        return self.kalman.x_hat

    @property
    def w_hat(self) -> np.ndarray:
        return self.kalman.w_hat

    @property
    def covariance(self) -> np.ndarray:
        return self.kalman.covariance


class _Margins:
    """Each member's robust margin: its :class:`~cbfkit.estimation.RobustMargin` at its
    covariance. The Bolt's rows are linear, so a margin depends on the parameters and the
    covariance only (``RobustMargin.constant``): one (b, nb) array, rows replaced on update."""

    def __init__(self, margin: Any, covariances: np.ndarray) -> None:
        if not margin.constant:
            raise cbfkit.ParameterError(
                "the batched Kalman loop needs constant row gradients (linear rows)."
            )
        self.margin = margin
        self.values = np.stack([self._at(c) for c in covariances])

    def _at(self, cov: np.ndarray) -> np.ndarray:
        z = np.zeros
        return np.asarray(self.margin(z(4), z(1), z(1), cov), dtype=float).copy()

    def __call__(self, X_hat: Any, U_prev: Any, W_hat: Any, covariance: Any) -> np.ndarray:
        return self.values


class _UncertainMargins:
    """Each member's :class:`~cbfkit.estimation.RobustMargin` declared ``uncertain=[k2]`` at
    its k2, its covariance and its k2 std: ``floor + kappa sqrt(v + (g sigma)^2)``, the state
    part ``v`` (constant gradients: linear rows) per member and model, the parameter gradients
    ``g`` at each member's estimate and k2 in one vectorised call per step (the expressions of
    the margin's own generated function)."""

    def __init__(self, margin: Any, covariances: np.ndarray, k2: float) -> None:
        from cbfkit import codegen
        from cbfkit.symbolic.lie import hocbf_row

        from . import bolt

        if not margin.constant or list(margin.uncertain) != [bolt.symbols.k2]:
            raise cbfkit.ParameterError(
                "the batched adaptive loop needs constant row gradients (linear rows) and a "
                f"margin uncertain in k2 only; got uncertain={list(margin.uncertain)}."
            )
        system = margin.system
        xs, us, ws = list(system.states), list(system.inputs), list(system.disturbances)
        pgrads = []
        for b in margin.barriers:  # the rows as RobustMargin differentiates them
            row = hocbf_row(system, b)
            r = row.Lf_psi + row.alpha_psi
            r += sum((row.Lg_psi[j] * us[j] for j in range(len(us))), sp.Integer(0))
            r += sum((row.Le_psi[j] * ws[j] for j in range(len(ws))), sp.Integer(0))
            pgrads.append(r.diff(bolt.symbols.k2))
        self.params = tuple(margin._params)
        self._g = codegen.compile_batch(pgrads, [xs + us + ws + list(self.params)], batch=0)
        self.margin, self.kappa, self.floor = margin, margin.kappa, margin.floor
        b = len(covariances)
        values = [system.params[s] for s in self.params]
        self.P = np.tile(np.array(values, dtype=float)[:, None], (1, b))
        self.k2_row = self.params.index(bolt.symbols.k2)
        self.margin.update_params({bolt.symbols.k2: k2})
        self.v = np.stack([self._state_variance(c) for c in covariances])
        self.P[self.k2_row] = k2
        self.sd = np.zeros(b)

    def _state_variance(self, cov: np.ndarray) -> np.ndarray:
        G = self.margin._G  # at the margin's current k2
        return np.einsum("ij,jk,ik->i", G, np.asarray(cov, dtype=float), G)

    def set_std(self, std: np.ndarray) -> None:
        self.sd = np.asarray(std, dtype=float).copy()

    def update(self, i: int, k2: float, cov: np.ndarray) -> None:
        from . import bolt

        self.margin.update_params({bolt.symbols.k2: k2})
        self.v[i] = self._state_variance(cov)
        self.P[self.k2_row, i] = k2

    def __call__(self, X_hat: Any, U_prev: Any, W_hat: Any, covariance: Any) -> np.ndarray:
        args = np.concatenate([X_hat.T, np.asarray(U_prev, dtype=float).T, W_hat.T, self.P])
        g = self._g(args).T  # (b, nb)
        var = np.maximum(self.v + (g * self.sd[:, None]) ** 2, 0.0)
        return self.floor + self.kappa * np.sqrt(var)


class _CellChecks:
    """What the replay of one Kalman cell checks ``bolt.run``'s simulation against (sensors,
    estimator, margin as the batch had them), and the member's adapted history to hand back."""

    def __init__(
        self, levels: Any, gain: np.ndarray, kappa: float, history: Any, std: float = math.nan
    ) -> None:
        self.levels, self.gain, self.kappa, self.history = levels, gain, kappa, history
        self.std = std

    def serve(self, loop: Mapping[str, Any]) -> bool:
        """True if ``loop`` (``simulate``'s measurement, estimator and margin) is the batch's;
        then an adaptive estimator gets the member's history and final k2 std."""
        from cbfkit.estimation import KalmanFilter, RobustMargin

        from . import bolt

        if set(loop) != {"measurement", "estimator", "margin"}:
            return False
        measurement, estimator, margin = loop["measurement"], loop["estimator"], loop["margin"]
        kf = estimator.kalman if isinstance(estimator, bolt.AdaptiveStiffness) else estimator
        ok = (
            isinstance(measurement, bolt.Sensors)
            and measurement.noise == self.levels
            and isinstance(kf, KalmanFilter)
            and np.array_equal(kf.gain, self.gain)
            and isinstance(margin, RobustMargin)
            and margin.kappa == self.kappa
            and isinstance(estimator, bolt.AdaptiveStiffness) == (self.history is not None)
            # adapting, the margin also covers the k2 std (and only then)
            and list(margin.uncertain) == ([bolt.symbols.k2] if self.history is not None else [])
        )
        if ok and self.history is not None:
            estimator.history = list(self.history)  # what the adapted run recorded
            estimator.std = self.std
        return ok


class _KalmanObserver:
    """The Kalman loop of a group of cells: sensors, estimators, margins (and adaptation), as
    ``bolt.closed_loop`` builds them for each cell."""

    def __init__(
        self,
        cells: Sequence[Mapping[str, Any]],
        plants: Sequence[Any],
        pc: Any,
        flt: cbfkit.SafetyFilter,
        dt: float,
    ) -> None:
        from cbfkit.estimation import RobustMargin

        from . import bolt

        first = cells[0]
        self.levels = bolt.SensorNoise().scaled(first["noise"])
        self.kappa = float(first["kappa"])
        built: dict[tuple[float, float], Any] = {}  # one estimator per design sea
        filters = []
        for c in cells:
            key = (c["hs"], c["tp"])
            if key not in built:
                built[key] = bolt.kalman_estimator(pc, dt, self.levels, c["hs"], c["tp"])
            filters.append(built[key])
        self.gains = [f.gain.copy() for f in filters]
        self.sensors = _Sensors(
            [
                bolt.Sensors(p, self.levels, seed=c["seed"])
                for p, c in zip(plants, cells, strict=True)
            ]
        )
        self.kalman = _Kalman(filters)
        self.margins: _Margins | _UncertainMargins
        self.estimator: Any = self.kalman
        self.adaptive: _Adaptive | None = None
        if not first["adapt_k2"]:
            margin = RobustMargin.for_filter(flt, self.kappa)
            self.margins = _Margins(margin, self.kalman.m["cov"])
        else:  # the margin also covers the k2 estimate's std, as bolt.closed_loop's
            margin = RobustMargin.for_filter(flt, self.kappa, uncertain=[bolt.symbols.k2])
            self.margins = _UncertainMargins(margin, self.kalman.m["cov"], pc.k2)
            lin = bolt.linearisation(pc)
            # the cells' estimators start alike (the controller's k2): one, read by _Stiffness
            stiff = [bolt.StiffnessEstimator(pc.k2, dt)] * len(cells)
            template = bolt.AdaptiveStiffness(filters[0], lin, stiff[0])
            scratch = [bolt.kalman_estimator(pc, dt, self.levels, c["hs"], c["tp"]) for c in cells]
            self.adaptive = _Adaptive(
                self.kalman, _Stiffness(stiff), template, scratch, self.margins
            )
            self.estimator = self.adaptive

    def batch_observer(self) -> Any:
        from cbfkit.sim.batch import BatchObserver

        return BatchObserver(self.sensors, self.estimator, self.margins)

    def checks(self, j: int) -> _CellChecks:
        if self.adaptive is None:
            return _CellChecks(self.levels, self.gains[j], self.kappa, None)
        a = self.adaptive
        return _CellChecks(self.levels, self.gains[j], self.kappa, a.history[j], float(a.std[j]))


# --- the added-mass robustness scenario -----------------------------------------------------


def _added_mass_run(m1_error: float = 0.0, **options: Any) -> cbfkit.Report:
    """One cell of :data:`added_mass`: the Bolt loop with the plant's m1 = (1 + m1_error) x
    Table 1's, the controller's unchanged."""
    from . import bolt

    if not (np.isfinite(m1_error) and m1_error > -1.0):
        raise cbfkit.ParameterError(
            f"m1_error must be a finite number > -1 (the plant's m1 is (1 + E) times Table 1's); "
            f"got {m1_error!r}."
        )
    cell = {**bolt.scenario.defaults(), **options, "m1_error": m1_error}
    if cell["estimator"] not in _ESTIMATORS:
        raise cbfkit.ParameterError(
            f"the added-mass scenario runs the CBF loops {sorted(_ESTIMATORS)}; got estimator="
            f"{cell['estimator']!r} (the Kalman loop's estimator takes its m1 from the plant here)."
        )
    if cell["solver"] not in _EXACT_SOLVERS or cell["adapt_k2"]:
        raise cbfkit.ParameterError(
            f"the added-mass scenario needs solver in {sorted(_EXACT_SOLVERS)} and no adapt_k2; "
            f"got solver={cell['solver']!r}, adapt_k2={cell['adapt_k2']!r}."
        )
    report = _run_group([cell], keep=lambda r: r)[0]
    if report is None:  # bolt.run asked for a simulation this loop does not make
        raise cbfkit.ParameterError(
            f"the added-mass loop cannot reproduce bolt.run with options {cell}; run it "
            "without m1_error."
        )
    return report


def _added_mass_scenario() -> cbfkit.Scenario:
    from . import bolt

    options = [
        o if o.name != "estimator" else cbfkit.Option(
            "estimator", "quasi-static", o.help, choices=tuple(sorted(_ESTIMATORS))
        )
        for o in bolt.scenario.options
    ]  # fmt: skip
    options.append(
        cbfkit.Option("m1_error", 0.0, "the plant's m1 (added mass) is (1 + E) times Table 1's [-]")
    )
    return cbfkit.Scenario(
        name="bolt-added-mass",
        description="Bolt with an added-mass error: the plant's m1 off, the controller's not",
        run=_added_mass_run,
        options=tuple(options),
        min_duration=bolt.scenario.min_duration,
        min_duration_reason=bolt.scenario.min_duration_reason,
        run_batch=BoltBatch(extra=("m1_error",), estimators=_ESTIMATORS),
    )


_LAZY: dict[str, cbfkit.Scenario] = {}


def __getattr__(name: str) -> Any:
    # ``added_mass`` is built on first use: bolt imports this module while it defines the
    # scenario this one extends
    if name == "added_mass":
        if name not in _LAZY:
            _LAZY[name] = _added_mass_scenario()
        return _LAZY[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
