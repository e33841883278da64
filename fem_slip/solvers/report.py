"""How a solve ended — status, residual, iteration counts (every solver fills
a ``SolverReport``) — and the one vocabulary of statuses used in fem_slip.

==================  ===========================================  ======================
who says it         statuses                                     where it is written
==================  ===========================================  ======================
Newton, Picard      converged, max_iterations,                   result.json "status"
                    line_search_failed, linear_solver_failed,
                    time_limit; diverged, stagnated (Picard)
a λ path stopped    stick, fold (the path's fit, then the        result.json, sweep.json
(continuation)      branch end), under_resolved                  "status"
a refined solve     memory_limit (the next level would not fit), result.json "status"
                    accuracy_not_reached (converged levels
                    whose estimate exceeds the request)
an answer           sticks (below the particle's sticking        result.json "status"
(``workflows.state``) point: λ_s from the stick workflow)
arclength trace     reached, past-fold, fold-limit, stopped,     "trace_status"
(``Branch``)        corrector_failed, max_steps
a branch end        fold, contact, slips, solver_failed          stick.json, sweep.json
(``classify``)                                                   "branch_end", critical
a sweep             complete (every λ converged); its            sweep.json "status",
                    branch_end undetermined (no converged        "branch_end"
                    state to trace it from)
a phase curve       bracketed, no_sticking, beyond_ladder,       phase.json "status"
(``phase``)         undetermined
==================  ===========================================  ======================

A branch end becomes a path status by ``PATH_STATUS_OF_END`` (contact → stick,
fold → fold; slips and solver_failed leave the path's status). A sweep's status
is ``complete`` or that of the state it stopped at (``SWEEP_STATUSES``: its own).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SOLVER_STATUSES = ("converged", "max_iterations", "line_search_failed", "linear_solver_failed", "time_limit",
                   "diverged", "stagnated")
PATH_STATUSES = ("stick", "fold", "under_resolved")
REFINED_STATUSES = ("memory_limit", "accuracy_not_reached")
ANSWER_STATUSES = ("converged", "sticks")      # what a state's answer may be: every other status exits 3
REPORT_STATUSES = SOLVER_STATUSES + PATH_STATUSES + REFINED_STATUSES + ("sticks",)     # SolverReport.status
TRACE_STATUSES = ("reached", "past-fold", "fold-limit", "stopped", "corrector_failed", "max_steps")
BRANCH_ENDS = ("fold", "contact", "slips", "solver_failed")
SWEEP_STATUSES = ("complete", "undetermined")
PHASE_STATUSES = ("bracketed", "no_sticking", "beyond_ladder", "undetermined")    # a phase-diagram curve
PATH_STATUS_OF_END = {"contact": "stick", "fold": "fold"}


@dataclass
class SolverReport:
    """The numbers a user needs to trust (or not) a result."""
    converged: bool = False    # the fields solve the discrete equations (residual <= tol); the answer is `status`
    residual: float = np.inf
    iterations: int = 0        # Newton iterations summed over all continuation steps
    status: str = "max_iterations"    # one of REPORT_STATUSES
    continuation_steps: int = 0
    factorizations: int = 0
    linear_iterations: int = 0         # GMRES iterations (Newton)
    fallback_steps: int = 0            # Newton steps taken with the preconditioner's fallback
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
        self.fallback_steps += part.fallback_steps
        self.history.extend(part.history)
        self.message = part.message or self.message


def residual_norm(r) -> float:
    """Max-norm of the scaled residual (both blocks are O(1) quantities)."""
    return float(np.max(np.abs(r))) if r.size else 0.0
