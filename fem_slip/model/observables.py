"""Observables of a steady state (docs/formulation.md §6), integrated with the film's
finite-element fields (Q1 P and H, exact quadrature of the Q1 products):

    H_min = min H                                    (units h0; nodal minimum)
    F_D   = −∬ [P ∂H/∂X + (H/2) ∂P/∂X − 1/(6H)]     (units 6 η R U)
    F_L   = (R/h0)^{1/2} ∬ P                         (units 6 η R U)
    Q     = ∬ V                                      (units V_c r0²)

Integrals run over the whole Ω₂ (twice the half grid's: the integrands are even in Y).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import ufl

from ..fem import backend as fx
from .film import FilmProblem


OBSERVABLES = ("H_min", "F_D", "F_L", "Q")     # the integral observables an error is estimated for


@dataclass(frozen=True)
class Observables:
    H_min: float
    X_min: float     # location of H_min (a grid node)
    Y_min: float
    F_D: float
    F_L: float
    Q: float


class ObservableForms:
    """Compiled functionals on a film problem's fields (compiled once per grid)."""

    def __init__(self, film: FilmProblem):
        self.film = film
        P, H, V = film.P, film.H, film.V
        dx = ufl.dx(metadata={"quadrature_degree": 4})
        self._drag = fx.compile_form(-(P * H.dx(0) + 0.5 * H * P.dx(0) - 1.0 / (6.0 * H)) * dx)
        self._load = fx.compile_form(P * dx)
        self._inflow = fx.compile_form(V * dx)

    def evaluate(self, P, H, V, R_over_h0: float) -> Observables:
        film, g = self.film, self.film.grid
        film.set_fields(P, H, V)
        factor = 2.0 if g.symmetric else 1.0
        X, Y = g.XY
        i = int(np.argmin(H))
        return Observables(
            H_min=float(np.ravel(H)[i]), X_min=float(X.ravel()[i]), Y_min=float(Y.ravel()[i]),
            F_D=factor * fx.assemble_scalar(self._drag),
            F_L=factor * np.sqrt(R_over_h0) * fx.assemble_scalar(self._load),
            Q=factor * fx.assemble_scalar(self._inflow),
        )
