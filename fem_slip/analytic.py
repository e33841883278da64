"""Reference analytic solutions: the closed forms the tests check against (and
the Hertz load, also the initial guess of ``model.coupled``).

Each function cites where the closed form comes from; lengths in r0, gaps and
deflections in h0, loads in elastic units (docs/formulation.md §1)."""
from __future__ import annotations

import numpy as np


# Soft elastohydrodynamic lubrication of a Hertzian contact at weak flow: the
# film under the contact scales as U^{3/5}, i.e. H ∝ λ^{3/5}, selected by a
# similarity solution at the inlet; the outlet has a narrower local minimum
# (Snoeijer, Eggers & Venner, Phys. Fluids 25, 101705, 2013).
SOFT_EHL_FILM_EXPONENT = 3.0 / 5.0


def hertz_load(rho):
    """Hertz pressure for contact radius 1 and indentation 1 in the units of (E):
    λP = (2/π²) sqrt(1 − ρ²) on ρ < 1 (Johnson, *Contact Mechanics*, 1985, §4.2)."""
    rho = np.asarray(rho, dtype=float)
    return (2.0 / np.pi**2) * np.sqrt(np.clip(1.0 - rho**2, 0.0, None))


def hertz_deflection(rho):
    """U_Z = ∬ hertz_load / r: 1 − ρ²/2 inside, and outside
    ((2 − ρ²) asin(1/ρ) + sqrt(ρ² − 1)) / π (Johnson 1985, eq. 3.42)."""
    rho = np.asarray(rho, dtype=float)
    out = np.empty_like(rho)
    inside = rho <= 1.0
    out[inside] = 1.0 - 0.5 * rho[inside] ** 2
    r = rho[~inside]
    out[~inside] = ((2.0 - r**2) * np.arcsin(1.0 / r) + np.sqrt(r**2 - 1.0)) / np.pi
    return out


def point_source_pressure(X, Y, z, a):
    """p = 1/sqrt(X² + Y² + (z + a)²): harmonic in z > −a (a source below the base)."""
    return 1.0 / np.sqrt(X**2 + Y**2 + (z + a) ** 2)


def point_source_flux(X, Y, a):
    """−∂p/∂z on z = 0 for `point_source_pressure`: a / (ρ² + a²)^{3/2}."""
    return a / (X**2 + Y**2 + a**2) ** 1.5
