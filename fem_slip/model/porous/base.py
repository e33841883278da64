"""What both pore-flow engines share: the base pressure outside the film
domain and the description of a map (film → base transfer:
``grid.bilinear_transfer``). A map reduces the Darcy problem (P) to the film
grid: for nodal film pressure P the film load is


    b = c (D P + d0),   c = 12 κ̄ (R/h0)^{1/2},   b_j = ∫ V φ_j,

D (grid.size²) and d0 (grid.size) dense; the map depends on the meshes only,
never on λ, κ̄ or C_r. Both engines expose ``D``, ``d0``, ``info``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..film import boundary_pressure, rigid_gap


def outer_pressure(X, Y):
    """Base pressure outside Ω₂: the outer solution (B), 0 where its rigid gap ≤ 0."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    H = rigid_gap(X, Y)
    out = np.zeros_like(X)
    ok = H > 0.5
    out[ok] = boundary_pressure(X[ok], Y[ok])
    return out


@dataclass
class DarcyInfo:
    engine: str
    geometry: str
    cap_radius: float | None
    degree: int | None
    far_bc: str | None
    base_dofs: int
    volume_dofs: int
    factorizations: int
    setup_s: float
