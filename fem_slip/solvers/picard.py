"""The published fixed-point scheme — the baseline every benchmark compares against.

One iteration, as published (docs/formulation.md §8), on Newton's FE film, FFT
convolution and pore-flow map (only the nonlinear solver differs):

  1. pore flow: every `pore_every`-th iteration, b = c (D P + d0) from the
     current P (κ̄ > 0 only);
  2. film: the Reynolds equation is linear in P for a given gap, solve
     A(H) P = −f(H) − b exactly (sparse LU of the H³ stiffness);
  3. deflection: U_Z* = K(λ P + P_r(H)), under-relaxed
     U_Z ← (1 − ω) U_Z + ω U_Z*, and H = H_rigid + U_Z.

Stopping rules (`rule`):
  * ``published``: the pressure change max|ΔP| / max|P| < 1e-7, or drag and lift
    steady to 5 decimals (relative change < 1e-5) between iterations;
  * ``residual`` (default, for like-for-like benchmarks): the full-system
    residual of ``CoupledProblem`` ≤ tol, the rule Newton uses.
The report carries the final full-system residual: a published-rule state is judged on Newton's scale.
"""
from __future__ import annotations

import time

import numpy as np

from ..model.film import sparse_lu
from .report import SolverReport, residual_norm

STAGNATION = 1000       # iterations without a new best residual → "stagnated" (residual rule)
PRESSURE_CHANGE = 1e-7
FORCE_DIGITS = 1e-5


def picard(problem, z0, tol=1e-8, omega=0.1, pore_every=2, max_iterations=20000,
           rule="residual", report=None, deadline=None):
    """Fixed-point iteration from z0 at the problem's state. Returns (z, report);
    status converged | max_iterations | diverged (gap ≤ 0 or non-finite) |
    stagnated (residual rule: no new best residual in STAGNATION iterations) |
    time_limit (``time.monotonic()`` passed `deadline`)."""
    if rule not in ("residual", "published"):
        raise ValueError(f"rule={rule!r} is unknown; valid: residual, published")
    if not 0.0 < omega <= 1.0:
        raise ValueError(f"omega={omega!r} is out of range; valid range: 0 < omega <= 1")
    s, g, film = problem.state, problem.grid, problem.film
    f = g.free
    report = report or SolverReport()
    P, H = problem.fields(z0)
    U = H - problem.H_rigid
    b = problem.pore_load(P)
    forces_old = None
    best, k_best = np.inf, 0
    for k in range(1, max_iterations + 1):
        if deadline is not None and time.monotonic() > deadline:
            report.status = "time_limit"
            break
        if s.permeable and k % pore_every == 0:
            b = problem.pore_load(P)
        film.set_fields(P, H)
        r = film.residual() + b
        A = film.jacobian_P()[f][:, f]
        P_new = P.copy()
        P_new[f] -= sparse_lu(A).solve(r[f])      # exact: (R) is linear in P
        dP = np.abs(P_new - P).max() / max(np.abs(P_new).max(), 1e-300)
        P = P_new
        U = (1.0 - omega) * U + omega * problem.deflection(P, H)
        H = problem.H_rigid + U
        report.iterations = k
        if not np.all(np.isfinite(H)) or H.min() <= 0.0:
            report.status = "diverged"
            break
        z = problem.pack(P, H)
        if rule == "residual":
            rn = residual_norm(problem.residual(z))
            report.history.append(rn)
            if rn <= tol:
                report.status = "converged"
                break
            if rn < best:
                best, k_best = rn, k
            elif k - k_best > STAGNATION:
                report.status = "stagnated"      # oscillating: no new best residual for a long time
                break
        else:
            obs = problem.observables.evaluate(P, H, problem.film.flux_field(b), s.R_over_h0)
            forces = np.array([obs.F_D, obs.F_L])
            steady = forces_old is not None and np.all(
                np.abs(forces - forces_old) <= FORCE_DIGITS * np.abs(forces))
            forces_old = forces
            if dP < PRESSURE_CHANGE or steady:
                report.status = "converged"
                break
    z = problem.pack(P, H)
    report.residual = residual_norm(problem.residual(z)) if np.all(np.isfinite(H)) else np.inf
    report.converged = report.status == "converged"
    return z, report
