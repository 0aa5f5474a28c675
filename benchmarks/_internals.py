"""Every use of cbfkit's private internals by the benchmarks, in one place.

The suites measure through the public API (``cbfkit.SafetyFilter``, ``.solve``, ``.constraints``,
``cbfkit.solvers()``). A few measurements need what the public API does not show: which QP
backends have a native persistent path, a backend built on its own (to time it against the bare
native solver), the canonical QP a filter handed its backend, the compiled rows alone (the
floor of a step), the reference QP solver, and the HOCBF derivation timed apart from the
compilation. Those reach into ``cbfkit.qp`` and the filter's attributes, and only here: when
cbfkit's internals are renamed, this is the one file to update. Each function degrades to
"not measured" (``None`` or an empty list) rather than to a wrong figure when what it reads is
not there.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

EXACT = ("interval", "closed_form")
PSEUDO = ("auto",)


def qp_backends() -> list[str]:
    """The installed QP backends, in cbfkit's listing order (public: ``cbfkit.solvers()``)."""
    import cbfkit

    return [s for s in cbfkit.solvers() if s not in EXACT and s not in PSEUDO]


def native_backends() -> tuple[str, ...]:
    """The QP backends that have a native persistent path (the rest go through qpsolvers)."""
    from cbfkit.qp.backends import NATIVE

    return tuple(NATIVE)


def kind(name: str) -> str:
    """``"exact"``, ``"native"`` or ``"generic"`` for a solver name."""
    if name in EXACT:
        return "exact"
    return "native" if name in native_backends() else "generic"


def takes(name: str, H: np.ndarray) -> bool:
    """Whether the backend takes the Hessian ``H`` (a definite-only one refuses a singular H)."""
    from cbfkit.qp import registry

    return not (registry.info(name).definite and np.linalg.eigvalsh(H).min() <= 0.0)


def has_generic(name: str) -> bool:
    """Whether qpsolvers knows the name (cbfkit's own backends have no generic path)."""
    import qpsolvers

    return name in qpsolvers.available_solvers


def make_backend(name: str, H: np.ndarray, nc: int, generic: bool = False) -> Any:
    """A backend built on its own for the canonical QP (``solve(q, G, h, lb, ub)`` per QP)."""
    from cbfkit.qp.backends import make

    return make(name, H, nc, generic=generic)


def backend_options(backend: Any) -> Mapping[str, Any]:
    """The native settings a backend runs with (cbfkit's defaults merged with the user's)."""
    return dict(getattr(backend, "options", {}) or {})


def solution_z(out: Any) -> np.ndarray:
    """The canonical ``z`` of a backend's answer (or the answer itself, from a bare solver)."""
    return np.asarray(out.z if hasattr(out, "z") else out, dtype=float)


def solution_path(out: Any) -> str | None:
    """How a backend's answer was obtained (``"direct"``, ``"cold"``, ...), None if unknown."""
    return getattr(out, "path", None)


def canonical_H(flt: Any) -> np.ndarray | None:
    """The canonical QP's Hessian of a QP-backed filter, None for an exact form."""
    solver = getattr(flt, "_solver", None)
    backend = getattr(solver, "backend", None)
    return None if backend is None else np.array(backend.H)


def canonical_qp(flt: Any) -> tuple[np.ndarray, ...] | None:
    """Copies of ``(q, G, h, lb, ub)``: the canonical QP of the filter's last backend solve."""
    s: Any = getattr(flt, "_solver", None)
    canon = getattr(s, "canon", None)  # the pipeline's Canonical (cbfkit.qp.canonical)
    try:
        if canon is not None:
            return tuple(np.array(getattr(canon, a)) for a in ("q", "G", "h", "lb", "ub"))
        return (s._q.copy(), s._G.copy(), s._h.copy(), s._lb.copy(), s._ub.copy())
    except AttributeError:
        return None


def rows_floor(flt: Any) -> Callable[[np.ndarray], Any] | None:
    """The compiled rows alone, called as the filter calls them; None if not reachable."""
    rows = getattr(flt, "_rows", None)
    evaluate = getattr(rows, "evaluate", None)  # cbfkit.filter.rows.CompiledRows
    if evaluate is not None:

        def floor(x: np.ndarray) -> Any:
            return evaluate(x.tolist())

    else:
        rows_fn = getattr(flt, "_rows_fn", None)
        arg = getattr(flt, "_consts", None)
        if arg is None:
            arg = getattr(flt, "_p", None)
        if rows_fn is None or arg is None:
            return None

        def floor(x: np.ndarray) -> Any:
            return rows_fn(x.tolist(), arg)

    try:
        floor(np.zeros(flt.n))
    except Exception:  # the filter's internals changed: no floor, never a wrong one
        return None
    return floor


def reference_qp(
    H: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray
) -> np.ndarray | None:
    """cbfkit's reference QP solver (Clarabel at tight tolerances, polished): z or None."""
    from cbfkit.qp.backends.base import SOLVED, reference_solve

    z, _y, outcome, *_ = reference_solve(H, q, G, h, lb, ub)
    return None if outcome != SOLVED or z is None else np.asarray(z)


def derive(system: Any, barrier: Any) -> Any:
    """The HOCBF derivation of one barrier (relative degree, chain, Lie derivatives)."""
    from cbfkit.symbolic.lie import hocbf_row

    return hocbf_row(system, barrier)
