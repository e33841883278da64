"""Short-range wall repulsion (disjoining pressure) (D), in elastic units:

    P_r = C_r exp(−H / L_r).

It enters the deflection (E) without a factor λ (λ P_d = C_r exp(−H/L_r) in the
published notation), so λ → 0 leaves a λ-independent static contact problem.
"""
from __future__ import annotations

import numpy as np


def pressure(H, Cr: float, Lr: float):
    """P_r(H) [elastic units G_p h0^{1/2}/R^{1/2}]; identically 0 for C_r = 0."""
    if Cr == 0.0:
        return np.zeros_like(H)
    return Cr * np.exp(-np.asarray(H) / Lr)


def derivative(H, Cr: float, Lr: float):
    """dP_r/dH = −P_r / L_r."""
    return -pressure(H, Cr, Lr) / Lr
