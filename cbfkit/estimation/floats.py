"""Small matrix-vector maps written out as straight-line Python on plain floats.

An estimator at the control rate multiplies vectors of a few entries by constant matrices
(a Kalman filter's ``Ad z + Bd u``, its gain times the innovation). For such sizes numpy's
per-call overhead (about 1 us per operation) exceeds the arithmetic; one generated function of
unrolled products, with the matrices' exact zeros skipped, costs a few dozen float operations.
The sums follow the order of the matrix product row by row (``M[i, 0] z_0 + M[i, 1] z_1 +
...``), so a result differs from numpy's only by the rounding of a reordered sum (numpy may
group or fuse terms).

The matrices' entries are not written into the source: they are the closure constants of a
generated factory, so new values with the same pattern of zeros (an adapted parameter) cost one
factory call, not a compilation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .. import codegen

__all__ = ["Kernel"]

_FACTORIES: dict[str, Callable[..., Any]] = {}


class Kernel:
    """Source of one generated function and the constants it closes over.

    Build the body with :meth:`dot` (and plain lines), then :meth:`build` it.
    """

    def __init__(self, name: str, args: Sequence[str]) -> None:
        self.name, self.args = name, tuple(args)
        self.lines: list[str] = []
        self.values: list[float] = []

    def const(self, value: float) -> str:
        """The name of a constant of the function."""
        self.values.append(float(value))
        return f"k{len(self.values) - 1}"

    def dot(self, row: Any, names: Sequence[str]) -> str:
        """``row . names`` as source text, exact zeros skipped (``0.0`` when all are zero)."""
        terms = [
            f"{self.const(c)} * {n}"
            for c, n in zip(np.asarray(row, dtype=float).tolist(), names, strict=True)
            if c != 0.0
        ]
        return f"({' + '.join(terms)})" if terms else "0.0"

    def build(self) -> Callable[..., Any]:
        """The function, from a cached factory when the same source was compiled before."""
        consts = [f"k{i}" for i in range(len(self.values))]
        body = "\n        ".join([f"def {self.name}({', '.join(self.args)}):", *self.lines])
        src = "\n    ".join(
            [
                "def factory(_c):",
                *([f"{', '.join(consts)}, = _c"] if consts else []),
                body,
                f"return {self.name}",
            ]
        )
        src += "\n"
        make = _FACTORIES.get(src)
        if make is None:
            make = _FACTORIES[src] = codegen._build(src, "factory", {})
        fn = make(tuple(self.values))
        fn.__cbfkit_source__ = src
        return fn
