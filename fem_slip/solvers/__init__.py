"""Solvers of the coupled system of ``fem_slip.model.coupled.CoupledProblem``:
``newton`` (Newton–GMRES), ``picard`` (the published fixed point),
``continuation`` (paths to hard states), ``precond`` (preconditioners behind
the protocol of ``precond.protocol``), ``report`` (how a solve ended)."""
