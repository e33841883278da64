"""The sticking point on locally refined film grids (``stick-point --accuracy``).

On uniform presets λ_s moves by ~15 % per level (the closing outlet
constriction is a few grid steps wide; benchmarks/results/sticking.md). Here
each level (``solvers.levels``) is a quadtree over the `default` preset,
refined at a state on the approach to sticking, and the branch is traced on
it by pseudo-arclength (``branch_end.branch_record``); pore flow by the
engine of ``StickSpec.darcy``: the half-space DtN map (default), or the FEM on
caps refined with each level's film (``adaptive.LevelSolver``).

Level 0 is the uniform root, traced down from lam_start. Level k ≥ 1:

1. *Anchor*: the state at λ_a = (1 + m_k) λ_s,k−1 on level k−1 (Newton from
   the nearest branch point above it), m_1 = ANCHOR_MARGIN, then m_k =
   clip(3 |Δλ_s| / λ_s, ANCHOR_MIN, ANCHOR_MARGIN): close enough to sticking
   for the constriction to be as thin as on the approach, far enough for the
   state to exist on the finer grid (λ_s falls under refinement).
2. *Refine at the anchor*: up to PASSES passes of ``adaptive.refined_grid`` at
   τ_k (τ_1 = adaptive.TAU_PATH, halved per level and until the grid has
   ≥ adaptive.GROWTH × the last's nodes), each followed by Newton from the
   exactly interpolated state.
3. *Trace* from the anchor down in arclength steps of a tenth of ln(1 + m_k)
   (the ≥ 6 stable points within 10 % of λ_s that β needs) to the fold,
   contact or lam_min.

A refined level that fails (anchor, Newton or trace) is kept as a
`solver_failed` record saying why and the levels stop: the answer is the last
level that did not fail, accuracy not reached.
A level that slips (reaches lam_min) is checked once: the next level is
anchored at (1 + ANCHOR_MARGIN) lam_min and refined there; if it slips too,
`slips` stands (accuracy reached: λ_s has no error to estimate), if it sticks
the levels go on from its λ_s.

λ_s's error estimate is ``adaptive.estimate`` of the level sequence (order 1);
levels stop when it is ≤ accuracy · λ_s after adaptive.MIN_LEVELS levels.
"""
from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from .. import limits
from ..model.grid import FilmGrid
from ..model.quadtree import QuadGrid
from ..solvers import adaptive
from ..solvers.levels import Level
from ..solvers.report import SolverReport
from .branch_end import StickSpec, branch_end_point, branch_record, level_line, stable_part

ANCHOR_MARGIN = 0.1      # first refined level's anchor: 10 % above the root level's λ_s
ANCHOR_MIN = 0.02
PASSES = 3               # refinement passes at one threshold (each splits a marked leaf once)
MAX_RESOLUTIONS = 7      # resolutions of one stick-point (each a refined grid and its branch)
STEPS_TO_STICK = 10      # arclength steps from the anchor to λ_s (about)
# [s] budget of one level's anchor solve and of its refinement solves (a failing one takes
# 335 s near C_r*, the successful ones < 60 s)
ANCHOR_TIME = 180.0
# the FEM pore flow builds a cap mesh and its factorisation per refinement pass and does a 3D solve
# per GMRES iteration: a successful anchor refinement took 195 s (P2, κ̄ = 2.07e-3, level 2), and
# one at level 3 did not finish within 900 s on a loaded machine (κ̄ = 2.07e-4)
ANCHOR_TIME_FEM = 1800.0
FAILED_REFINEMENT = "refinement at the anchor did not converge"
PASS_TOL = 1e-6          # Newton tolerance of a refinement pass (FEM: the kept grid is polished after)


def adaptive_levels(spec: StickSpec, log=print, deadline=None):
    """(levels, accuracy reached, λ_s error estimate, branch end) on refined quadtrees; the branch
    end is (problem, the last stable branch point) of the last level that did not fail, or None."""
    root = FilmGrid.preset("default")
    # the bordered solves near contact need the whole near-field LU as smoother with repulsion
    # (at C_r = 0 the incomplete one, the exact one where a bordered solve fails with it fresh:
    # CoupledBranch.escalate); the near-field LU, not the quadtree cycle: at the contact a cycle
    # takes as many iterations at 2–3× the work (κ̄ = 2.07e-4, accuracy 0.02, all-tangent traces:
    # 474 s against 192 s, and a level-3 anchor that did not converge)
    sv = adaptive.LevelSolver(root, 1e-9, 40, None, permeable=spec.kappa > 0, full_smoother=spec.Cr > 0,
                              pore=spec.pore_options(), R_over_h0=spec.R_over_h0, precond="near")
    rep = SolverReport()
    t0 = time.perf_counter()
    pb, pc = sv.problem(QuadGrid.uniform(root.L, root.n, root.symmetric, name="adaptive"))
    s0 = spec.state(min(spec.lam_start, root.lam_max))
    pb.set_state(s0)
    z, r = sv.newton(pb, pc, pb.initial_guess(), rep)
    if not r.converged:
        return [_failed(pb, 0, t0, f"the start state lam={s0.lam:g} did not converge ({r.status}); if the "
                        f"particle sticks above it, start the branch higher (lam_start, on the command line --lam-start, > {s0.lam:g})")], False, None, None
    rec = branch_record(pb, pc, s0, z, spec)
    levels, points = [_level(pb, 0, None, s0.lam, rec.to_json(), t0)], rec.points
    end = branch_end_point(pb, rec)
    log(level_line(levels[0]))
    tau, reached, err = adaptive.TAU_PATH, False, None
    cap = (lambda t: t if deadline is None else min(t, deadline))     # a level's budget, within the caller's
    for k in range(1, MAX_RESOLUTIONS):
        prev = levels[-1]
        if prev["status"] == "solver_failed":
            break
        t0 = time.perf_counter()
        if prev["lambda_s"] is None:
            # slips: confirmed once a refined level, anchored just above lam_min, slips too
            if k > 1:
                reached = True
                break
            lam_s, m = spec.lam_min, ANCHOR_MARGIN
        else:
            lam_s = prev["lambda_s"]
            before = levels[-2]["lambda_s"] if k > 1 else None
            m = (ANCHOR_MARGIN if before is None else
                 float(np.clip(3 * abs(lam_s - before) / lam_s, ANCHOR_MIN, ANCHOR_MARGIN)))
        budget = ANCHOR_TIME_FEM if sv.pore.engine == "fem" else ANCHOR_TIME
        sv.deadline = cap(time.monotonic() + budget)
        anchor = _anchor(sv, pb, pc, points, spec, (1 + m) * lam_s, rep)
        if anchor is None:
            levels.append(_failed(pb, k, t0, f"no converged anchor state above lambda = {(1 + m) * lam_s:.6g}"))
            break
        state, z = anchor
        sv.deadline = cap(time.monotonic() + budget)
        out = _refine(sv, pb, pc, z, state, tau, rep)
        sv.deadline = None
        if out[0] is None:          # the record names the grid Newton failed on (or the last built)
            levels.append(_failed(out[1], k, t0, out[2]))
            break
        pb, pc, z, tau = out
        if pb.grid.size > adaptive.MAX_NODES:
            break
        ds = np.log(1 + m) / STEPS_TO_STICK
        rec = branch_record(pb, pc, state, z, spec, ds=ds, ds_max=2 * ds, window=False)
        lev, points = _level(pb, k, tau, state.lam, rec.to_json(), t0), rec.points
        levels.append(lev)
        tau /= 2
        err = _error(levels)
        lev["lambda_s_error"] = err
        log(level_line(lev))
        if lev["status"] == "solver_failed":
            break
        end = branch_end_point(pb, rec)     # the answering level's own (λ_s is the last level's that did not fail)
        if k >= adaptive.MIN_LEVELS - 1 and err is not None and err <= spec.accuracy * lev["lambda_s"]:
            reached = True
            break
        if deadline is not None and time.monotonic() > deadline:
            break
    return levels, reached, err, end


def _error(levels):
    """``adaptive.estimate`` of the λ_s sequence of the converged levels."""
    ok = [L for L in levels if L["lambda_s"] is not None]         # failed levels have none
    if len(ok) < 2:
        return None
    return float(adaptive.estimate([L["lambda_s"] for L in ok], [L["nodes"] for L in ok]))


def _anchor(sv, pb, pc, points, spec, lam_a, rep):
    """(state, z) at λ_a on the current grid: Newton from the nearest stable branch point above
    λ_a (its pressure rescaled to keep the load λP), else that point; None without one."""
    above = [q for q in stable_part(points) if np.exp(q.p) >= lam_a]
    if not above:
        return None
    q, state = above[-1], spec.state(lam_a)
    lam_q = float(np.exp(q.p))
    pc.invalidate()
    z, r = sv.newton(pb, pc, adaptive.same_load(pb, q.z, spec.state(lam_q), state), rep)
    if r.converged:
        return state, z
    state = spec.state(lam_q)
    pb.set_state(state)
    pc.invalidate()
    return state, q.z


def _refine(sv, pb, pc, z, state, tau, rep):
    """Refinement passes at the anchor (module docstring, 2.): (problem, preconditioner, z,
    τ used), or (None, the problem Newton failed on or the last built, why) when Newton fails on a
    refined grid or the next grid is over the memory limit. A pass only places the next one's
    leaves: with the FEM pore flow (each Newton iteration 3D solves) it is solved to PASS_TOL
    only, the grid kept to the solver's tolerance."""
    n0, start = pb.grid.size, pb
    pass_tol = max(sv.tol, PASS_TOL) if sv.pore.engine == "fem" else sv.tol
    while True:
        cur, cur_pc, cur_z = pb, pc, z
        for _ in range(PASSES):
            nxt = adaptive.refined_grid(cur, cur_z, tau, state)
            if nxt is None:
                break
            try:
                cur, cur_pc, cur_z, r = sv.solve_refined(nxt, state, rep, tol=pass_tol)
            except MemoryError as e:     # the level before this one stays the answer
                return None, cur, f"memory_limit: {limits.memory_error_text(e)}"
            if not r.converged:
                return None, cur, FAILED_REFINEMENT
        if cur.grid.size >= adaptive.GROWTH * n0 or tau < adaptive.TAU_MIN:
            if cur is not start and pass_tol > sv.tol:
                cur_z, r = sv.newton(cur, cur_pc, cur_z, rep)
                if not r.converged:
                    return None, cur, FAILED_REFINEMENT
            return cur, cur_pc, cur_z, tau
        pb, pc, z = cur, cur_pc, cur_z
        tau /= 2


def _level(pb, k, tau, lam_anchor, rec, t0) -> dict:
    """Record of refined level k: its ``Level`` (grid, τ, time), anchor λ, branch record."""
    L = Level(pb.grid, tau=tau, time_s=time.perf_counter() - t0)
    info = None if pb.darcy is None else pb.darcy.info
    return {"preset": f"adaptive {k}", "nodes": L.nodes, "h": float(L.grid.h), "h_max": float(L.grid.h_max),
            "cap_dofs": info.volume_dofs if info is not None and info.volume_dofs else None,
            "darcy": None if info is None else asdict(info),
            "tau": L.tau, "anchor_lambda": float(lam_anchor), **rec, "time_s": L.time_s}


def _failed(pb, k, t0, message) -> dict:
    return _level(pb, k, None, float("nan"), {"status": "solver_failed", "lambda_s": None,
                                              "H_at_lambda_s": None, "branch": [], "message": message}, t0)

