"""The preconditioner protocol: what Newton may ask of a preconditioner.

A preconditioner approximates J(z)⁻¹ for the Jacobian J of a
``CoupledProblem`` at its current state. Newton drives it so:

* ``needs_refresh(n)`` — True before the first ``refresh``, after
  ``invalidate()``, and when the number of unknowns n differs from its build
  (C_r = 0 ↔ C_r > 0);
* ``refresh(problem, z)`` — build it from the Jacobian of `problem` at the
  iterate z (through the problem's public accessors only). One factorisation;
* ``apply(r)`` — e ≈ J(z_refresh)⁻¹ r; no side effects (GMRES calls it often);
* ``invalidate()`` — the next ``needs_refresh`` is True: Newton calls it when
  a step's Krylov work has exceeded a factorisation or a step failed,
  continuation when the state jumps;
* ``cost`` — dimension of its largest dense factorisation; Newton keeps a
  preconditioner while a step's GMRES iterations stay below max(8, cost/60)
  (an operation count of Krylov work against one factorisation);
* ``fallback()`` — a stronger, more expensive preconditioner for a step
  where GMRES failed even right after a refresh (near folds), or None; asked
  only then, so it may change itself and return itself (``TwoLevel``'s ILU
  drops the whole pore block for good). Newton refreshes it and uses it for
  that step, and where that fails too, its own fallback in turn (at most
  ``newton.FALLBACK_CHAIN``); it adds one to ``factorizations`` per fallback
  other than itself and counts each in ``SolverReport.fallback_steps``;
* ``name`` — what it is, for the reports (result.json's accuracy levels);
* ``single_products`` — whether Newton's GMRES may apply the Jacobian in single
  precision with it (``newton._Precision``; default True).

``Preconditioner`` implements the bookkeeping; a subclass writes ``_build``
(returning its cost) and ``apply``.
"""
from __future__ import annotations

import abc

import numpy as np


class Preconditioner(abc.ABC):
    """Base class: the protocol's refresh bookkeeping; a subclass implements ``_build`` and
    ``apply`` (abstract: it cannot be instantiated without them)."""

    name = "preconditioner"
    single_products = True

    def __init__(self):
        self.factorizations = 0
        self.cost = 0
        self._valid = False
        self._size = None            # number of unknowns at the last refresh

    def needs_refresh(self, n_unknowns: int) -> bool:
        return not self._valid or self._size != n_unknowns

    def refresh(self, problem, z) -> None:
        self.cost = self._build(problem, z)
        self.factorizations += 1
        self._valid = True
        self._size = problem.n_unknowns()

    def invalidate(self) -> None:
        self._valid = False

    def fallback(self) -> "Preconditioner | None":
        return None

    # -- to implement --------------------------------------------------------------
    @abc.abstractmethod
    def _build(self, problem, z) -> int:
        """Factorise/assemble at iterate z of problem; return the cost (see above)."""

    @abc.abstractmethod
    def apply(self, r: np.ndarray) -> np.ndarray:
        """≈ J(z_refresh)⁻¹ r."""
