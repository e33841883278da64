"""The transition a stopped λ path ends in, classified by tracing its branch."""
from __future__ import annotations

import numpy as np

from ..params import State
from ..solvers.arclength import CoupledBranch, EndRules, trace_to_end
from ..solvers.newton import LINALG_ERRORS
from ..solvers.report import PATH_STATUS_OF_END
from .sequence import _branch_precond

TRANSITION_STEPS = 80     # arclength steps allowed to classify where a stopped λ path ends


def _locate_transition(level, z, target: State, report, deadline):
    """A λ path stopped (`stick`/`fold` by the natural continuation's fit): trace the branch on
    from its last converged state (``arclength.trace_to_end``) and let it say how it ends —
    contact → `stick` at the contact λ, a located fold → `fold` at λ_f
    (``report.PATH_STATUS_OF_END``); the fit's status stays, noted in report.message, when the
    trace cannot tell. The problem is left at the last converged state."""
    problem = level.problem
    last = problem.state
    if (last.Cr, last.kappa) != (target.Cr, target.kappa) or not last.lam > target.lam:
        return                                   # the path stopped in C_r or κ̄, not in λ
    rules = EndRules(ds=0.02, p_stop=float(np.log(target.lam)), max_steps=TRANSITION_STEPS, steps_after_fold=3,
                     deadline=deadline)
    try:
        end = trace_to_end(CoupledBranch(problem, last, _branch_precond(level)), z, float(np.log(last.lam)), rules)
    except LINALG_ERRORS as e:
        end = None
        report.message = f"branch trace failed ({type(e).__name__}: {e})"
    finally:
        problem.set_state(last)
    if end is not None and end.status in PATH_STATUS_OF_END:
        report.status, report.lam_critical = PATH_STATUS_OF_END[end.status], end.lambda_s
        report.message = (f"the branch reaches contact (H_min -> 0) at lam={end.lambda_s:.6g} without turning"
                          if end.status == "contact" else f"the branch turns at a fold lam={end.lambda_s:.6g}" +
                          (f"; beyond it contact at lam={end.contact_beyond:.6g}" if end.contact_beyond else ""))
    elif end is not None and end.status == "slips":
        report.message = "pseudo-arclength continues the branch below the target lam: solve again from there"
    elif not report.message:
        report.message = "the branch trace could not classify the end; status from the path fit"
