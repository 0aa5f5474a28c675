"""Recursive least squares with exponential forgetting (e.g. Ljung, *System Identification*,
2nd ed., 1999, sec. 11.2).

For the linear regression ``y_k = phi_k^T theta + noise``, each sample updates::

    K = P phi / (lambda + phi^T P phi),   theta += K (y - phi^T theta),
    P = (P - K phi^T P) / lambda

which minimises ``sum_j lambda^(k-j) (y_j - phi_j^T theta)^2`` plus the prior's term. The
forgetting factor ``lambda`` in (0, 1] sets the memory: about ``1 / (1 - lambda)`` samples.
Works on a batch of independent regressions (a leading dimension on ``phi``, ``y``, ``theta``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..errors import DimensionError, ParameterError

__all__ = ["RecursiveLeastSquares"]


class RecursiveLeastSquares:
    """Online least squares of ``y = phi^T theta``.

    Args:
        theta0: Initial estimate, shape (p,) (or (batch, p)).
        P0: Initial covariance (a scaled inverse information), one number or (p, p).
        forgetting: ``lambda`` in (0, 1] (1: never forget).

    Attributes:
        theta: The estimate, shape (p,) (or (batch, p)).
        P: Its covariance (scaled by the noise variance), (p, p) (or (batch, p, p)).
        samples: Number of updates so far.
    """

    def __init__(self, theta0: Any, P0: Any = 1.0, forgetting: float = 1.0) -> None:
        th = np.array(theta0, dtype=float)
        if th.ndim not in (1, 2) or not np.all(np.isfinite(th)):
            raise DimensionError(
                f"theta0 must be finite, shape (p,) or (batch, p); got {theta0!r}."
            )
        lam = float(forgetting)
        if not (0.0 < lam <= 1.0) or not math.isfinite(lam):
            raise ParameterError(
                f"forgetting must be in (0, 1]; got {forgetting!r} (1 - forgetting is the weight "
                "lost per sample)."
            )
        p = th.shape[-1]
        P = np.asarray(P0, dtype=float)
        P = np.eye(p) * float(P) if P.ndim == 0 else P
        if P.shape != (p, p) or not np.all(np.isfinite(P)) or np.linalg.eigvalsh(P).min() <= 0:
            raise ParameterError(
                f"P0 must be positive definite, one number or ({p}, {p}); got {P0!r}."
            )
        self.theta = th
        self.P = np.broadcast_to(P, (*th.shape[:-1], p, p)).copy()
        self.forgetting = lam
        self.samples = 0

    def update(self, phi: Any, y: Any) -> np.ndarray:
        """One sample: regressor ``phi`` (p,) (or (batch, p)), output ``y`` (scalar or (batch,))."""
        ph = np.asarray(phi, dtype=float)
        yv = np.asarray(y, dtype=float)
        if ph.shape != self.theta.shape or yv.shape != self.theta.shape[:-1]:
            raise DimensionError(
                f"phi must have shape {self.theta.shape} and y shape {self.theta.shape[:-1]}; got "
                f"{ph.shape} and {yv.shape}."
            )
        Pphi = np.einsum("...ij,...j->...i", self.P, ph)
        denom = self.forgetting + np.einsum("...i,...i->...", ph, Pphi)
        K = Pphi / denom[..., None]
        err = yv - np.einsum("...i,...i->...", ph, self.theta)
        self.theta = self.theta + K * err[..., None]
        self.P = (self.P - K[..., :, None] * Pphi[..., None, :]) / self.forgetting
        self.samples += 1
        return self.theta

    def update_scalar(self, phi: float, y: float) -> float:
        """:meth:`update` of a one-parameter regression (p = 1, no batch) on plain floats (the
        same operations); returns theta."""
        if self.theta.shape != (1,):
            raise DimensionError(
                f"update_scalar is for one parameter without a batch; theta has shape "
                f"{self.theta.shape}. Fix: use update()."
            )
        phi, y = float(phi), float(y)
        th, P, lam = float(self.theta[0]), float(self.P[0, 0]), self.forgetting
        Pphi = P * phi
        K = Pphi / (lam + phi * Pphi)
        th = th + K * (y - phi * th)
        self.theta = np.array([th])
        self.P = np.array([[(P - K * Pphi) / lam]])
        self.samples += 1
        return th
