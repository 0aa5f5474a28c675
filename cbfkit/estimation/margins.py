"""Robust CBF margins for estimation error: tighten each barrier row by its uncertainty.

A safety filter fed estimates enforces its rows at ``(x_hat, w_hat)``; the plant is at the true
``(x, w)``. Row i of the HOCBF-QP is::

    r_i(x, u, w) = Lf psi_i(x) + Lg psi_i(x) u + Le psi_i(x) w + alpha(psi_i(x)) >= 0.

To first order in the estimation error ``e = [x - x_hat; w - w_hat]``::

    r_i(x, u, w) = r_i(x_hat, u, w_hat) + grad r_i . e + O(|e|^2),

where ``grad r_i`` is the gradient with respect to the states and the disturbances at
``(x_hat, u, w_hat)``. For an estimator whose error is zero-mean with covariance ``Sigma`` (a
Kalman filter's ``covariance``), ``grad r_i . e`` has standard deviation
``sigma_i = sqrt(grad r_i Sigma grad r_i^T)``. Enforcing::

    r_i(x_hat, u, w_hat) >= kappa sigma_i

therefore keeps the true row non-negative whenever the error along ``grad r_i`` is within
``kappa`` standard deviations: with Gaussian errors, with probability at least ``Phi(kappa)``
per step (0.977 at kappa = 2, 0.9987 at kappa = 3). This is the measurement-robust CBF of Dean,
Taylor, Cosner, Recht and Ames (2020, "Guaranteeing safety of learned perception modules via
measurement-robust control barrier functions", CoRL, arXiv:2010.16001), with the error bound
taken from the estimator's covariance instead of a fixed bound; with a bounded error ``|e_j| <=
eps_j`` the same row gives the worst case ``sum_j |d r_i / d e_j| eps_j`` (Jankovic 2018,
"Robust control barrier functions for constrained stabilization of nonlinear systems",
Automatica 96, doi:10.1016/j.automatica.2018.07.004).

What a margin means for the safe set: the row is the last derivative of the HOCBF chain, so a
constant margin ``mu`` on a relative-degree-r row with linear gains ``gamma_1 .. gamma_r`` keeps
``h`` above ``mu / (gamma_1 ... gamma_r)`` at steady state.

The gradients are derived symbolically once and compiled (:mod:`cbfkit.codegen`); ``u`` enters
through ``d(Lg psi)/dx u`` and is the input applied at the previous step (the gradient does not
depend on it when ``Lg psi`` is constant in the states).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import sympy as sp

from .. import codegen
from ..errors import DimensionError, ParameterError
from ..symbolic.barriers import Barrier
from ..symbolic.lie import hocbf_row
from ..symbolic.systems import ControlAffineSystem

__all__ = ["RobustMargin"]


class RobustMargin:
    """``kappa`` standard deviations of each barrier row under the estimator's covariance.

    Args:
        system: The filter's design model.
        barriers: The filter's barriers, in its order.
        kappa: Number of standard deviations [-] (>= 0; 0 turns the margin off).
        floor: A margin added to every row regardless of the covariance, shape (nb,) or one
            number, in each row's units (>= 0).
        uncertain: Parameters (symbols or names) whose value is itself uncertain (e.g. an
            adapted stiffness): their standard deviations, set at run time by
            :meth:`set_parameter_std`, add ``(d r_i / d theta_j)^2 sigma_j^2`` to each row's
            variance (independent of the state error), so the row is also kept under a
            parameter error of ``kappa`` standard deviations (to first order).

    Use :meth:`for_filter` to take the system, barriers and parameters of a
    :class:`~cbfkit.SafetyFilter`; pass the result of :meth:`__call__` as the filter's
    ``margin=`` (:func:`cbfkit.simulate` does it when given ``margin=``).
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        barriers: Sequence[Barrier],
        kappa: float = 2.0,
        floor: Any = 0.0,
        uncertain: Sequence[Any] = (),
    ) -> None:
        k = float(kappa)
        if not (k >= 0.0 and math.isfinite(k)):
            raise ParameterError(
                f"kappa must be a finite number >= 0 (standard deviations of the row); got "
                f"{kappa!r}."
            )
        self.kappa = k
        self.system = system
        self.barriers = tuple(barriers)
        self.nb = len(self.barriers)
        fl = np.broadcast_to(np.asarray(floor, dtype=float), (self.nb,)).copy()
        if not np.all(np.isfinite(fl) & (fl >= 0.0)):
            raise ParameterError(f"floor must be finite and >= 0; got {floor!r}.")
        self.floor = fl
        self._floor = fl.tolist()
        xs, us, ws = list(system.states), list(system.inputs), list(system.disturbances)
        self.n, self.q = len(xs), len(ws)
        self.uncertain = tuple(_parameter(system, p) for p in uncertain)
        grads: list[sp.Expr] = []
        pgrads: list[sp.Expr] = []
        for b in self.barriers:
            row = hocbf_row(system, b)
            r = row.Lf_psi + row.alpha_psi
            r += sum((row.Lg_psi[j] * us[j] for j in range(len(us))), sp.Integer(0))
            r += sum((row.Le_psi[j] * ws[j] for j in range(len(ws))), sp.Integer(0))
            grads += [sp.diff(r, v) for v in xs + ws]
            pgrads += [sp.diff(r, v) for v in self.uncertain]
        varying = set(xs) | set(us) | set(ws)
        #: True when every gradient depends on the parameters only (a linear row)
        self.constant = not any(g.free_symbols & varying for g in grads)
        self._params = tuple(system.params)
        self._fn = codegen.compile_scalar(
            grads, [xs, us, ws, self._params], name="row_gradients", constant=3
        )
        self._pfn: Any = (
            codegen.compile_scalar(
                pgrads, [xs, us, ws, self._params], name="row_parameter_gradients", constant=3
            )
            if self.uncertain
            else None
        )
        self._mfn: Any = self._margin_function(pgrads, [xs, us, ws]) if self.uncertain else None
        self._extra: Any = None  # the margin function's per-covariance, per-std inputs
        #: standard deviation of each uncertain parameter [its unit] (0 until set)
        self.parameter_std = [0.0] * len(self.uncertain)
        self.update_params({})

    def _margin_function(self, pgrads: list[sp.Expr], groups: list[list[sp.Symbol]]) -> Any:
        """``fn(x, u, w, p, extra) -> margins``: the parameter gradients and the margin
        ``floor_i + kappa sqrt(max(v_i + sum_j (g_ij sigma_j)^2, 0))`` in one generated call,
        ``extra = (v_0.., sigma_0.., floor_0.., kappa)`` (``v_i`` the state part)."""
        nb, npar = self.nb, len(self.uncertain)
        extra = [sp.Dummy(f"e{i}") for i in range(2 * nb + npar + 1)]

        def tail(outs: list[str], names: list[list[str]]) -> list[str]:
            e = names[4]
            v, sd, fl, kappa = e[:nb], e[nb : nb + npar], e[nb + npar : 2 * nb + npar], e[-1]
            lines = []
            for i in range(nb):
                terms = "".join(f" + ({outs[i * npar + j]} * {sd[j]}) ** 2" for j in range(npar))
                lines.append(f"_m{i} = {fl[i]} + {kappa} * math.sqrt(max({v[i]}{terms}, 0.0))")
            return [*lines, f"return ({''.join(f'_m{i}, ' for i in range(nb))})"]

        return codegen.compile_scalar(
            pgrads,
            [*groups, self._params, extra],
            name="row_parameter_margin",
            constant=3,
            tail=tail,
        )

    def set_parameter_std(self, std: Mapping[Any, float]) -> None:
        """The standard deviations of uncertain parameters (symbols or names) [their units].

        Raises:
            ParameterError: a parameter not declared ``uncertain``, or a negative or non-finite
                value.
        """
        for key, value in std.items():
            sym = _parameter(self.system, key)
            if sym not in self.uncertain:
                raise ParameterError(
                    f"{key!r} is not an uncertain parameter of this margin (declared: "
                    f"{[str(p) for p in self.uncertain]}). Fix: pass it in uncertain=."
                )
            v = float(value)
            if not (v >= 0.0 and math.isfinite(v)):
                raise ParameterError(
                    f"the standard deviation of {key} must be finite and >= 0; got {value!r}."
                )
            self.parameter_std[self.uncertain.index(sym)] = v
        self._extra = None

    @classmethod
    def for_filter(
        cls, flt: Any, kappa: float = 2.0, floor: Any = 0.0, uncertain: Sequence[Any] = ()
    ) -> RobustMargin:
        """The margin of a :class:`~cbfkit.SafetyFilter` (its system, barriers and parameters)."""
        return cls(flt.system, flt.barriers, kappa, floor, uncertain)

    def update_params(self, params: Mapping[Any, float]) -> None:
        """New parameter values (nothing re-derived), e.g. with the filter's ``update_params``."""
        if params:
            self.system = self.system.with_params(params)
        values = [self.system.params[s] for s in self._params]
        self._consts = self._fn.prepare(values)
        self._consts_p = self._pfn.prepare(values) if self._pfn is not None else None
        self._consts_m = self._mfn.prepare(values) if self._mfn is not None else None
        self._extra = None
        self._G: np.ndarray | None = None
        self._last: tuple[Any, np.ndarray] | None = None
        self._last_floats: tuple[float, ...] = ()
        self._state_var: tuple[Any, list[float]] | None = None
        if self.constant:
            zeros = ([0.0] * self.n, [0.0] * len(self.system.inputs), [0.0] * self.q)
            self._G = self._gradients(*zeros)

    def _gradients(self, x: Any, u: Any, w: Any) -> np.ndarray:
        v = self._fn(list(x), list(u), list(w), self._consts)
        return np.array(v, dtype=float).reshape(self.nb, self.n + self.q)

    def gradients(self, x: Any, u: Any, w: Any) -> np.ndarray:
        """``d r_i / d [x; w]`` at ``(x, u, w)``, shape (nb, n + q) [row units per state unit]."""
        return self._G.copy() if self._G is not None else self._gradients(x, u, w)

    def std(self, x: Any, u: Any, w: Any, covariance: Any) -> np.ndarray:
        """The standard deviation of each row's estimate, ``sqrt(grad r_i Sigma grad r_i^T)``."""
        S = np.asarray(covariance, dtype=float)
        k = self.n + self.q
        if S.shape != (k, k):
            raise DimensionError(
                f"covariance must have shape ({k}, {k}) (the error of [x_hat; w_hat]); got "
                f"{S.shape}."
            )
        G = self._G if self._G is not None else self._gradients(x, u, w)
        var = np.einsum("ij,jk,ik->i", G, S, G)
        if any(self.parameter_std):
            var = var + self._parameter_variance(x, u, w)
        return np.sqrt(np.maximum(var, 0.0))

    def _parameter_variance(self, x: Any, u: Any, w: Any) -> np.ndarray:
        """``sum_j (d r_i / d theta_j)^2 sigma_j^2`` per row."""
        v = self._pfn(list(x), list(u), list(w), self._consts_p)
        Gp = np.array(v, dtype=float).reshape(self.nb, len(self.uncertain))
        return np.square(Gp * np.asarray(self.parameter_std)).sum(axis=1)

    def __call__(self, x: Any, u: Any, w: Any, covariance: Any) -> np.ndarray:
        """The margin ``floor + kappa * std``, shape (nb,), for the filter's ``margin=``.

        With constant gradients and the same covariance array as the previous call (a
        steady-state Kalman filter returns one read-only array), the previous margin is reused.
        """
        last = self._last
        uncertain = any(self.parameter_std)
        if last is not None and last[0] is covariance and not uncertain:
            return last[1]
        if uncertain and self._G is not None:  # one arithmetic with floats()
            xs, us, ws = (np.asarray(v, dtype=float).tolist() for v in (x, u, w))
            return np.array(self._uncertain_floats(xs, us, ws, covariance))
        out = self.floor + self.kappa * self.std(x, u, w, covariance)
        if self._G is not None and isinstance(covariance, np.ndarray) and not uncertain:
            if not covariance.flags.writeable:
                out.flags.writeable = False
                self._last = (covariance, out)
                self._last_floats = tuple(out.tolist())
        return out

    def floats(self, x: Any, u: Any, w: Any, covariance: Any) -> tuple[float, ...]:
        """:meth:`__call__` on sequences of plain floats, as a tuple (the float path of
        :func:`cbfkit.simulate`); a reused margin costs one identity test."""
        last = self._last
        if not any(self.parameter_std):
            if last is not None and last[0] is covariance:
                return self._last_floats
            return tuple(self(x, u, w, covariance).tolist())
        if self._G is None:
            return tuple(self(x, u, w, covariance).tolist())
        return self._uncertain_floats(x, u, w, covariance)

    def _uncertain_floats(self, x: Any, u: Any, w: Any, covariance: Any) -> tuple[float, ...]:
        """The margin with uncertain parameters and constant state gradients, on floats: the
        state part once per covariance array, the parameters' term per call."""
        G = self._G
        assert G is not None  # the callers check
        sv = self._state_var
        if sv is None or sv[0] is not covariance:
            S = np.asarray(covariance, dtype=float)
            k = self.n + self.q
            if S.shape != (k, k):
                raise DimensionError(
                    f"covariance must have shape ({k}, {k}) (the error of [x_hat; w_hat]); got "
                    f"{S.shape}."
                )
            var = np.einsum("ij,jk,ik->i", G, S, G).tolist()
            sv = self._state_var = (covariance, var)
            self._extra = None
        if self._extra is None:
            self._extra = (*sv[1], *self.parameter_std, *self._floor, self.kappa)
        return self._mfn(x, u, w, self._consts_m, self._extra)

    def __repr__(self) -> str:
        names = ", ".join(b.name for b in self.barriers)
        return f"<RobustMargin kappa={self.kappa:g} over [{names}]>"


def _parameter(system: ControlAffineSystem, key: Any) -> sp.Symbol:
    """The parameter symbol of ``system`` named by ``key`` (a symbol or its name)."""
    for sym in system.params:
        if sym == key or str(sym) == str(key):
            return sym
    raise ParameterError(
        f"{key!r} is not a parameter of {system.name!r} (its parameters: "
        f"{[str(p) for p in system.params]})."
    )
