"""The sticking transition as a property of the solution branch.

From a converged strong-flow state the branch H(λ) is traced down in
p = ln λ by pseudo-arclength continuation (``solvers.arclength``), which
passes through turning points. Where it ends decides what "sticking" means
on that discretisation:

* ``fold``    — the branch turns (the tangent's λ-component changes sign) at
                a finite gap: a saddle-node at λ_f, located by the extended
                system; below λ_f there is no slipping state nearby. The
                trace goes on past the fold to show the unstable branch
                (its contact λ, or a second fold: bistability, both reported);
* ``contact`` — H_min → 0 along the branch without a turn (below
                `h_contact`): λ_s is the contact λ, extrapolated linearly in
                H_min to zero from the last two branch points;
* ``slips``   — the branch reaches lam_min with an open gap;
* ``solver_failed`` — the continuation could not go on (its message says
                where): a failure of the solver, not a physical answer.

``stick_point`` repeats this on successive resolution levels (film preset
and its cap mesh refined together) and estimates the error of λ_s and of the
approach exponent β (H_min − H_s ≈ A (λ − λ_s)^β, fitted to the stable
branch within 10 % of λ_s) from the last two levels. An impermeable particle
has no sticking mechanism (docs/formulation.md §7): κ̄ = 0 is `slips`
without a computation.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .. import driver
from ..model.grid import FilmGrid
from ..options import PoreFlowOptions, SolverOptions
from ..params import ParameterError, State
from ..solvers.arclength import CoupledBranch, classify, trace
from ..storage import atomic_write

STATUSES = ("fold", "contact", "slips", "solver_failed")
MESHES = ("presets", "adaptive")


@dataclass(frozen=True)
class StickSpec:
    """A sticking-point computation: the particle (κ̄, C_r, L_r, R/h0), the
    λ range (the branch starts at lam_start, converged directly, and is
    followed down to lam_min), the pore-flow engine and degree, the
    resolution levels (film presets, coarsest first; each uses the cap preset
    of its name) and the contact threshold h_contact [h0]."""
    kappa: float
    Cr: float = 0.0
    Lr: float = 0.1
    R_over_h0: float = 10.0
    lam_start: float = 1.0
    lam_min: float = 1e-3
    darcy: str = "fem"
    degree: int = 1
    levels: tuple = ("coarse", "default")
    h_contact: float = 1e-4
    max_steps: int = 400
    accuracy: float | None = None   # stop refining once successive levels agree to this (relative)
    mesh: str = "presets"           # presets (the film presets of `levels`, each with its cap) |
    #                                 adaptive (quadtrees refined on the approach, half-space map; needs accuracy)

    def __post_init__(self):
        State(lam=self.lam_start, kappa=self.kappa, Cr=self.Cr, Lr=self.Lr, R_over_h0=self.R_over_h0)
        State(lam=self.lam_min)
        if not self.lam_min < self.lam_start:
            raise ParameterError(f"lam_min={self.lam_min!r} is out of range; valid range: lam_min < lam_start "
                                 f"= {self.lam_start!r}")
        if not self.levels:
            raise ParameterError("levels=() is out of range; valid: one or more film presets")
        for name in self.levels:
            FilmGrid.preset(name)
        if not (np.isfinite(self.h_contact) and 0 < self.h_contact < 0.1):
            raise ParameterError(f"h_contact={self.h_contact!r} is out of range; valid range: 0 < h_contact < 0.1")
        PoreFlowOptions(engine=self.darcy, degree=self.degree)
        if self.accuracy is not None and not (np.isfinite(self.accuracy) and 0 < self.accuracy < 1):
            raise ParameterError(f"accuracy={self.accuracy!r} is out of range; valid range: 0 < accuracy < 1")
        if self.mesh not in MESHES:
            raise ParameterError(f"mesh={self.mesh!r} is unknown; valid: {', '.join(MESHES)}")
        if self.mesh == "adaptive" and self.accuracy is None:
            raise ParameterError("mesh='adaptive' needs accuracy= (0 < accuracy < 1): it refines until λ_s "
                                 "is estimated to that relative error")

    def state(self, lam) -> State:
        return State(lam=float(lam), kappa=self.kappa, Cr=self.Cr, Lr=self.Lr, R_over_h0=self.R_over_h0)


def approach_exponent(lam, gap, lam_s, h_s, window=0.1):
    """β and its standard error from H − H_s ≈ A (λ − λ_s)^β on the points
    with 0 < λ − λ_s ≤ window λ_s (log-log least squares); (None, None, n)
    with fewer than three points."""
    lam, gap = np.asarray(lam), np.asarray(gap) - h_s
    m = (lam - lam_s > 0) & (lam - lam_s <= window * lam_s) & (gap > 0)
    n = int(m.sum())
    if n < 3:
        return None, None, n
    x, y = np.log(lam[m] - lam_s), np.log(gap[m])
    A = np.column_stack([x, np.ones(n)])
    coef, res, *_ = np.linalg.lstsq(A, y, rcond=None)
    dof = max(n - 2, 1)
    s2 = float(res[0]) / dof if res.size else 0.0
    cov = s2 * np.linalg.inv(A.T @ A)
    return float(coef[0]), float(np.sqrt(cov[0, 0])), n


BETA_WINDOW = 0.1        # β is fitted on the stable branch within this fraction of λ_s
BETA_POINTS = 10         # branch points the window is resampled with


def _window(prob, stable_points, lam_s, h_contact, gap_min):
    """Extra stable-branch points inside (λ_s, (1 + BETA_WINDOW) λ_s]: the
    branch re-traced from the last point above the window with arclength steps
    of a tenth of the window, stopping at a turn or at contact. (λ, H_min)."""
    above = [q for q in stable_points if np.exp(q.p) > (1 + BETA_WINDOW) * lam_s]
    if not above:
        return np.array([]), np.array([])
    q0 = above[-1]
    step = np.log(1 + BETA_WINDOW) / BETA_POINTS
    b = trace(prob, q0.z, q0.p, ds=step, direction=-1.0, max_steps=4 * BETA_POINTS, ds_max=step,
              admissible=lambda z, p: gap_min(z, p) > 0.0,
              stop=lambda q: q.tangent[-1] > 0 or gap_min(q.z, q.p) < h_contact or np.exp(q.p) <= lam_s)
    pts = [q for q in b.points[1:] if q.tangent[-1] < 0 and np.exp(q.p) > lam_s]
    return np.exp([q.p for q in pts]), np.array([gap_min(q.z, q.p) for q in pts])


def trace_level(spec: StickSpec, preset: str, cache=None) -> dict:
    """The branch on one resolution level: status, λ_s, the branch points."""
    t0 = time.perf_counter()
    grid = FilmGrid.preset(preset)
    pore = PoreFlowOptions(engine=spec.darcy, degree=spec.degree)
    s0 = spec.state(min(spec.lam_start, grid.lam_max))
    res = driver.solve(s0, grid, SolverOptions(tol=1e-10), pore, cache=cache)
    out = {"preset": preset, "nodes": grid.size, "h": grid.h,
           "cap_dofs": None if res.darcy is None else res.darcy.volume_dofs}
    if not res.converged:
        return {**out, "status": "solver_failed", "lambda_s": None, "H_at_lambda_s": None,
                "message": f"the start state lam={s0.lam:g} did not converge ({res.report.status})",
                "branch": [], "time_s": time.perf_counter() - t0}
    problem, precond = driver.branch_setup(grid, s0, pore, cache)
    prob = CoupledBranch(problem, s0, precond)
    z0 = problem.pack(res.P.ravel(), res.H.ravel())
    rec = branch_record(prob, z0, np.log(s0.lam), spec, ds=0.1, ds_max=0.3)
    rec.pop("_points")
    return {**out, **rec, "time_s": time.perf_counter() - t0}


def branch_record(prob, z0, p0, spec: StickSpec, ds, ds_max, window=True) -> dict:
    """Trace the branch of `prob` (a CoupledBranch in ln λ) down from the
    solution (z0, p0) and say how it ends: status, λ_s, H_min there, what
    lies beyond a fold, β on the stable branch (resampled inside the β window
    when `window`), the located folds and the branch points."""
    def gap_min(z, p):
        return float(prob.gap(z, p).min())

    branch = trace(prob, z0, p0, ds=ds, direction=-1.0, p_stop=np.log(spec.lam_min),
                   max_steps=spec.max_steps, admissible=lambda z, p: gap_min(z, p) > 0.0,
                   stop=lambda q: gap_min(q.z, q.p) < spec.h_contact, steps_after_fold=8, ds_max=ds_max)
    gaps = np.array([gap_min(q.z, q.p) for q in branch.points])
    if not branch.points:
        return {"status": "solver_failed", "lambda_s": None, "H_at_lambda_s": None, "beta": None,
                "beta_error": None, "beta_points": 0, "folds": [], "trace_status": branch.status,
                "message": branch.message, "branch": [], "_points": []}
    status, lam_s, h_s, beyond = classify(branch, gaps, spec.h_contact, np.log(spec.lam_min))
    if status == "fold":
        f = branch.folds[0]
        h_s = gap_min(f.z, f.p)
    lam = np.exp(branch.p)
    # the stable part: before the first fold (where the λ-component first turns)
    stable = len(lam)
    for i, q in enumerate(branch.points[1:], 1):
        if q.tangent[-1] > 0:
            stable = i
            break
    beta = beta_err = None
    n_beta = 0
    if lam_s is not None:
        lam_w, gap_w = (_window(prob, branch.points[:stable], lam_s, spec.h_contact, gap_min) if window
                        else (np.array([]), np.array([])))
        beta, beta_err, n_beta = approach_exponent(np.concatenate([lam[:stable], lam_w]),
                                                   np.concatenate([gaps[:stable], gap_w]), lam_s, h_s or 0.0)
    return {"status": status, "lambda_s": lam_s, "H_at_lambda_s": h_s, **beyond,
            "beta": beta, "beta_error": beta_err, "beta_points": n_beta,
            "folds": [{"lambda": float(np.exp(f.p)), "converged": bool(f.converged), "method": f.method,
                       "residual": float(f.residual), "iterations": int(f.iterations)} for f in branch.folds],
            "trace_status": branch.status, "message": branch.message,
            "branch": [{"lam": float(a), "H_min": float(b), "dp_ds": float(q.tangent[-1])}
                       for a, b, q in zip(lam, gaps, branch.points)],
            "_points": branch.points}           # for the caller to continue from (not JSON: pop it)


def stick_point(spec: StickSpec, out_dir=None, log=print, cache=None, resume=False) -> dict:
    """λ_s on the levels of spec.levels (coarsest first), with the error
    estimate from the last two; with spec.accuracy the levels stop as soon as
    two successive ones agree to it (relative; ``accuracy_reached`` says
    whether they did before the finest level); mesh="adaptive": refined
    levels (``sticking_adaptive``). Writes stick.json, branch.csv and
    stick.png into out_dir; `resume`: return out_dir's stick.json instead
    when it was written for the same spec."""
    if resume and out_dir is not None and (Path(out_dir) / "stick.json").exists():
        doc = json.loads((Path(out_dir) / "stick.json").read_text())
        if doc.get("spec") == json.loads(json.dumps(asdict(spec))):
            return doc
    if spec.kappa == 0.0:
        doc = {"status": "slips", "lambda_s": None, "lambda_s_error": None, "beta": None, "beta_error": None,
               "H_at_lambda_s": None, "levels": [], "spec": asdict(spec),
               "message": "impermeable particle: no pore flow drains the film, the gap stays open "
                          "(docs/formulation.md §7); nothing computed"}
        _write(out_dir, doc, [])
        return doc
    if spec.mesh == "adaptive":
        from .sticking_adaptive import adaptive_levels
        levels, reached, err = adaptive_levels(spec, log)
        note = ("lambda_s_error: the estimated error of the last level (geometric remainder and node-count "
                "Richardson of the level sequence, solvers.adaptive.estimate)")
    else:
        levels, reached = [], None
        for preset in spec.levels:
            lev = trace_level(spec, preset, cache)
            levels.append(lev)
            log(f"level    {preset:<8s} {lev['status']:<13s} lambda_s={_f(lev['lambda_s'])} "
                f"H={_f(lev['H_at_lambda_s'])} beta={_f(lev.get('beta'))} "
                f"({len(lev['branch'])} branch points, {lev['time_s']:.1f} s)")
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
    fin = levels[-1]
    beta_err = fin.get("beta_error")
    if beta_err is not None and len(levels) > 1 and levels[-2].get("beta") is not None:
        beta_err = float(np.hypot(beta_err, fin["beta"] - levels[-2]["beta"]))
    doc = {"status": fin["status"], "lambda_s": fin["lambda_s"], "lambda_s_error": err,
           "beta": fin.get("beta"), "beta_error": beta_err, "H_at_lambda_s": fin["H_at_lambda_s"],
           "levels": [{k: v for k, v in lev.items() if k != "branch"} for lev in levels],
           "accuracy_requested": spec.accuracy, "accuracy_reached": reached,
           "spec": asdict(spec), "note": note}
    _write(out_dir, doc, levels)
    return doc


def _f(v):
    return "–" if v is None else f"{v:.6g}"


def _write(out_dir, doc, levels):
    if out_dir is None:
        return
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "stick.json", json.dumps(doc, indent=1))
    rows = ["level,lam,H_min,dp_ds"] + [f"{lev['preset']},{b['lam']:.10g},{b['H_min']:.10g},{b['dp_ds']:.6g}"
                                        for lev in levels for b in lev["branch"]]
    atomic_write(out / "branch.csv", "\n".join(rows) + "\n")
    if levels:
        _figure(out / "stick.png", levels)


def _figure(path, levels):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for lev in levels:
        lam = [b["lam"] for b in lev["branch"]]
        h = [b["H_min"] for b in lev["branch"]]
        line, = ax.plot(lam, h, ".-", ms=3, label=f"{lev['preset']}: {lev['status']}")
        if lev["status"] == "fold":
            ax.plot(lev["lambda_s"], lev["H_at_lambda_s"], "o", color=line.get_color(), mfc="none", ms=9)
        elif lev["status"] == "contact":
            ax.axvline(lev["lambda_s"], color=line.get_color(), lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("λ")
    ax.set_ylabel("H_min [h0]")
    ax.set_title("solution branch (pseudo-arclength); ○ fold, ┆ contact")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
