"""How a traced solution branch ends, as data: the sticking-point request
(``StickSpec``), the trace of one branch and its classification
(``branch_record``: fold | contact | slips | solver_failed, λ_s, H_min there,
β on the stable branch). Used by ``sticking`` (uniform preset levels) and
``sticking_adaptive`` (refined levels); docs/workflows.md.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields

import numpy as np

from .. import driver
from ..model.grid import FilmGrid
from ..options import PoreFlowOptions
from ..params import ParameterError, ParticleSpec, check_accuracy
from ..solvers.arclength import classify, trace

STATUSES = ("fold", "contact", "slips", "solver_failed")
MESHES = ("presets", "adaptive")


@dataclass(frozen=True)
class StickSpec(ParticleSpec):
    """A sticking-point computation: the particle (κ̄, C_r, L_r, R/h0), the
    λ range (the branch starts at lam_start, converged directly, and is
    followed down to lam_min), the pore-flow engine and degree, the
    resolution levels (film presets, coarsest first; each uses the cap preset
    of its name) and the contact threshold h_contact [h0]."""
    lam_start: float = 1.0
    lam_min: float = 1e-3
    darcy: str = "fem"
    degree: int = 1
    geometry: str = "halfspace"     # fem: the cap's shape (halfspace | sphere)
    levels: tuple = ("coarse", "default")
    h_contact: float = 1e-4
    max_steps: int = 400
    accuracy: float | None = None   # stop refining once successive levels agree to this (relative)
    mesh: str = "presets"           # presets (the film presets of `levels`, each with its cap) |
    #                                 adaptive (quadtrees refined on the approach, half-space map; needs accuracy)

    def __post_init__(self):
        self.check_lams("lam_start")
        if not self.levels:
            raise ParameterError("levels=() is out of range; valid: one or more film presets")
        for name in self.levels:
            grid = FilmGrid.preset(name)
            if self.kappa > 0 and self.mesh == "presets":     # before the first level is solved
                try:
                    driver.check_permeable_grid(grid)
                except ParameterError as e:
                    raise ParameterError(str(e).replace("preset=", "levels=", 1)) from None
        if not (np.isfinite(self.h_contact) and 0 < self.h_contact < 0.1):
            raise ParameterError(f"h_contact={self.h_contact!r} is out of range; valid range: 0 < h_contact < 0.1")
        PoreFlowOptions(engine=self.darcy, degree=self.degree, geometry=self.geometry)
        if self.accuracy is not None:
            check_accuracy(self.accuracy)
        if self.mesh not in MESHES:
            raise ParameterError(f"mesh={self.mesh!r} is unknown; valid: {', '.join(MESHES)}")
        if self.mesh == "presets" and self.accuracy is not None and len(self.levels) < 2:
            raise ParameterError(f"accuracy={self.accuracy!r} needs two or more levels= (it stops once two "
                                 f"successive levels agree to it); got levels={self.levels!r}")
        if self.mesh == "adaptive" and self.accuracy is None:
            raise ParameterError("mesh='adaptive' needs accuracy= (0 < accuracy < 1): it refines until λ_s "
                                 "is estimated to that relative error")


def same_spec(stored: dict, spec: StickSpec) -> bool:
    """Whether a stick.json's "spec" describes `spec`: equal fields, and a
    field the stored spec lacks (written before the field existed) at its
    default — so adding a field does not invalidate stored results."""
    cur = json.loads(json.dumps(asdict(spec)))
    defaults = {f.name: f.default for f in fields(StickSpec)}
    if set(stored) - set(cur):
        return False
    return all(stored[k] == v if k in stored else json.loads(json.dumps(defaults[k])) == v for k, v in cur.items())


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


def stable_part(points) -> list:
    """The branch points before the first fold (where the λ-component of the
    tangent first turns positive)."""
    for i, q in enumerate(points[1:], 1):
        if q.tangent[-1] > 0:
            return points[:i]
    return list(points)


def level_line(lev) -> str:
    """One log line for a resolution level's record."""
    f = (lambda v: "–" if v is None else f"{v:.6g}")
    return (f"level    {lev['preset']:<11s} {lev['status']:<13s} lambda_s={f(lev['lambda_s'])} "
            f"H={f(lev['H_at_lambda_s'])} beta={f(lev.get('beta'))} nodes={lev['nodes']} "
            f"h_min={lev['h']:.3g} ({len(lev['branch'])} branch points, {lev['time_s']:.1f} s)")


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
    stable = len(stable_part(branch.points))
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
