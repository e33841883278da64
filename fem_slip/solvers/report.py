"""How a solve ended: status, residual, iteration counts (every solver fills one)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Statuses: converged | max_iterations | line_search_failed |
# linear_solver_failed | time_limit (Newton) | stick | fold | under_resolved
# (continuation: why a path stopped) | diverged | stagnated (Picard)
STATUSES = ("converged", "max_iterations", "line_search_failed", "linear_solver_failed", "time_limit",
            "stick", "fold", "under_resolved", "diverged", "stagnated")


@dataclass
class SolverReport:
    """The numbers a user needs to trust (or not) a result."""
    converged: bool = False
    residual: float = np.inf
    iterations: int = 0        # Newton iterations summed over all continuation steps
    status: str = "max_iterations"
    continuation_steps: int = 0
    factorizations: int = 0
    linear_iterations: int = 0         # GMRES iterations (Newton)
    coarse_iterations: int = 0         # Newton iterations on the grid-sequencing levels
    lam_reached: float | None = None   # last λ with a converged state on the path
    lam_critical: float | None = None  # sticking/fold λ estimated from the path (stick, fold)
    solver: str = "newton"
    message: str = ""                  # what failed, in one line (linear_solver_failed)
    history: list = field(default_factory=list)

    def merge(self, part: "SolverReport"):
        """Add the work of a partial solve (one Newton run of a path) to this one."""
        self.iterations += part.iterations
        self.linear_iterations += part.linear_iterations
        self.factorizations += part.factorizations
        self.history.extend(part.history)
        self.message = part.message or self.message


def residual_norm(r) -> float:
    """Max-norm of the scaled residual (both blocks are O(1) quantities)."""
    return float(np.max(np.abs(r))) if r.size else 0.0
