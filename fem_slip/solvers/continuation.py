"""Reaching a state: a direct Newton solve from the Hertz-like guess, and when
that fails, natural-parameter continuation (in C_r, then log λ) with adaptive
steps and a secant predictor.

When the path cannot be continued (the step has shrunk below `min_step`), the
run ends with the last converged state and a status saying why:

* ``stick``  — H_min falls steeply towards zero: the gap closes, the particle
  sticks near λ_c (``report.lam_critical``, from ``fold_fit``);
* ``fold``   — the same steepening towards a finite H_min: a turning point at λ_c
  (both provisional: the driver traces the branch on by pseudo-arclength and
  replaces them by what it does, contact or a located fold);
* ``under_resolved`` — the gap closes for an impermeable particle at a neutral
  wall, which physically always slips: the film grid cannot resolve the
  outlet constriction (refine it);
* ``time_limit`` — the time budget (``SolverOptions.max_time``) ran out;
* otherwise the Newton status of the failed step (``max_iterations``,
  ``line_search_failed``, ``linear_solver_failed``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..params import State
from .newton import newton
from .precond import ReducedLU
from .report import SolverReport, residual_norm

MIN_STEP = 1e-3          # smallest continuation step (log λ, or fraction of the C_r range)
STEP_ITERATIONS = 20     # Newton iterations allowed per continuation step


@dataclass
class Start:
    """Where a solve starts (all optional):

    z0, state   a converged solution at `state` to continue from (sweeps);
    guess       a guess for a direct Newton solve (e.g. the prolonged
                coarse-grid solution), tried before the Hertz-like guess;
    path_guess  a callable giving a guess for the first state of the
                continuation path (e.g. its coarse-grid solution), or None;
    lam_start   the path starts at λ0 = lam_start.
    """
    z0: np.ndarray | None = None
    state: State | None = None
    guess: np.ndarray | None = None
    path_guess: Callable | None = None
    lam_start: float = 1.0


def solve_state(problem, state: State, start: Start | None = None, tol=1e-8, max_iterations=40,
                continuation=True, precond=None, deadline=None):
    """Steady state of `state` on `problem`. Returns (z, report); the problem is left at `state`
    (converged) or at the last converged state.

    From ``start.z0`` (at ``start.state``) a continuation walks to `state`; otherwise Newton
    from ``start.guess``, then from the Hertz-like guess, then (if `continuation`) the path
    neutral wall (λ0 = lam_start) → C_r → κ̄ → λ, its first state from ``start.path_guess`` or
    the Hertz-like guess. `precond`: a factory of the Newton preconditioner (default
    ``ReducedLU``). `deadline`: a ``time.monotonic()`` value after which the solve stops with
    status ``time_limit`` (and its last converged state)."""
    start = start or Start()
    z0, z0_state, guess = start.z0, start.state, start.guess
    report = SolverReport()
    pc = precond() if precond is not None else ReducedLU()
    if z0 is not None:
        problem.set_state(z0_state)
        return _walk(problem, z0, z0_state, state, tol, report, pc, max_iterations, deadline)
    for z_start in ([guess] if guess is not None else []) + [None]:
        problem.set_state(state)
        z_start = problem.initial_guess() if z_start is None else z_start
        z, rep = newton(problem, z_start, tol, max_iterations, precond=pc, deadline=deadline)
        report.merge(rep)
        if rep.converged:
            report.lam_reached = state.lam
            report.converged, report.status, report.residual = True, "converged", rep.residual
            return z, report
        pc.invalidate()
        if rep.status == "time_limit":
            break
    if not continuation or rep.status == "time_limit":
        report.status, report.residual = rep.status, rep.residual
        return z, report
    first = continuation_start(state, start.lam_start)
    zs = start.path_guess(first) if start.path_guess is not None else None
    problem.set_state(first)
    z, rep = newton(problem, problem.initial_guess() if zs is None else zs, tol, max_iterations,
                    precond=pc, deadline=deadline)
    report.merge(rep)
    if not rep.converged:
        report.status, report.residual = rep.status, rep.residual
        return z, report
    return _walk(problem, z, first, state, tol, report, pc, max_iterations, deadline)


def continuation_start(state: State, lam_start=1.0) -> State:
    """The first state of a continuation path: neutral wall, impermeable, at λ0 = lam_start
    (the path walks log λ down or up to the target: a strong flow that fails directly starts there too)."""
    return state.with_(lam=lam_start, Cr=0.0, kappa=0.0)


def _walk(problem, z, frm: State, to: State, tol, report, pc, max_iterations, deadline=None):
    """Continue a converged z at `frm` to `to`: C_r, then κ̄ (both linear), then λ (in log λ)."""
    cur = frm
    for stage in (dict(Cr=to.Cr), dict(kappa=to.kappa), dict(lam=to.lam)):
        target = cur.with_(**stage)
        if target != cur:
            z, cur, ok = _continue(problem, z, cur, target, tol, report, pc,
                                   min(max_iterations, STEP_ITERATIONS), deadline)
            if not ok:
                return z, report
    report.residual = residual_norm(problem.residual(z))
    report.converged = report.residual <= tol
    report.status = "converged" if report.converged else report.status
    return z, report


def _path(a: State, b: State):
    """State at t ∈ [0, 1] on the segment a → b (log λ, linear C_r and κ̄)."""
    def at(t):
        return a.with_(lam=float(a.lam ** (1 - t) * b.lam ** t),
                       Cr=a.Cr + t * (b.Cr - a.Cr), kappa=a.kappa + t * (b.kappa - a.kappa))
    scale = abs(np.log(b.lam / a.lam)) if a.lam != b.lam else 1.0   # t-units of one step
    return at, scale


def _continue(problem, z, a: State, b: State, tol, report, pc, max_iterations, deadline=None):
    """Natural-parameter continuation a → b with adaptive steps: (z, state reached, reached b?)."""
    at, scale = _path(a, b)
    t, step = 0.0, min(1.0, np.log(4.0) / scale)
    P, H = problem.fields(z)
    path = [(t, a, P, H)]
    while t < 1.0:
        t_next = min(1.0, t + step)
        s_next = at(t_next)
        zp = _predict(problem, path, t_next, s_next)
        problem.set_state(s_next)
        zt, rep = newton(problem, zp, tol, max_iterations, precond=pc, deadline=deadline)
        report.merge(rep)
        report.continuation_steps += 1
        if rep.status == "time_limit":         # out of time: stop at the last converged state
            problem.set_state(path[-1][1])
            report.status, report.residual = rep.status, rep.residual
            return z, path[-1][1], False
        if rep.converged:
            z, t = zt, t_next
            P, H = problem.fields(z)
            path.append((t, s_next, P, H))
            report.lam_reached = s_next.lam
            if rep.iterations <= 5:
                step = min(step * 1.5, np.log(10.0) / scale)
        else:
            step *= 0.5
            pc.invalidate()
            problem.set_state(path[-1][1])
            if step * scale < MIN_STEP:
                lam = np.array([p[1].lam for p in path])
                hmin = np.array([p[3].min() for p in path])
                fit = fold_fit(lam[-3:], hmin[-3:])
                report.status, report.residual = _status(lam, hmin, fit, rep.status, b), rep.residual
                report.lam_critical = None if fit is None else fit[0]
                return z, path[-1][1], False
    return z, b, True


def _predict(problem, path, t_next, s_next):
    """Secant predictor in t on (P, H) from the last two converged states; the first step keeps
    the elastic load λP (Hertz-like scaling in λ); a non-positive gap falls back to the last state."""
    t1, s1, P1, H1 = path[-1]
    if len(path) >= 2:
        t0, _, P0, H0 = path[-2]
        w = (t_next - t1) / (t1 - t0)
        P, H = P1 + w * (P1 - P0), H1 + w * (H1 - H0)
    else:
        P, H = P1.copy(), H1.copy()
        P[problem.grid.free] *= s1.lam / s_next.lam
    if H.min() <= 0.0:
        P, H = P1, H1
    problem.set_state(s_next)
    return problem.pack(P, H)


def _status(lam, hmin, fit, newton_status, target: State):
    """Why the continuation stopped (module docstring), from its converged (λ, H_min) and their fold fit."""
    if lam.size >= 2 and lam[-1] != lam[-2] and hmin[-1] < hmin[-2]:
        slope = np.log(hmin[-2] / hmin[-1]) / abs(np.log(lam[-2] / lam[-1]))
        if slope > 1.5:              # steeper than any slipping branch (≈ 0.5 … 1)
            if not target.permeable and not target.repulsive:
                return "under_resolved"
            h_f = 0.0 if fit is None else fit[1]
            return "stick" if h_f <= 0.25 * hmin[-1] else "fold"
    return newton_status


def fold_fit(lam, hmin):
    """(λ_c, H_f) of the turning point λ ≈ λ_c + β (H_min − H_f)² through the last three
    (λ, H_min) points of a path (H_f ≈ 0: sticking, H ∝ (λ − λ_c)^{1/2}); H_f = 0 with two
    points or no curvature; None if the data show no turning point."""
    lam, h = np.asarray(lam, float), np.asarray(hmin, float)
    if lam.size < 2 or np.ptp(lam) == 0 or np.ptp(h) <= 1e-12 * np.abs(h).max():
        return None
    if lam.size >= 3:
        c2, c1, c0 = np.polyfit(h, lam, 2)
        if c2 > 0:
            h_f = -c1 / (2 * c2)
            if h_f <= 0.0:                 # the gap reaches zero before the turning point
                return float(c0), 0.0
            if h_f < h.min():
                return float(c0 - c1**2 / (4 * c2)), float(h_f)
    a, c = np.polyfit(lam, h**2, 1)      # H² = a (λ − λ_c)
    return (float(-c / a), 0.0) if a > 0 else None
