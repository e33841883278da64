"""The transition a stopped λ path ends in, classified by tracing its branch."""
from __future__ import annotations

import time

import numpy as np

from ..params import State
from ..solvers.arclength import CoupledBranch, classify, trace
from ..solvers.newton import LINALG_ERRORS
from .sequence import _branch_precond

TRANSITION_STEPS = 80     # arclength steps allowed to classify where a stopped λ path ends
H_CONTACT = 1e-4          # H_min [h0] below which a branch has reached contact


def _locate_transition(level, z, target: State, report, deadline):
    """A λ path stopped (`stick`/`fold` by the natural continuation's fit):
    trace the branch on from its last converged state by pseudo-arclength and
    let the branch say how it ends (``solvers.arclength.classify``) —
    contact → `stick` at the contact λ, a located fold → `fold` at λ_f; the
    fit's status stays (with a note in report.message) when the trace cannot
    tell. The problem is left at the last converged state."""
    problem = level.problem
    last = problem.state
    if (last.Cr, last.kappa) != (target.Cr, target.kappa) or not last.lam > target.lam:
        return                                   # the path stopped in C_r or κ̄, not in λ
    branch_problem = CoupledBranch(problem, last, _branch_precond(level))

    def gap(z_, p_):
        return float(branch_problem.gap(z_, p_).min())
    stop = (lambda q: gap(q.z, q.p) < H_CONTACT or (deadline is not None and time.monotonic() > deadline))
    try:
        branch = trace(branch_problem, z, float(np.log(last.lam)), ds=0.02, direction=-1.0,
                       p_stop=float(np.log(target.lam)), max_steps=TRANSITION_STEPS,
                       admissible=lambda z_, p_: gap(z_, p_) > 0.0, stop=stop, steps_after_fold=3)
        gaps = np.array([gap(q.z, q.p) for q in branch.points])
        status, lam_s, _, beyond = classify(branch, gaps, H_CONTACT)
    except LINALG_ERRORS as e:
        status, lam_s, beyond = "solver_failed", None, {}
        report.message = f"branch trace failed ({type(e).__name__}: {e})"
    finally:
        problem.set_state(last)
    if status == "contact":
        report.status, report.lam_critical = "stick", lam_s
        report.message = f"the branch reaches contact (H_min -> 0) at lam={lam_s:.6g} without turning"
    elif status == "fold":
        report.status, report.lam_critical = "fold", lam_s
        report.message = (f"the branch turns at a fold lam={lam_s:.6g}" +
                          (f"; beyond it contact at lam={beyond['contact_beyond']:.6g}"
                           if beyond.get("contact_beyond") else ""))
    elif status == "slips":
        report.message = "pseudo-arclength continues the branch below the target lam: solve again from there"
    elif not report.message:
        report.message = "the branch trace could not classify the end; status from the path fit"
