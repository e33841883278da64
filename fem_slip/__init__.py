"""fem_slip: finite-element soft lubrication of (permeable) particles near
(repulsive) walls. See FORMULATION.md for equations and scalings.

    >>> import fem_slip
    >>> res = fem_slip.solve(fem_slip.State(lam=0.1, Cr=2.0))
    >>> res.converged, res.H_min
"""
from .params import ParameterError, PhysicalInputs, Scales, State
from .grid import FilmGrid


def solve(state, preset="default", **kwargs):
    """Steady state of `state` (see fem_slip.coupled.solve)."""
    from .coupled import solve as _solve
    return _solve(state, preset, **kwargs)


__all__ = ["State", "PhysicalInputs", "Scales", "ParameterError", "FilmGrid", "solve"]
