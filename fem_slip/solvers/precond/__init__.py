"""Preconditioners for the Newton–GMRES steps (protocol in ``protocol``):
``dense.ReducedLU`` (LU of the reduced dense Jacobian; small grids) and
``multilevel.TwoLevel`` (near-field smoother + coarse-grid correction, nested
into a V-cycle; large grids and repulsion); ``policy`` chooses between them."""
from .dense import ReducedLU
from .multilevel import TwoLevel, near_jacobian
from .protocol import Preconditioner

__all__ = ["Preconditioner", "ReducedLU", "TwoLevel", "near_jacobian"]
