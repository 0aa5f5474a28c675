"""The solver registry: the one place where solver names are known.

Each name maps to a :class:`SolverInfo`: its kind (an exact form, a native persistent backend,
or the generic qpsolvers path), what it applies to, the command that installs it, the native
option that carries a per-step time limit, and its rank for ``solver="auto"``. Everything else
(the filter, the backends' factory, :func:`cbfkit.solvers`, error messages) asks this module.

Solver names are qpsolvers' strings unchanged, plus cbfkit's exact forms ``"interval"`` (one
input, any rows and bounds) and ``"closed_form"`` (one row, no bounds, seed paper eq. 15), and
``"auto"``.
"""

from __future__ import annotations

import difflib
import importlib
from dataclasses import dataclass

from ..errors import SolverNotFound

__all__ = [
    "AUTO_ORDER",
    "EXACT",
    "KNOWN",
    "NATIVE",
    "SolverInfo",
    "available",
    "info",
    "not_found",
    "resolve",
    "solvers",
]


@dataclass(frozen=True)
class SolverInfo:
    """What cbfkit knows about one solver name.

    Attributes:
        name: The solver name.
        kind: ``"exact"`` (a closed form in :mod:`cbfkit.qp.exact`), ``"native"`` (a persistent
            backend in ``cbfkit.qp.backends``) or ``"generic"`` (``qpsolvers.solve_problem``).
        applies: What the solver accepts, in words (shown in error messages).
        install: The command that installs it (empty for the exact forms).
        module: For a native backend: the module and class, ``"module:Class"``.
        imports: The import that must work for the solver to be available.
        time_limit: The native option that bounds one solve's wall time [s], or "" when the
            solver has none (the limit is then checked after the call).
        auto_rank: Preference of ``solver="auto"`` among the QP backends (lower first; fastest
            accurate first, from the measurements in ``benchmarks/README.md``); None: never
            chosen by ``auto``.
        definite: Whether the solver needs a positive definite Hessian (no l1 slack or other
            linear-cost column); ``auto`` then skips it for the filters that have one.
    """

    name: str
    kind: str
    applies: str = "any QP"
    install: str = ""
    module: str = ""
    imports: str = ""
    time_limit: str = ""
    auto_rank: int | None = None
    definite: bool = False


def _pip(extra: str) -> str:
    return f'pip install "qpsolvers[{extra}]"'


_INFOS: tuple[SolverInfo, ...] = (
    SolverInfo("closed_form", "exact", "one barrier row, no input bounds, any number of inputs"),
    SolverInfo("interval", "exact", "one input, any number of rows and bounds"),
    SolverInfo(
        "goldfarb_idnani",
        "native",
        "a positive definite Hessian: no l1 slack or other linear-cost column",
        install="pip install numba (a dependency of cbfkit: reinstall cbfkit)",
        module="cbfkit.qp.backends.goldfarb_idnani:GoldfarbIdnaniBackend",
        imports="numba",
        auto_rank=-1,
        definite=True,
    ),
    SolverInfo(
        "daqp",
        "native",
        install=_pip("daqp"),
        module="cbfkit.qp.backends.daqp_:DaqpBackend",
        imports="daqp",
        time_limit="time_limit",
        auto_rank=0,
    ),
    SolverInfo(
        "piqp",
        "native",
        install=_pip("piqp"),
        module="cbfkit.qp.backends.piqp_:PiqpBackend",
        imports="piqp",
        auto_rank=1,
    ),
    SolverInfo(
        "proxqp",
        "native",
        install=_pip("proxqp"),
        module="cbfkit.qp.backends.proxqp_:ProxqpBackend",
        imports="proxsuite",
        auto_rank=5,
    ),
    SolverInfo(
        "osqp",
        "native",
        install=_pip("osqp"),
        module="cbfkit.qp.backends.osqp_:OsqpBackend",
        imports="osqp",
        time_limit="time_limit",
        auto_rank=2,
    ),
    SolverInfo(
        "clarabel",
        "native",
        install=_pip("clarabel"),
        module="cbfkit.qp.backends.clarabel_:ClarabelBackend",
        imports="clarabel",
        time_limit="time_limit",
        auto_rank=4,
    ),
    SolverInfo("quadprog", "generic", install=_pip("quadprog"), auto_rank=3),
    *(
        SolverInfo(n, "generic", install=_pip(n))
        for n in (
            "cvxopt",
            "ecos",
            "gurobi",
            "copt",
            "highs",
            "kvxopt",
            "mosek",
            "pyqpmad",
            "qpalm",
            "qpax",
            "qtqp",
            "scs",
            "sip",
        )
    ),
    SolverInfo("jaxopt_osqp", "generic", install=_pip("jaxopt")),
    SolverInfo("qpswift", "generic", install="pip install qpSWIFT"),
    SolverInfo(
        "hpipm", "generic", install="pip install hpipm_python (see the HPIPM documentation)"
    ),
    SolverInfo("qpoases", "generic", install="install qpOASES's Python interface"),
    SolverInfo("nppro", "generic", install="install NPPro's Python package"),
    SolverInfo("pdhcg", "generic", install="install PDHCG's Python package"),
)

_BY_NAME: dict[str, SolverInfo] = {s.name: s for s in _INFOS}

#: The exact forms (cbfkit's own solvers).
EXACT: tuple[str, ...] = tuple(s.name for s in _INFOS if s.kind == "exact")
#: Backends with a native persistent path, in the order :func:`available` lists them.
NATIVE: tuple[str, ...] = tuple(s.name for s in _INFOS if s.kind == "native")
#: Every QP backend name known (installed or not), natives first.
KNOWN: tuple[str, ...] = tuple(s.name for s in _INFOS if s.kind != "exact")
#: Preference of ``solver="auto"`` among the installed QP backends, fastest accurate first.
AUTO_ORDER: tuple[str, ...] = tuple(
    s.name
    for s in sorted((s for s in _INFOS if s.auto_rank is not None), key=lambda s: s.auto_rank)  # type: ignore[arg-type, return-value]
)

_installed: dict[str, str] | None = None  # QP backend name -> "native" | "generic"


def _load() -> dict[str, str]:
    global _installed
    if _installed is None:
        reg: dict[str, str] = {}
        for name in NATIVE:
            try:
                importlib.import_module(_BY_NAME[name].imports)
            except ImportError:
                continue
            reg[name] = "native"
        try:
            import qpsolvers

            for name in qpsolvers.available_solvers:
                reg.setdefault(name, "generic")
        except ImportError:
            pass
        _installed = reg
    return _installed


def installed_kind(name: str) -> str | None:
    """``"native"``, ``"generic"`` or None (not installed) for a QP backend name."""
    return _load().get(name)


def available() -> list[str]:
    """The QP backend names usable here: native backends first, then the other qpsolvers ones."""
    reg = _load()
    natives = [n for n in NATIVE if reg.get(n) == "native"]
    return natives + sorted(n for n, kind in reg.items() if kind == "generic" and n not in natives)


def solvers() -> list[str]:
    """Every solver name usable here: the exact forms, ``"auto"``, then the QP backends."""
    return [*EXACT, "auto", *available()]


def info(name: str) -> SolverInfo:
    """The registry entry of ``name`` (a generic entry for qpsolvers names cbfkit does not list).

    Raises:
        SolverNotFound: the name is unknown.
    """
    if name in _BY_NAME:
        return _BY_NAME[name]
    if isinstance(name, str) and installed_kind(name) == "generic":
        return SolverInfo(name, "generic")
    raise not_found(name)


def not_found(name: object) -> SolverNotFound:
    """The error for a name that is unknown or not installed: what is installed, and the fix."""
    have = solvers()
    entry = _BY_NAME.get(name) if isinstance(name, str) else None
    if entry is not None and entry.install:
        what = f"solver {name!r} is not installed"
        fix = f"Install it: {entry.install}"
    else:
        close = difflib.get_close_matches(str(name), [*EXACT, "auto", *KNOWN], n=1)
        what = f"unknown solver {name!r}" + (f" (did you mean {close[0]!r}?)" if close else "")
        fix = "Use one of the installed names, or install another solver, e.g. " + _pip("osqp")
    return SolverNotFound(f"{what}. Installed solvers: {have}. {fix}.")


def resolve(
    name: object, m: int, nb: int, has_bounds: bool, aux: bool, singular: bool = False
) -> SolverInfo:
    """The solver a filter uses: ``auto`` resolved, the name checked against the filter.

    ``"auto"`` picks ``interval`` for one input, ``closed_form`` for one barrier without bounds,
    else the first installed backend of :data:`AUTO_ORDER` that applies. The exact forms apply
    only where their closed form exists; they take the l1 slack but no other auxiliary column.
    A backend that needs a positive definite Hessian (:attr:`SolverInfo.definite`) does not
    apply to a QP with linear-cost columns.

    Args:
        name: The requested name.
        m: Number of inputs.
        nb: Number of barrier rows.
        has_bounds: Whether any input bound is finite.
        aux: Whether the QP has auxiliary columns other than l1 slacks.
        singular: Whether the QP's Hessian is singular (an l1 slack or another column with a
            linear cost only).

    Raises:
        SolverNotFound: unknown or uninstalled name, or an exact form that does not apply (the
            message names the solvers that do).
    """
    if not isinstance(name, str):
        raise SolverNotFound(f"solver must be a name (str); got {name!r}. Choose from {solvers()}.")
    if name == "auto":
        if m == 1 and not aux:
            name = "interval"
        elif nb == 1 and not has_bounds and not aux:
            name = "closed_form"
        else:
            have = available()
            if not have:
                raise not_found("auto")
            fits = [s for s in AUTO_ORDER if s in have and not (singular and _BY_NAME[s].definite)]
            name = fits[0] if fits else have[0]
    entry = info(name)
    if entry.definite and singular:
        raise SolverNotFound(
            f"solver {name!r} needs a positive definite Hessian; this filter's QP has l1 slack "
            "or linear-cost columns, whose Hessian entries are 0. Fix: use another QP backend "
            "such as 'daqp', or solver='auto'."
        )
    if entry.kind == "exact":
        if aux:
            raise SolverNotFound(
                f"solver {name!r} (an exact form) does not take auxiliary QP columns (e.g. CLF "
                f"relaxations). Fix: use a QP backend such as 'daqp', or solver='auto'."
            )
        if name == "interval" and m != 1:
            raise SolverNotFound(
                f"solver 'interval' needs one input; this filter has {m}. Fix: use "
                f"'closed_form' (one barrier, no bounds), a QP backend such as 'daqp', or 'auto'."
            )
        if name == "closed_form" and (nb != 1 or has_bounds):
            raise SolverNotFound(
                f"solver 'closed_form' (paper eq. 15) needs exactly one barrier and no input "
                f"bounds; this filter has {nb} barrier(s)"
                f"{' and input bounds' if has_bounds else ''}. Fix: use solver='interval' "
                f"(one input) or a QP backend such as 'daqp', or solver='auto'."
            )
        return entry
    if installed_kind(name) is None:
        raise not_found(name)
    return entry
