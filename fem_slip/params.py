"""The dimensionless state and its physical (SI) counterpart.

Scalings (docs/formulation.md §1): in-plane lengths r0 = sqrt(R h0); gap and deflection
h0; film pressure P_c = 6 η U R^{1/2} / h0^{3/2}; pore inflow
V_c = U h0^{1/2} / (2 R^{1/2}); forces 6 η R U. With G_p = π E / (1 − ν²):

    λ   = 6 η U R / (G_p h0²)                 flow strength
    κ̄   = κ / h0²                             permeability
    C_r = c_r R^{1/2} / (G_p h0^{1/2})        repulsion strength
    L_r = l_r / h0                            repulsion length
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass


class ParameterError(ValueError):
    """An input outside its valid range; the message names parameter and range."""


def _check(name, value, ok, valid):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name}={value!r} is not a number; valid range: {valid}") from None
    if not math.isfinite(v) or not ok(v):
        raise ParameterError(f"{name}={value!r} is out of range; valid range: {valid}")
    return v


# The ranges the model is meant for (refused up front outside them, before any
# work): the study's ranges with margins of orders of magnitude. Beyond them
# the lubrication scalings fail (λ ≫ 1: the gap is no longer thin against the
# facet — at λ = 10 on L = 3 the minimum gap already sits near the domain's
# edge, at λ = 100 on it; κ̄ ~ 1: the pore flow empties the film) or the repulsion overflows
# exp(−H/L_r) / dominates by > 1e4 (C_r, L_r); measured failures outside them
# took minutes before a solver status (--kappa 10: 109 s, --Cr 1e10: 8 s).
RANGES = (
    ("lam", lambda v: 0 < v <= 1e2, "0 < lam <= 100 (study range 1e-4 … 2)"),
    ("kappa", lambda v: 0 <= v <= 1.0, "0 <= kappa <= 1 (study range 0 … 2.07e-3)"),
    ("Cr", lambda v: 0 <= v <= 1e4, "0 <= Cr <= 1e4 (study range 0 … 10)"),
    ("Lr", lambda v: 1e-3 <= v <= 10.0, "1e-3 <= Lr <= 10 (study value 0.1)"),
    ("R_over_h0", lambda v: 1 < v <= 1e6, "1 < R_over_h0 <= 1e6 (study value 10)"),
)


@dataclass(frozen=True)
class State:
    """Dimensionless steady state (λ, κ̄, C_r, L_r, R/h0); immutable and validated."""
    lam: float
    kappa: float = 0.0
    Cr: float = 0.0
    Lr: float = 0.1
    R_over_h0: float = 10.0

    def __post_init__(self):
        for name, ok, valid in RANGES:
            object.__setattr__(self, name, _check(name, getattr(self, name), ok, valid))

    def as_dict(self) -> dict:
        return asdict(self)

    def with_(self, **changes) -> "State":
        return State(**{**self.as_dict(), **changes})

    @property
    def repulsive(self) -> bool:
        return self.Cr > 0.0

    @property
    def permeable(self) -> bool:
        return self.kappa > 0.0


@dataclass(frozen=True)
class PhysicalInputs:
    """SI inputs: viscosity eta [Pa s], sliding speed U [m/s], radius R [m],
    compression h0 [m], Young's modulus E [Pa] and Poisson ratio nu (or G_p
    [Pa] directly), permeability kappa [m²], repulsion c_r [Pa] and l_r [m]."""
    eta: float
    U: float
    R: float
    h0: float
    E: float | None = None
    nu: float = 0.5
    G_p: float | None = None
    kappa: float = 0.0
    c_r: float = 0.0
    l_r: float = 1e-9

    def __post_init__(self):
        for name in ("eta", "U", "R", "h0", "l_r"):
            _check(name, getattr(self, name), lambda v: v > 0, f"{name} > 0 (SI units)")
        for name in ("kappa", "c_r"):
            _check(name, getattr(self, name), lambda v: v >= 0, f"{name} >= 0 (SI units)")
        if (self.E is None) == (self.G_p is None):
            raise ParameterError("give exactly one of E (with nu) or G_p; valid: E > 0 and -1 < nu < 0.5, or G_p > 0")
        if self.E is not None:
            _check("E", self.E, lambda v: v > 0, "E > 0 Pa")
            _check("nu", self.nu, lambda v: -1 < v <= 0.5, "-1 < nu <= 0.5")
        else:
            _check("G_p", self.G_p, lambda v: v > 0, "G_p > 0 Pa")

    @property
    def Gp(self) -> float:
        """G_p = π E / (1 − ν²) [Pa]."""
        return self.G_p if self.G_p is not None else math.pi * self.E / (1.0 - self.nu**2)

    def state(self) -> State:
        return State(lam=6 * self.eta * self.U * self.R / (self.Gp * self.h0**2),
                     kappa=self.kappa / self.h0**2,
                     Cr=self.c_r * math.sqrt(self.R) / (self.Gp * math.sqrt(self.h0)),
                     Lr=self.l_r / self.h0,
                     R_over_h0=self.R / self.h0)

    @classmethod
    def from_state(cls, state: State, *, eta: float, G_p: float, h0: float) -> "PhysicalInputs":
        """The reverse map: given η, G_p and h0 (which the dimensionless state
        cannot fix), recover U, R, κ, c_r, l_r."""
        R = state.R_over_h0 * h0
        return cls(eta=eta, U=state.lam * G_p * h0**2 / (6 * eta * R), R=R, h0=h0, G_p=G_p,
                   kappa=state.kappa * h0**2, c_r=state.Cr * G_p * math.sqrt(h0 / R),
                   l_r=state.Lr * h0)


@dataclass(frozen=True)
class Scales:
    """Physical units of the dimensionless fields for given SI inputs."""
    r0: float        # in-plane length [m]
    h0: float        # gap, deflection [m]
    P_c: float       # film pressure [Pa]
    V_c: float       # pore inflow velocity [m/s]
    F: float         # force [N]

    @classmethod
    def of(cls, p: PhysicalInputs) -> "Scales":
        return cls(r0=math.sqrt(p.R * p.h0), h0=p.h0,
                   P_c=6 * p.eta * p.U * math.sqrt(p.R) / p.h0**1.5,
                   V_c=p.U * math.sqrt(p.h0) / (2 * math.sqrt(p.R)),
                   F=6 * p.eta * p.R * p.U)
