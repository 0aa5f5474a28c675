"""The canonical, well-scaled QP a backend is given (the Bolt rows mix 1e-1 and 1e7).

From the :class:`~cbfkit.qp.problem.Layout` and one step's ``(k, A, c)``:

- the input is centred on the nominal *projected onto the bounds*, ``kb = clip(k, lb, ub)``,
  whitened by ``D = sqrt(diag P)`` and divided by one scale ``s``: ``z = D (u - kb) / s``. A
  huge nominal therefore cannot set the centre (the correction keeps its digits); its pull
  stays in the linear cost ``q``;
- every row is divided by its norm in the whitened coordinates, ``n_i = ||A_i D^-1||``, so the
  rows have unit norm and ``h_i`` is the signed distance of ``kb`` from row i's boundary over
  ``s``;
- ``s`` is the largest distance by which ``kb`` violates a row (or, when none does, the
  distance from ``kb`` to ``k``, at most the width of the box): the correction is O(1);
- an auxiliary column ``a_j`` becomes ``tau_j = a_j / (s cs_j)`` with ``cs_j = 1/sqrt(W_j)``
  for a weighted column (unit Hessian entry) and ``cs_j = n_i / |E_ij|`` for a linear one (unit
  coefficient in its row);
- rows far on the safe side (``h_i > H_CAP``) are capped: the solvers then see no 1e8-sized
  data. Capping only tightens the QP, and every answer is verified against the uncapped rows
  (:mod:`cbfkit.qp.verify`), so a cap can cost a re-solve but never a wrong answer.

The Hessian ``H`` is fixed (``2 D^-1 P D^-1`` on the inputs, 2 or 0 on the columns): a backend
is built once per filter. Only ``q, G, h, lb, ub`` change per step.
"""

from __future__ import annotations

import numpy as np

from .problem import Layout

__all__ = ["H_CAP", "Canonical"]

H_CAP = 1e4  #: canonical right-hand sides above this are capped


class Canonical:
    """Preallocated canonical data of one filter's QP, refilled at every step.

    The arithmetic is :func:`cbfkit.qp.kernels.fill`; the attributes are views into its
    workspace, valid until the next :meth:`fill`.

    Attributes:
        H: The canonical Hessian, shape (nz, nz) with ``nz = m + na``.
        q, G, h, lb, ub: This step's canonical data (refilled by :meth:`fill`).
        s: This step's scale; ``n`` the row norms; ``kb`` the projected nominal.
        void: Rows no variable can move (``A_i = 0`` and no column), this step.
        any_void_bad: Whether a void row is violated (the step is then infeasible).
        capped: Whether a row's right-hand side was capped at :data:`H_CAP` (``h_full`` keeps
            the uncapped values).
        scalars: ``[s, capped]`` (the kernels read the scale from it).
        upper, lower: ``[ub; h]`` and ``[lb; -inf]``, stacked views of the same memory (for
            backends that take the box and the rows as one constraint vector).
    """

    def __init__(self, layout: Layout) -> None:
        from . import kernels  # numba is imported with the first QP filter, not with cbfkit

        self._kernels = kernels
        self.layout = L = layout
        m, na, nr = L.m, L.na, L.nr
        self.m, self.na, self.nr, self.nz = m, na, nr, m + na
        self.D = np.sqrt(np.diag(L.P))
        self.Dinv = 1.0 / self.D
        self.whiten = not bool(np.all(self.D == 1.0))
        nz = self.nz
        self.H = np.zeros((nz, nz))
        self.H[:m, :m] = 2.0 * (self.Dinv[:, None] * L.P * self.Dinv[None, :])
        self.weighted = L.weight > 0.0
        self.H[m:, m:] = np.diag(np.where(self.weighted, 2.0, 0.0))
        self._dims = np.array([m, nr, na], dtype=np.int64)
        # the row that sets each linear column's scale (its first row)
        first = [c.rows[0] if c.rows else 0 for c in L.columns]
        first_coef = [abs(c.coef[0]) if c.rows else 1.0 for c in L.columns]
        self._cf = kernels.pack(
            kernels.CANON_CONST,
            m,
            nr,
            na,
            {
                "lb": L.lb,
                "ub": L.ub,
                "D": self.D,
                "Dinv": self.Dinv,
                "P": L.P,
                "E": L.E,
                "weighted": self.weighted,
                "sqrtW": np.sqrt(np.where(self.weighted, L.weight, 1.0)),
                "first": first,
                "first_coef": first_coef,
                "cost": L.cost,
                "lower": L.lower,
                "row_has_aux": L.row_has_aux,
                "flags": [L.has_bounds, self.whiten],
            },
        )
        size = sum(f(m, nr, na) for f in kernels.CANON_WORK.values())
        self._work = np.zeros(size)
        w = kernels.views(self._work, kernels.CANON_WORK, m, nr, na)
        self.q, self.h, self.kb, self.n, self.cs = w["q"], w["h"], w["kb"], w["n"], w["cs"]
        self.G = w["G"].reshape(nr, nz)
        self.lb, self.ub, self.h_full = w["lb"], w["ub"], w["h_full"]
        self._void, self.scalars = w["void"], w["scalars"]
        self.lb[...] = -np.inf
        self.ub[...] = np.inf
        w["none"][...] = -np.inf
        at = kernels.offsets(kernels.CANON_WORK, m, nr, na)
        # [ub; h] and [lb; -inf]: the same memory as ub, h and lb, stacked
        self.upper = self._work[at["ub"] : at["ub"] + nz + nr]
        self.lower = self._work[at["lb"] : at["lb"] + nz + nr]
        self.n[...] = 1.0
        self.scalars[0] = 1.0
        self.any_void_bad = False
        self.capped = False

    @property
    def s(self) -> float:
        return float(self.scalars[0])

    @property
    def void(self) -> np.ndarray:
        return self._void != 0.0

    def fill(self, k: np.ndarray, A: np.ndarray, c: np.ndarray) -> None:
        """Fill the canonical data for the step ``(k, A, c)`` (all finite, float64)."""
        flags = self._kernels.fill(k, A, c, self._cf, self._dims, H_CAP, self._work)
        self.any_void_bad = bool(flags & 1)
        self.capped = bool(flags & 2)

    def uncap(self) -> None:
        """Restore the capped rows (when a capped row binds at the answer)."""
        if self.capped:
            self.h[...] = self.h_full
            self.capped = False

    def original(self, z: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``v = (u, a)`` in the rows' units from a canonical ``z``, shape (m + na,)."""
        v = np.empty(self.nz) if out is None else out
        self._kernels.original(z, self.kb, self.cs, self.Dinv, self.scalars, self.whiten, v)
        return v

    def relax(self, viol: np.ndarray) -> None:
        """Relax each row by ``viol`` [row units] (the least-violation phase)."""
        self.uncap()
        self.h += viol / (self.n * self.s)
