"""The solver of a filter's QP, by name: an exact form or a QP backend behind the pipeline.

Every solver answers ``solve(k, A, c) -> QPResult`` on the filter's
:class:`~cbfkit.qp.problem.Layout`; which one a name means is decided by the registry
(:func:`cbfkit.qp.registry.resolve`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from . import registry
from .forms import ClosedFormSolver, IntervalSolver
from .pipeline import QPSolver
from .problem import Layout

__all__ = ["make_solver"]

Solver = IntervalSolver | ClosedFormSolver | QPSolver


def make_solver(
    name: str,
    layout: Layout,
    options: Mapping[str, Any] | None = None,
    time_limit: float | None = None,
) -> Solver:
    """The solver ``name`` for the QP ``layout``.

    Args:
        name: A name from :func:`cbfkit.solvers`, or ``"auto"``.
        layout: The filter's QP layout.
        options: Native settings of a QP backend (refused by the exact forms).
        time_limit: Per-step budget [s] of a QP backend, or None.

    Raises:
        SolverNotFound: unknown or uninstalled name, or an exact form that does not apply.
    """
    aux = bool(layout.na - layout.slack_cols.size)
    singular = bool(np.any(layout.weight <= 0.0))
    entry = registry.resolve(name, layout.m, layout.nr, layout.has_bounds, aux, singular)
    if entry.name == "interval":
        return IntervalSolver(layout)
    if entry.name == "closed_form":
        return ClosedFormSolver(layout)
    if name == "auto" and entry.definite:
        from .backends.goldfarb_idnani import HessianNotDefinite

        try:
            return QPSolver(entry.name, layout, options, time_limit)
        except HessianNotDefinite:  # too close to singular to factor: the next backend
            entry = registry.resolve(name, layout.m, layout.nr, layout.has_bounds, aux, True)
    return QPSolver(entry.name, layout, options, time_limit)
