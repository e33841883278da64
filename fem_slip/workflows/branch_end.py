"""How a traced solution branch ends, as data: the sticking-point request
(``StickSpec``), the trace of one branch and its classification
(``branch_record``: fold | contact | slips | solver_failed, λ_s, H_min there,
β on the stable branch). Used by ``sticking`` (uniform preset levels) and
``sticking_adaptive`` (refined levels); docs/workflows.md.
"""
from __future__ import annotations

__all__ = ["StickSpec", "BranchRecord", "MESHES", "branch_record", "branch_end_point", "approach_exponent", "stable_part",
           "level_line", "same_spec"]

import json
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from .. import driver
from ..model.grid import FilmGrid
from ..options import PoreFlowOptions
from ..params import ParameterError, ParticleSpec, State, check_accuracy
from ..solvers.arclength import H_CONTACT, CoupledBranch, EndRules, trace_to_end

MESHES = ("presets", "adaptive")


@dataclass(frozen=True)
class StickSpec(ParticleSpec):
    """A sticking-point computation (``sticking.stick_point``).

    Parameters
    ----------
    kappa, Cr, Lr, R_over_h0 : float
        The particle and wall: κ̄, C_r, L_r [h0], R/h0 (ranges of ``State``)
    lam_start, lam_min : float
        The branch starts at lam_start (converged directly), is followed down to lam_min < lam_start
    darcy, degree, geometry, far_bc
        The pore flow, as ``PoreFlowOptions`` engine, degree, geometry, far_bc; darcy None: ``fem`` on
        presets, ``halfspace`` (the 1/r map) on refined films
    levels : tuple of str
        Resolution levels: film presets, coarsest first, each with the cap preset of its name
    h_contact : float
        H_min [h0] below which the branch is in contact, 0 < h_contact < 0.1
    max_steps : int
        Arclength steps per level
    accuracy : float or None
        Stop refining once successive levels agree to this (relative), 0 < accuracy < 1
    mesh : {"presets", "adaptive"}
        The film presets of `levels`, or quadtrees refined on the approach (half-space map; needs accuracy)
    """
    lam_start: float = 1.0
    lam_min: float = 1e-3
    darcy: str | None = None
    degree: int = 1
    geometry: str = "halfspace"     # fem: the cap's shape (halfspace | sphere)
    far_bc: str = "robin"           # fem, half ball: the far-boundary condition (robin | dirichlet)
    levels: tuple = ("coarse", "default")
    h_contact: float = H_CONTACT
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
        if self.darcy is None:
            object.__setattr__(self, "darcy", "halfspace" if self.mesh == "adaptive" else "fem")
        if self.mesh == "adaptive" and self.darcy == "bem":
            raise ParameterError("darcy='bem' works on the film presets only; valid with mesh='adaptive': "
                                 "'fem' (caps refined with the film) or 'halfspace' (the 1/r map)")
        self.pore_options()          # validates darcy, degree, geometry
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


    def pore_options(self) -> PoreFlowOptions:
        """The pore flow of every level (degree, geometry and far_bc act with darcy='fem' only: refused
        elsewhere)."""
        own = ("degree", "geometry", "far_bc")
        if self.darcy != "fem":
            return PoreFlowOptions(engine=self.darcy, **{k: getattr(self, k) for k in own
                                                        if getattr(self, k) != getattr(StickSpec, k)})
        return PoreFlowOptions(engine=self.darcy, **{k: getattr(self, k) for k in own})


def same_engine(doc: dict, spec: StickSpec) -> bool:
    """Whether a stick.json's pore flow is `spec`'s: its `darcy` object's engine (a file without
    one: refined films ran the half-space map whatever its spec says, presets their spec's), and
    with fem its spec's degree, geometry and far condition."""
    if spec.kappa == 0:
        return True
    info, stored = doc.get("darcy") or {}, doc.get("spec", {})
    legacy = "halfspace" if stored.get("mesh") == "adaptive" else stored.get("darcy")
    if info.get("engine", legacy) != spec.darcy:
        return False
    return spec.darcy != "fem" or all(stored.get(k, getattr(StickSpec, k)) == getattr(spec, k)
                                      for k in ("degree", "geometry", "far_bc"))


def same_spec(stored: dict, spec: StickSpec) -> bool:
    """Whether a stick.json's "spec" describes `spec`: equal fields, a field the stored spec
    lacks at its default (a new field does not invalidate stored results)."""
    cur = json.loads(json.dumps(asdict(spec)))
    defaults = {f.name: f.default for f in fields(StickSpec)}
    if set(stored) - set(cur):
        return False
    return all(stored[k] == v if k in stored else json.loads(json.dumps(defaults[k])) == v for k, v in cur.items())


def approach_exponent(lam, gap, lam_s, h_s, window=0.1):
    """β and its standard error from H − H_s ≈ A (λ − λ_s)^β on the points with
    0 < λ − λ_s ≤ window λ_s (log-log least squares); (None, None, n) with fewer than three."""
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


def _window(prob, stable_points, lam_s, h_contact):
    """Extra stable-branch points inside (λ_s, (1 + BETA_WINDOW) λ_s]: the
    branch re-traced from the last point above the window with arclength steps
    of a tenth of the window, stopping at a turn, at contact or at λ_s. (λ, H_min)."""
    above = [q for q in stable_points if np.exp(q.p) > (1 + BETA_WINDOW) * lam_s]
    if not above:
        return np.array([]), np.array([])
    q0 = above[-1]
    step = np.log(1 + BETA_WINDOW) / BETA_POINTS
    end = trace_to_end(prob, q0.z, q0.p, EndRules(ds=step, ds_max=step, p_stop=float(np.log(lam_s)),
                                                  max_steps=4 * BETA_POINTS, h_contact=h_contact,
                                                  stop_at_turn=True))
    keep = [i for i, q in enumerate(end.branch.points) if i > 0 and q.tangent[-1] < 0 and np.exp(q.p) > lam_s]
    return np.exp(end.branch.p[keep]), end.gaps[keep]


def branch_end_point(problem, rec: "BranchRecord"):
    """(problem, the last point of the stable branch) of a traced level's record — the slipping
    state nearest to sticking — or None when its trace failed or has no stable point."""
    stable = stable_part(rec.points)
    return None if rec.status == "solver_failed" or not stable else (problem, stable[-1])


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


@dataclass
class BranchRecord:
    """How one traced branch ends, as stick.json's levels and sweep.json's branch_end record it
    (``to_json``): status (a branch end of ``solvers.report``), λ_s and H_min there [h0], what
    lies beyond a fold (only with folds), β ± its error from `beta_points` stable points, the
    located folds, the trace's status and message, the branch rows {lam, H_min, dp_ds} (dp_ds: the
    point's direction, its exact tangent near a fold, else from the points before it);
    `points` (the BranchPoints, to continue from) is not written."""
    status: str
    lambda_s: float | None
    H_at_lambda_s: float | None
    lambda_fold2: float | None = None
    contact_beyond: float | None = None
    beta: float | None = None
    beta_error: float | None = None
    beta_points: int = 0
    folds: list = field(default_factory=list)
    trace_status: str = ""
    message: str = ""
    branch: list = field(default_factory=list)
    points: list = field(default_factory=list, repr=False)

    def to_json(self) -> dict:
        beyond = ("lambda_fold2", "contact_beyond")
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name != "points" and (self.folds or f.name not in beyond)}


def branch_record(problem, precond, state: State, z0, spec: StickSpec, ds=0.1, ds_max=0.3,
                  window=True) -> BranchRecord:
    """Trace the branch of `problem` (a CoupledProblem, preconditioner `precond`) down in ln λ
    from its solution z0 at `state` to spec.lam_min (``arclength.trace_to_end``: first step ds,
    at most ds_max; defaults for a start at λ ~ 1) and record how it ends; with `window` the
    stable branch is resampled inside the β window."""
    prob = CoupledBranch(problem, state, precond)
    end = trace_to_end(prob, z0, float(np.log(state.lam)),
                       EndRules(ds=ds, ds_max=ds_max, p_stop=float(np.log(spec.lam_min)), max_steps=spec.max_steps,
                                steps_after_fold=8, h_contact=spec.h_contact))
    branch = end.branch
    rec = BranchRecord(end.status, end.lambda_s, end.H_s, end.lambda_fold2, end.contact_beyond,
                       trace_status=branch.status, message=branch.message, points=branch.points)
    if not branch.points:
        return rec
    lam = np.exp(branch.p)
    stable = len(stable_part(branch.points))
    if end.lambda_s is not None:
        lam_w, gap_w = (_window(prob, branch.points[:stable], end.lambda_s, spec.h_contact) if window
                        else (np.array([]), np.array([])))
        rec.beta, rec.beta_error, rec.beta_points = approach_exponent(
            np.concatenate([lam[:stable], lam_w]), np.concatenate([end.gaps[:stable], gap_w]), end.lambda_s,
            end.H_s or 0.0)
    rec.folds = [{"lambda": float(np.exp(f.p)), "converged": bool(f.converged), "method": f.method,
                  "residual": float(f.residual), "iterations": int(f.iterations)} for f in branch.folds]
    rec.branch = [{"lam": float(a), "H_min": float(b), "dp_ds": float(q.tangent[-1])}
                  for a, b, q in zip(lam, end.gaps, branch.points)]
    return rec
