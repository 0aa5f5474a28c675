"""A discrete Kalman filter for linear(ised) plants, with an augmented disturbance model.

The plant's state is augmented with the state ``xi`` of a stochastic disturbance model
(:mod:`cbfkit.estimation.disturbance_models`), whose output is ``w = H xi``::

    z = [x; xi],   z' = [[A, E H], [0, F]] z + [B; 0] u + [c; 0] + noise
    y = [C, De H] z + D u + c_y + v,            cov(v) = R

discretised exactly at the control period (:func:`cbfkit.estimation.linear.discretise`). Each
step is the textbook pair (Kalman 1960; e.g. Simon, *Optimal State Estimation*, 2006, ch. 5)::

    correct:  K = P C^T (C P C^T + R)^-1,  z += K (y - C z - D u - c_y),
              P = (I - K C) P (I - K C)^T + K R K^T          (Joseph form, stays symmetric)
    predict:  z = Ad z + Bd u + bd,  P = Ad P Ad^T + Qd

With ``steady_state=True`` (the default) ``P`` is the stabilising solution of the filtering
Riccati equation (``scipy.linalg.solve_discrete_are``) and ``K`` is constant, so a step is two
matrix-vector products; with ``steady_state=False`` ``P`` and ``K`` evolve from ``P0``.

**Batches**: with ``batch=B`` the filter runs B independent copies at once (the same model; one
estimate, and with a time-varying gain one covariance, per copy): ``u`` and ``y`` then have a
leading dimension B and every product is a matmul on the last axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg

from ..errors import DimensionError, ParameterError
from .disturbance_models import GaussMarkov, Oscillator, RandomWalk
from .floats import Kernel
from .linear import LinearModel, discretise

__all__ = ["KalmanFilter"]

_MODELS = (RandomWalk, GaussMarkov, Oscillator)


def _matrix(value: Any, size: int, what: str) -> np.ndarray:
    """A (size, size) symmetric positive semidefinite matrix (a matrix, a diagonal, a number)."""
    v = np.asarray(value, dtype=float)
    if v.ndim == 0:
        v = np.eye(size) * float(v)
    elif v.ndim == 1 and v.shape == (size,):
        v = np.diag(v)
    if v.shape != (size, size) or not np.all(np.isfinite(v)):
        raise DimensionError(
            f"{what} must be a finite ({size}, {size}) matrix, {size} diagonal entries or one "
            f"number; got shape {np.shape(value)}."
        )
    if not np.allclose(v, v.T, rtol=1e-10, atol=0.0) or np.linalg.eigvalsh(
        0.5 * (v + v.T)
    ).min() < -1e-12 * max(1.0, float(np.abs(v).max())):
        raise ParameterError(f"{what} must be symmetric positive semidefinite; got {v.tolist()}.")
    return 0.5 * (v + v.T)


class KalmanFilter:
    """Kalman filter of a :class:`~cbfkit.estimation.linear.LinearModel` plus disturbance model.

    Args:
        model: The continuous-time model (e.g. from :class:`~cbfkit.estimation.Linearisation`).
        dt: Control (sampling) period [s].
        R: Measurement noise covariance, (ny, ny), ny variances, or one variance [unit of y^2].
        disturbance: One model per disturbance (a sequence of q), or one model for all q; None
            only when the model has no disturbance (q = 0).
        process_noise: Intensity ``Qc`` of white noise on the plant's state derivative
            (model error), (n, n), n entries or one number [unit of x^2 / s]; zero when None.
        x0: Initial state estimate, shape (n,) (or (batch, n)); zeros when None.
        P0: Initial covariance of ``z = [x; xi]``; the steady-state one when None (with
            ``steady_state=False``, required).
        steady_state: Use the constant (stationary) gain.
        batch: Run this many independent copies (None: one, without a batch dimension).

    Attributes:
        n, q, m, ny: Sizes of the state, disturbance, input and measurement.
        gain: The current gain K, shape (nz, ny) (or (batch, nz, ny) when time-varying).
    """

    def __init__(
        self,
        model: LinearModel,
        dt: float,
        R: Any,
        *,
        disturbance: Any = None,
        process_noise: Any = None,
        x0: Any = None,
        P0: Any = None,
        steady_state: bool = True,
        batch: int | None = None,
    ) -> None:
        if not isinstance(model, LinearModel):
            raise TypeError(f"model must be a LinearModel; got {type(model).__name__}.")
        if batch is not None and not (isinstance(batch, int) and batch >= 1):
            raise ParameterError(f"batch must be a positive integer or None; got {batch!r}.")
        self.n, self.m, self.q, self.ny = model.n, model.m, model.q, model.ny
        self.dt = float(dt)
        self.batch = batch
        self.steady_state = bool(steady_state)
        self._dist = self._check_disturbance(disturbance)
        self._R = _matrix(R, self.ny, "R")
        if self.steady_state and np.linalg.eigvalsh(self._R).min() <= 0.0:
            raise ParameterError(
                "R must be positive definite for the steady-state gain (every sensor has some "
                f"noise); got eigenvalues {np.linalg.eigvalsh(self._R).tolist()}."
            )
        self._Qx = (
            np.zeros((self.n, self.n))
            if process_noise is None
            else _matrix(process_noise, self.n, "process_noise")
        )
        self._set_model(model)
        lead = () if batch is None else (batch,)
        self._z = np.zeros((*lead, self.nz))
        if x0 is not None:
            x0 = np.asarray(x0, dtype=float)
            if x0.shape not in ((self.n,), (*lead, self.n)) or not np.all(np.isfinite(x0)):
                raise DimensionError(
                    f"x0 must be finite, shape ({self.n},)"
                    + (f" or ({batch}, {self.n})" if batch else "")
                    + f"; got shape {x0.shape}."
                )
            self._z[..., : self.n] = x0
        self._u = np.zeros((*lead, self.m))
        # the float path's copy of z and u (correct_floats / predict_floats): while set, it is
        # the estimate, and the arrays are refreshed from it before any array method
        self._zl: Any = None
        self._ul: Any = None
        self._pending: Any = None
        #: the float kernels apply: one copy, steady-state gain
        self._kernels = self.steady_state and batch is None
        if self.steady_state:
            self._P = self._P_pred
            if P0 is not None:
                raise ParameterError(
                    "P0 is not used with steady_state=True (the covariance is the stationary "
                    "one); pass steady_state=False to start from P0."
                )
        else:
            if P0 is None:
                raise ParameterError(
                    "steady_state=False needs P0, the initial covariance of [x; xi] "
                    f"({self.nz} x {self.nz}): how uncertain x0 is."
                )
            self._P = np.broadcast_to(_matrix(P0, self.nz, "P0"), (*lead, self.nz, self.nz)).copy()
        self._corrected = False

    # --- model -----------------------------------------------------------------------------

    def _check_disturbance(self, disturbance: Any) -> tuple[Any, ...]:
        q = self.q
        if q == 0:
            if disturbance is not None:
                raise ParameterError("the model has no disturbance (q = 0); pass disturbance=None.")
            return ()
        items = [disturbance] * q if isinstance(disturbance, _MODELS) else disturbance
        if not isinstance(items, Sequence) or len(items) != q:
            raise ParameterError(
                f"disturbance must be one model or {q} models (RandomWalk, GaussMarkov, "
                f"Oscillator); got {disturbance!r}."
            )
        for d in items:
            if not isinstance(d, _MODELS):
                raise ParameterError(
                    f"each disturbance model must be a RandomWalk, GaussMarkov or Oscillator; "
                    f"got {d!r}."
                )
        return tuple(items)

    def _set_model(self, model: LinearModel) -> None:
        n, m, _ny = self.n, self.m, self.ny
        blocks = [d.continuous() for d in self._dist]
        nxi = sum(F.shape[0] for F, *_ in blocks)
        nz = n + nxi
        Az, Bz, Qz = np.zeros((nz, nz)), np.zeros((nz, m + 1)), np.zeros((nz, nz))
        Hw = np.zeros((self.q, nxi))
        Az[:n, :n], Bz[:n, :m], Bz[:n, m] = model.A, model.B, model.c
        Qz[:n, :n] = self._Qx
        i = n
        for j, (F, G, H, Qc) in enumerate(blocks):
            d = F.shape[0]
            Az[i : i + d, i : i + d] = F
            Qz[i : i + d, i : i + d] = G @ Qc @ G.T
            Hw[j, i - n : i - n + d] = H[0]
            i += d
        Az[:n, n:] = model.E @ Hw
        Cz = np.hstack([model.C, model.De @ Hw])
        Ad, Bd, Qd = discretise(Az, Bz, Qz, self.dt)
        self.nz = nz
        self._Hw = Hw
        self._AdT = np.ascontiguousarray(Ad.T)
        self._BdT = np.ascontiguousarray(Bd[:, :m].T)
        self._bd = Bd[:, m].copy()
        self._Ad, self._Qd = Ad, Qd
        self._Cz, self._CzT = Cz, np.ascontiguousarray(Cz.T)
        self._DT = np.ascontiguousarray(model.D.T)
        self._cy = model.c_y.copy()
        # terms that are zero for a linear plant with output that ignores u are skipped
        self._has_D, self._has_cy = bool(np.any(model.D)), bool(np.any(model.c_y))
        self._has_bd = bool(np.any(self._bd))
        T = np.zeros((n + self.q, nz))
        T[:n, :n], T[n:, n:] = np.eye(n), Hw
        self._T = T
        self.model = model
        if self.steady_state:
            try:
                P = scipy.linalg.solve_discrete_are(Ad.T, Cz.T, Qd, self._R)
            except (ValueError, np.linalg.LinAlgError) as exc:
                raise ParameterError(
                    "no steady-state Kalman gain: the Riccati equation has no stabilising "
                    f"solution ({exc}). Fix: check that the measurements observe the state and "
                    "the disturbance (detectability), or use steady_state=False."
                ) from exc
            P = 0.5 * (P + P.T)
            S = Cz @ P @ Cz.T + self._R
            K = np.linalg.solve(S, Cz @ P).T
            IKC = np.eye(nz) - K @ Cz
            self._P_pred = P
            self._P_corr = IKC @ P @ IKC.T + K @ self._R @ K.T
            self._KT = np.ascontiguousarray(K.T)
            self.gain = K
            # read-only, one array per phase: a consumer may cache on its identity
            self._cov_pred = self._T @ P @ self._T.T
            self._cov_corr = self._T @ self._P_corr @ self._T.T
            self._cov_pred.flags.writeable = False
            self._cov_corr.flags.writeable = False
            if self.batch is None:
                self._float_kernels(Ad, Bd[:, :m], K)

    def _float_kernels(self, Ad: np.ndarray, Bd: np.ndarray, K: np.ndarray) -> None:
        """The steady-state step on plain floats (:mod:`cbfkit.estimation.floats`): the same
        operations as :meth:`correct` and :meth:`predict`, row by row, as three functions:
        ``correct(z, y, u)``, ``predict(z, u)`` and both in one call, ``predict_correct(z, u,
        y)`` (the predict of one step and the correct of the next, as the loop runs them)."""
        nz, ny, m = self.nz, self.ny, self.m
        z = [f"z{i}" for i in range(nz)]
        u = [f"u{i}" for i in range(m)]
        unpack = [f"{', '.join(z)}, = z", f"{', '.join(u)}, = u"]

        def predict_lines(kern: Kernel, out: list[str]) -> None:
            for j in range(nz):
                e = kern.dot(Ad[j], z)
                if np.any(Bd[j]):
                    e = f"{e} + {kern.dot(Bd[j], u)}"
                if self._has_bd:
                    e = f"({e}) + {kern.const(self._bd[j])}"
                kern.lines.append(f"{out[j]} = {e}")

        def correct_lines(kern: Kernel, zs: list[str]) -> None:
            kern.lines.append(f"{''.join(f'y{i}, ' for i in range(ny))}= y")
            for i in range(ny):
                r = f"y{i} - {kern.dot(self._Cz[i], zs)}"
                if self._has_D:
                    r = f"({r}) - {kern.dot(self.model.D[i], u)}"
                if self._has_cy:
                    r = f"({r}) - {kern.const(self._cy[i])}"
                kern.lines.append(f"r{i} = {r}")
            r_names = [f"r{i}" for i in range(ny)]
            kern.lines += [f"c{j} = {zs[j]} + {kern.dot(K[j], r_names)}" for j in range(nz)]
            c = [f"c{j}" for j in range(nz)]
            w = [kern.dot(self._Hw[j], c[self.n :]) for j in range(self.q)]
            kern.lines.append(f"return ({', '.join(c)},), ({''.join(v + ', ' for v in w)})")

        p = [f"p{j}" for j in range(nz)]
        kc = Kernel("kalman_correct", ["z", "y", "u"])
        kc.lines += unpack
        correct_lines(kc, z)
        kp = Kernel("kalman_predict", ["z", "u"])
        kp.lines += unpack
        predict_lines(kp, p)
        kp.lines.append(f"return ({''.join(f'{v}, ' for v in p)})")
        kb = Kernel("kalman_predict_correct", ["z", "u", "y"])
        kb.lines += unpack
        predict_lines(kb, p)
        correct_lines(kb, p)
        self._correct_fn, self._predict_fn = kc.build(), kp.build()
        self._predict_correct_fn = kb.build()

    def set_model(self, model: LinearModel, keep: str = "estimate") -> None:
        """Replace the plant model (same sizes); the steady-state gain is recomputed (e.g. after
        an adapted parameter).

        Args:
            model: The new model.
            keep: ``"estimate"``: the estimate ``z`` stays as it is. ``"outputs"``: ``z`` moves
                to the estimate closest to it in the covariance's metric whose predicted
                measurement under the new model equals that of ``z`` under the old one,
                ``z += P C'^T (C' P C'^T)^-1 (y_old - y_new)`` (a noise-free correction by the
                pseudo-measurement ``y_old``): what the sensors said is kept, so the filter
                does not mistake the model change for a jump of the state. With an adapted
                stiffness, e.g., the line stretch is rescaled so that the estimated line
                force is unchanged.
        """
        if (model.n, model.m, model.q, model.ny) != (self.n, self.m, self.q, self.ny):
            raise DimensionError(
                f"the new model has sizes (n, m, q, ny) = {(model.n, model.m, model.q, model.ny)}"
                f"; this filter's are {(self.n, self.m, self.q, self.ny)}."
            )
        if keep not in ("estimate", "outputs"):
            raise ParameterError(f"keep must be 'estimate' or 'outputs'; got {keep!r}.")
        self._arrays()  # a predict still pending runs under the old model
        y_old = self._predicted_outputs() if keep == "outputs" else None
        self._set_model(model)
        if self.steady_state:
            self._P = self._P_corr if self._corrected else self._P_pred
        if y_old is not None:
            C, P = self._Cz, self._P
            PCT = P @ C.T
            S = C @ PCT
            dy = y_old - self._predicted_outputs()
            if S.ndim == 2:  # one covariance (steady-state, or one copy)
                dz = np.linalg.lstsq(S, dy.T, rcond=None)[0].T @ PCT.T
            else:  # one per copy of a batch
                X = np.linalg.solve(S, dy[..., None])[..., 0]
                dz = np.einsum("bij,bj->bi", PCT, X)
            self._z = self._z + dz

    def _predicted_outputs(self) -> np.ndarray:
        """``C z + D u + c_y`` of the current model, shape (..., ny)."""
        y = self._z @ self._CzT + self._cy
        if self._has_D:
            y = y + self._u @ self._DT
        return y

    # --- the two steps ---------------------------------------------------------------------

    def _flush(self) -> None:
        """Run a predict that :meth:`predict_floats` left pending."""
        if self._pending is not None:
            self._zl = self._predict_fn(self._zl, self._pending)
            self._pending = None

    def _arrays(self) -> None:
        """Hand the estimate back from the float path to the arrays."""
        self._flush()
        if self._zl is not None:
            self._z = np.array(self._zl, dtype=float)
            self._u = np.array(self._ul, dtype=float)
            self._zl = self._ul = None

    def predict(self, u: Any) -> None:
        """Move the estimate to the next sample under the input ``u`` held over the period."""
        uv = np.asarray(u, dtype=float)
        if uv.shape != self._u.shape:
            raise DimensionError(f"u must have shape {self._u.shape}; got {uv.shape}.")
        if self.steady_state and self.batch is None:  # one arithmetic: the float kernels
            self.predict_floats(uv.tolist())
            return
        self._arrays()
        self._u = uv
        z = self._z @ self._AdT
        z += uv @ self._BdT
        if self._has_bd:
            z += self._bd
        self._z = z
        if self.steady_state:
            self._P = self._P_pred
        else:
            P = self._Ad @ self._P @ self._Ad.T + self._Qd
            self._P = 0.5 * (P + np.swapaxes(P, -1, -2))
        self._corrected = False

    def correct(self, y: Any) -> None:
        """Fuse the measurement ``y`` (ny,) (or (batch, ny)) taken at this sample."""
        yv = np.asarray(y, dtype=float)
        want = (*self._z.shape[:-1], self.ny)
        if yv.shape != want:
            raise DimensionError(f"y must have shape {want}; got {yv.shape}.")
        if self.steady_state and self.batch is None:  # one arithmetic: the float kernels
            self.correct_floats(yv.tolist())
            return
        self._arrays()
        r = yv - self._z @ self._CzT
        if self._has_D:
            r -= self._u @ self._DT
        if self._has_cy:
            r -= self._cy
        if self.steady_state:
            self._z = self._z + r @ self._KT
            self._P = self._P_corr
        else:
            P, C = self._P, self._Cz
            PCT = P @ self._CzT
            S = C @ PCT + self._R
            KT = np.linalg.solve(S, np.swapaxes(PCT, -1, -2))  # (..., ny, nz)
            K = np.swapaxes(KT, -1, -2)
            self._z = self._z + np.einsum("...i,...ij->...j", r, KT)
            IKC = np.eye(self.nz) - K @ C
            P = IKC @ P @ np.swapaxes(IKC, -1, -2) + K @ self._R @ KT
            self._P = 0.5 * (P + np.swapaxes(P, -1, -2))
            self.gain = K
        self._corrected = True

    # --- the two steps on plain floats (one copy, e.g. in cbfkit.simulate) -------------------

    def correct_floats(self, y: Sequence[float]) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """:meth:`correct` on ny plain floats; returns ``(x_hat, w_hat)`` as tuples of floats.

        With the steady-state gain and no batch it runs generated straight-line code (the same
        operations as :meth:`correct`, summed row by row; :mod:`cbfkit.estimation.floats`),
        else :meth:`correct` itself. The caller checks that ``y`` is finite.
        """
        if len(y) != self.ny:
            raise DimensionError(f"y must have {self.ny} entries; got {list(y)}.")
        if self._pending is not None:  # the last predict and this correct in one call
            z, w = self._predict_correct_fn(self._zl, self._pending, y)
            self._pending = None
        elif not self._kernels:
            self.correct(np.asarray(y, dtype=float))
            return tuple(self.x_hat.tolist()), tuple(self.w_hat.tolist())
        else:
            if self._zl is None:
                self._zl, self._ul = self._z.tolist(), self._u.tolist()
            z, w = self._correct_fn(self._zl, y, self._ul)
        self._zl = z
        self._P = self._P_corr
        self._corrected = True
        return z[: self.n], w

    def predict_floats(self, u: Sequence[float]) -> None:
        """:meth:`predict` under m plain floats (see :meth:`correct_floats`)."""
        if not self._kernels:
            self.predict(np.asarray(u, dtype=float))
            return
        if len(u) != self.m:
            raise DimensionError(f"u must have {self.m} entries; got {list(u)}.")
        if self._pending is not None:
            self._flush()
        elif self._zl is None:
            self._zl = self._z.tolist()
        # the predict runs with the next correct (predict_correct), or when the estimate is read
        self._pending = self._ul = list(u)
        self._P = self._P_pred
        self._corrected = False

    # --- estimates -------------------------------------------------------------------------

    @property
    def x_hat(self) -> np.ndarray:
        """State estimate, shape (n,) (or (batch, n))."""
        self._arrays()
        return self._z[..., : self.n].copy()

    @property
    def w_hat(self) -> np.ndarray:
        """Disturbance estimate, shape (q,) (or (batch, q))."""
        self._arrays()
        return self._z[..., self.n :] @ self._Hw.T

    @property
    def z(self) -> np.ndarray:
        """The full augmented estimate ``[x; xi]``, shape (nz,) (or (batch, nz))."""
        self._arrays()
        return self._z.copy()

    @property
    def covariance(self) -> np.ndarray:
        """Error covariance of ``[x_hat; w_hat]``, shape (n+q, n+q) (or (batch, ...) when the
        gain is time-varying). With the steady-state gain, one read-only array per phase."""
        if self.steady_state:
            return self._cov_corr if self._corrected else self._cov_pred
        return self._T @ self._P @ self._T.T

    @property
    def covariance_z(self) -> np.ndarray:
        """Error covariance of the augmented estimate ``z``, shape (nz, nz) (or batched)."""
        return self._P.copy()

    def __repr__(self) -> str:
        kind = "steady-state" if self.steady_state else "time-varying"
        b = f", batch={self.batch}" if self.batch else ""
        return (
            f"<KalmanFilter {kind}: n={self.n}, q={self.q}, m={self.m}, ny={self.ny}, "
            f"nz={self.nz}, dt={self.dt:g} s{b}>"
        )
