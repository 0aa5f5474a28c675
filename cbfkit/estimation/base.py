"""The interface every state and disturbance estimator follows.

An estimator runs beside the plant at the control rate. At each step ``t_k`` the loop
(:func:`cbfkit.simulate`) hands it the sensors' measurement ``y_k`` (:meth:`Estimator.correct`),
reads its estimates ``x_hat``, ``w_hat`` and their joint covariance, computes the input ``u_k``
from them, and then hands it ``u_k`` (:meth:`Estimator.predict`), which moves the estimate on to
``t_{k+1}``. An estimator never sees the true state nor the true disturbance.

Any object with these members works (a structural protocol, no base class to inherit).

**The float path (optional).** An estimator may also offer ``correct_floats(y)``, returning
``(x_hat, w_hat)`` as tuples of floats, and ``predict_floats(u)``, taking a list of m floats: the
same arithmetic as ``correct`` / ``predict`` on plain Python floats. :func:`cbfkit.simulate` then
runs the step without arrays (with a filter that has a fused observed step,
:func:`cbfkit.filter.fastpath.observed_step`), as it does for a measurement function with a
``floats(t, x, w)`` method and a margin with a ``floats(x, u, w, covariance)`` method.
:class:`~cbfkit.estimation.KalmanFilter` and :class:`~cbfkit.estimation.RobustMargin` have them.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Estimator"]


@runtime_checkable
class Estimator(Protocol):
    """A discrete-time estimator of the state ``x`` and the disturbance ``w``.

    Attributes:
        n: Number of plant states.
        q: Number of disturbances (0 when it estimates none).
    """

    n: int
    q: int

    def predict(self, u: Any) -> None:
        """Propagate the estimate over one control period under the applied input ``u`` (m,)."""

    def correct(self, y: Any) -> None:
        """Fuse the measurement ``y`` taken at the current step."""

    @property
    def x_hat(self) -> np.ndarray:
        """The state estimate, shape (n,) (or (batch, n))."""

    @property
    def w_hat(self) -> np.ndarray:
        """The disturbance estimate, shape (q,) (or (batch, q))."""

    @property
    def covariance(self) -> np.ndarray:
        """Covariance of the error of ``[x_hat; w_hat]``, shape (n + q, n + q)."""
