"""The sticking transition as a property of the solution branch.

From a converged strong-flow state the branch H(λ) is traced down in p = ln λ
by pseudo-arclength continuation (``solvers.arclength``), through turning
points. Where it ends decides what "sticking" means on that discretisation
(``arclength.classify``; docs/workflows.md, Sticking points):

* ``fold``    — the branch turns at a finite gap: a saddle-node at λ_f, below
                which no slipping state is nearby; the trace goes on past it
                to show the unstable branch (its contact λ, or a second fold:
                bistability, both reported);
* ``contact`` — H_min falls below `h_contact` without a turn: λ_s is H_min
                extrapolated linearly to zero from the last two branch points;
* ``slips``   — the branch reaches lam_min with an open gap;
* ``solver_failed`` — the continuation could not go on (its message says
                where): a failure of the solver, not a physical answer.

``stick_point`` repeats this on successive resolutions (film preset and its
cap mesh refined together) and estimates the error of λ_s and of the approach
exponent β (H_min − H_s ≈ A (λ − λ_s)^β on the stable branch within 10 % of
λ_s) from the last two levels. κ̄ = 0 is `slips` without a computation (no
sticking mechanism: docs/formulation.md §7).
"""
from __future__ import annotations

__all__ = ["StickSpec", "stick_point", "trace_level", "approach_exponent", "MESHES"]

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .. import driver
from ..model.grid import FilmGrid
from ..options import SolverOptions
from ..storage import atomic_write, json_text
from .branch_end import (MESHES, StickSpec, approach_exponent, branch_record,  # noqa: F401 (re-exported)
                         branch_end_point, level_line, same_engine, same_spec)
from .sticking_adaptive import adaptive_levels


def trace_level(spec: StickSpec, preset: str, cache=None) -> dict:
    """The branch on one resolution level: status, λ_s, the branch points."""
    return _trace_level(spec, preset, cache)[0]


def _trace_level(spec: StickSpec, preset: str, cache=None):
    """(``trace_level``'s record, its branch end (problem, last stable point) or None)."""
    t0 = time.perf_counter()
    grid = FilmGrid.preset(preset)
    pore = spec.pore_options()
    s0 = spec.state(min(spec.lam_start, grid.lam_max))
    res = driver.solve(s0, grid, SolverOptions(tol=1e-10), pore, cache=cache)
    out = {"preset": preset, "nodes": grid.size, "h": grid.h,
           "cap_dofs": None if res.darcy is None else res.darcy.volume_dofs,
           "darcy": None if res.darcy is None else asdict(res.darcy)}
    if not res.converged:
        return {**out, "status": "solver_failed", "lambda_s": None, "H_at_lambda_s": None,
                "message": f"the start state lam={s0.lam:g} did not converge ({res.report.status}); if the "
                           f"particle sticks above it, start the branch higher (lam_start, on the command line --lam-start, > {s0.lam:g})",
                "branch": [], "time_s": time.perf_counter() - t0}, None
    problem, precond = driver.branch_setup(grid, s0, pore, cache)
    rec = branch_record(problem, precond, s0, problem.pack(res.P.ravel(), res.H.ravel()), spec)
    return {**out, **rec.to_json(), "time_s": time.perf_counter() - t0}, branch_end_point(problem, rec)


def stick_point(spec: StickSpec, out_dir=None, log=print, cache=None, resume=False) -> dict:
    """λ_s on the levels of spec.levels (coarsest first), the error estimate from the last two;
    with spec.accuracy the levels stop once two successive ones agree to it; mesh="adaptive":
    refined levels (``sticking_adaptive``).

    Parameters
    ----------
    spec : StickSpec
        What to compute
    out_dir : str, Path or None
        Where stick.json, branch.csv and stick.png go (None: nowhere)
    log : callable
        Receives one line per level
    cache : driver.Cache or None
        Problems and maps (None: the driver's)
    resume : bool
        Return out_dir's stick.json instead when it was written for the same spec

    Returns
    -------
    dict
        The stick.json content: ``status`` (fold | contact | slips |
        solver_failed), ``lambda_s``, ``lambda_s_error``, ``beta``,
        ``beta_error``, ``H_at_lambda_s`` [h0], ``levels`` (one record each),
        ``accuracy_requested``, ``accuracy_reached`` (whether two levels
        agreed before the finest), ``message``, ``spec``, ``note``.
    """
    if resume and out_dir is not None and (Path(out_dir) / "stick.json").exists():
        try:
            doc = json.loads((Path(out_dir) / "stick.json").read_text())
        except ValueError:
            doc = {}                 # unreadable (a run killed while writing it was not: atomic): computed anew
        if (doc and same_spec(doc.get("spec", {}), spec) and same_engine(doc, spec)
                and doc.get("status", "solver_failed") != "solver_failed"):
            return doc
    doc, levels, _ = compute(spec, log, cache)
    _write(out_dir, doc, levels)
    return doc


def compute(spec: StickSpec, log=print, cache=None, deadline=None) -> tuple[dict, list, tuple | None]:
    """(the stick.json content, the level records with their branches, the branch end) of `spec`,
    written nowhere; the branch end is (problem, BranchPoint) of the answering level's last stable
    point — the slipping state nearest to sticking — or None (κ̄ = 0, no traced branch).
    `deadline` (``time.monotonic()``): refined levels stop being added once it has passed."""
    if spec.kappa == 0.0:
        doc = {"status": "slips", "lambda_s": None, "lambda_s_error": None, "beta": None, "beta_error": None,
               "H_at_lambda_s": None, "levels": [], "spec": asdict(spec),
               "message": "impermeable particle: no pore flow drains the film, the gap stays open "
                          "(docs/formulation.md §7); nothing computed"}
        return doc, [], None
    end = None
    if spec.mesh == "adaptive":
        levels, reached, err, end = adaptive_levels(spec, log, deadline)
        note = ("lambda_s_error: the estimated error of the last level (geometric remainder and node-count "
                "Richardson of the level sequence, solvers.adaptive.estimate)")
    else:
        levels, reached = [], None
        for preset in spec.levels:
            if deadline is not None and levels and time.monotonic() > deadline:
                reached = False          # cut short: the levels so far, the request not met
                break
            lev, end = _trace_level(spec, preset, cache)      # the answer is the last level's, its end too
            levels.append(lev)
            log(level_line(lev))
            if spec.accuracy is not None and len(levels) > 1:
                a, b = levels[-2]["lambda_s"], lev["lambda_s"]
                reached = (a is None and b is None) or (a is not None and b is not None and
                                                       abs(b - a) <= spec.accuracy * abs(b))
                if reached:
                    break
        err = None
        if len(levels) > 1 and levels[-1]["lambda_s"] is not None and levels[-2]["lambda_s"] is not None:
            err = abs(levels[-1]["lambda_s"] - levels[-2]["lambda_s"])
        note = "lambda_s_error: |difference of the last two levels| (no finer level behind it)"
    # a refined level that failed (its record says why) leaves the last level that did not as the answer
    done = [lev for lev in levels if lev["status"] != "solver_failed"]
    answering = done if spec.mesh == "adaptive" and done else levels
    fin = answering[-1]
    prev = answering[-2] if len(answering) > 1 else None
    beta_err = fin.get("beta_error")
    if beta_err is not None and prev is not None and prev.get("beta") is not None:
        beta_err = float(np.hypot(beta_err, fin["beta"] - prev["beta"]))
    doc = {"status": fin["status"], "lambda_s": fin["lambda_s"], "lambda_s_error": err,
           "beta": fin.get("beta"), "beta_error": beta_err, "H_at_lambda_s": fin["H_at_lambda_s"],
           "levels": [{k: v for k, v in lev.items() if k != "branch"} for lev in levels],
           "accuracy_requested": spec.accuracy, "accuracy_reached": reached,
           "message": "; ".join(f"{lev['preset']}: {lev['message']}" for lev in levels
                                if lev["status"] == "solver_failed" and lev.get("message")),
           "darcy": fin.get("darcy"), "spec": asdict(spec), "note": note}
    return doc, levels, end


def _write(out_dir, doc, levels):
    if out_dir is None:
        return
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "stick.json", json_text(doc))
    rows = ["level,lam,H_min,dp_ds"] + [f"{lev['preset']},{b['lam']:.10g},{b['H_min']:.10g},{b['dp_ds']:.6g}"
                                        for lev in levels for b in lev["branch"]]
    atomic_write(out / "branch.csv", "\n".join(rows) + "\n")
    if any(lev.get("branch") for lev in levels):      # (a level failed at its start state has none)
        _figure(out / "stick.png", levels)


def _figure(path, levels):
    from .figures import _plt, _save
    fig, ax = _plt().subplots(figsize=(6.5, 4.5))
    for lev in (lev for lev in levels if lev.get("branch")):
        lam = [b["lam"] for b in lev["branch"]]
        h = [b["H_min"] for b in lev["branch"]]
        line, = ax.plot(lam, h, ".-", ms=3, label=f"{lev['preset']}: {lev['status']}")
        if lev["status"] == "fold":
            ax.plot(lev["lambda_s"], lev["H_at_lambda_s"], "o", color=line.get_color(), mfc="none", ms=9)
        elif lev["status"] == "contact":
            ax.axvline(lev["lambda_s"], color=line.get_color(), lw=0.8, ls=":")
    ax.set(xscale="log", yscale="log", xlabel="λ", ylabel="H_min [h0]",
           title="solution branch (pseudo-arclength); ○ fold, ┆ contact")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    _save(fig, path)
