"""Critical repulsion C_r*(κ̄): above it a permeable particle slips at all λ.

Two numbers, as a user needs both:

1. The published route (an estimate): the impermeable plateau H_r(C_r) from
   short impermeable sweeps over a ladder of C_r, and the closest gap before
   sticking, H_close = H_min at the last converged λ of the permeable
   particle's sweep at a neutral wall; invert H_r(C_r*) = H_close
   (piecewise-linear in ln C_r; the fit H_r ≈ α + β ln C_r is reported too).
2. The branch ends: the branch from λ = 1 traced by pseudo-arclength
   (``sticking.trace_level`` on the sweep's preset, or with `accuracy`
   ``sticking.stick_point`` on refined quadtrees, each C_r's status confirmed
   on a refined level) ends in contact or a fold (sticks) or reaches lam_min
   (slips); C_r bisected in ln C_r gives [C_stick, C_slip], C_r* = their
   geometric mean ± half the bracket, and the phase boundary λ_s(C_r).
3. The check by sweeps: full permeable sweeps at C_r bracketing the estimate,
   bisected the same way ("slips": converged down to lam_min).

Each sweep is a ``sweep.run_sweep`` into its own directory under `out`: the
workflow is resumable and every sweep behind the numbers is on disk.

Concurrent (``fem_slip.farm``, J = `jobs` processes or the MPI ranks): the
sweeps of step 1 run J at a time; the brackets of steps 2 and 3 evaluate both
ends at once while they widen, then in each round J interior points, equally
spaced in ln C_r ((J+1)-section), so a round shrinks the bracket (J+1)×, in
as many rounds as it takes to shrink it at least as much as `bisections`
bisections. J = 1 is the serial bisection.
"""
from __future__ import annotations

__all__ = ["CriticalSpec", "critical_repulsion", "extrapolated_critical"]

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .. import farm
from .. import progress as stages      # (`progress` is critical_repulsion's sweep flag)
from ..params import ParameterError, check_accuracy, check_integer
from ..storage import atomic_write, json_text
from .sticking import StickSpec, stick_point, trace_level
from .sweep import SweepSpec, converged_rows, run_sweep

LADDER = (0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0)


@dataclass(frozen=True)
class CriticalSpec:
    """What ``critical_repulsion`` computes; ``CriticalSpec.of(kappa, ...)``
    builds it with the workflow's defaults.

    Parameters
    ----------
    sweep : SweepSpec
        The permeable particle's λ sweep at a neutral wall (κ̄ > 0, C_r = 0): λ range, n, grid, engine of all sweeps
    ladder : tuple of float
        C_r values (>= 2, each > 0) of the impermeable plateau sweeps
    bisections : int
        Bisections (in ln C_r) of each bracket of C_r*, >= 0
    check_sweeps : bool
        Also bracket C_r* by full sweeps (the slow check)
    accuracy : float or None
        Branch ends on refined films to this relative λ_s accuracy, 0 < accuracy < 1 (None: the preset)
    """
    sweep: SweepSpec
    ladder: tuple = LADDER
    bisections: int = 3
    check_sweeps: bool = True       # also bracket C_r* by full sweeps (the slow check)
    accuracy: float | None = None   # branch ends on refined films to this relative λ_s accuracy (None: preset)

    def __post_init__(self):
        if not self.sweep.kappa > 0:
            raise ParameterError(f"kappa={self.sweep.kappa!r} is out of range; valid range for critical: "
                                 "0 < kappa <= 1")
        if self.sweep.Cr != 0.0:
            raise ParameterError(f"Cr={self.sweep.Cr!r} is out of range; valid for critical: Cr = 0 (its sweep "
                                 "is the neutral wall)")
        check_integer("bisections", self.bisections, 0)
        if len(self.ladder) < 2 or min(self.ladder) <= 0:
            raise ParameterError(f"ladder={self.ladder!r} is out of range; valid: two or more C_r values > 0")
        if self.accuracy is not None:
            check_accuracy(self.accuracy)

    @classmethod
    def of(cls, kappa, ladder=LADDER, bisections=3, check_sweeps=True, accuracy=None, **sweep) -> "CriticalSpec":
        """Defaults: λ 2 → 1e-3 in 16 values on `coarse`; `sweep` overrides any SweepSpec field."""
        args = {"lam_max": 2.0, "lam_min": 1e-3, "n": 16, "preset": "coarse", **sweep}
        return cls(SweepSpec(kappa=kappa, Cr=0.0, **args), tuple(ladder), bisections, check_sweeps, accuracy)


def critical_repulsion(spec: CriticalSpec, out_dir, progress=False, log=print, jobs: int | None = 1) -> dict:
    """C_r*(κ̄) by the published route, the branch ends and bracketing sweeps (module docstring).

    Parameters
    ----------
    spec : CriticalSpec
        What to compute
    out_dir : str or Path
        Every sweep and branch goes to its own (resumable) directory here, the result to critical.json
    progress : bool
        Progress bars of the sweeps
    log : callable
        Receives one line per plateau, branch and check
    jobs : int or None
        C_r values evaluated at once (``fem_slip.farm``; None: the cores; under MPI the
        ranks); 1: the serial bisection (module docstring)

    Returns
    -------
    dict
        The critical.json content: kappa, preset, Lr, R_over_h0, branch_mesh;
        ``estimate`` {Cr_star, H_close, alpha, beta, plateaus}; ``branches``
        {Cr_stick, Cr_slip, Cr_star, Cr_star_error, curve, Cr_star_lambda0};
        ``sweeps`` {Cr_stick, Cr_slip, Cr_star, runs} (None without check_sweeps).

    Raises
    ------
    RuntimeError
        No critical repulsion to find: fewer than two plateaus, or no sticking at C_r = 0 in the λ range
    """
    with farm.session(jobs):          # one set of workers (and their caches) for every round
        return _critical_repulsion(spec, Path(out_dir), progress, log, jobs)


def _critical_repulsion(spec: CriticalSpec, out: Path, progress, log, jobs) -> dict:
    base, ladder, bisections = spec.sweep, spec.ladder, spec.bisections
    kappa = base.kappa
    J = farm.workers(jobs)
    if not farm.is_root():
        log = (lambda *a: None)                      # one log: rank 0's
    plateau_runs = [(replace(base, kappa=0.0, Cr=Cr, lam_max=0.1, n=6), out / f"plateau_Cr={Cr:g}", True)
                    for Cr in ladder]
    neutral_run = (base, out / "neutral_Cr=0", False)          # its branch ends come in 2.
    if J > 1:       # the plateau and neutral-wall sweeps are independent: all at once
        stages.report(f"critical plateau and neutral-wall sweeps, {J} at a time")
        *plateau_docs, neutral = farm.map(_sweep_task, plateau_runs + [neutral_run], jobs)

    # 1a. impermeable plateaus
    plateaus = []
    for i, Cr in enumerate(ladder):
        if J > 1:
            doc = plateau_docs[i]
        else:
            stages.report(f"critical plateau sweep C_r = {Cr:g}", done=i, total=len(ladder))
            doc = run_sweep(*plateau_runs[i][:2], progress)
        fit = doc["fits"].get("plateau")
        if doc["status"] == "complete" and fit is not None and not fit.get("undetermined"):
            plateaus.append((Cr, fit["params"]["H_r"], fit["errors"]["H_r"]))
            log(f"plateau  C_r={Cr:<5g} H_r={fit['params']['H_r']:.5f} ± {fit['errors']['H_r']:.1e}")
    if len(plateaus) < 2:
        raise RuntimeError("fewer than two impermeable plateaus converged; no H_r(C_r) to invert")
    C, Hr, _ = map(np.array, zip(*plateaus))
    beta, alpha = np.polyfit(np.log(C), Hr, 1)

    # 1b. closest gap before sticking at a neutral wall
    if J == 1:
        stages.report("critical neutral-wall sweep")
        neutral = run_sweep(*neutral_run[:2], progress, trace_end=False)
    rows = [r for r in converged_rows(neutral) if r["lam"] in set(base.lams())]
    if neutral["status"] == "complete" or not rows:
        raise RuntimeError(f"the permeable particle (kappa={kappa:g}) did not stick at C_r = 0 down to "
                           f"lam={base.lam_min:g}: no critical repulsion in this λ range")
    H_close = rows[-1]["H_min"]
    order = np.argsort(Hr)
    estimate = float(np.exp(np.interp(H_close, Hr[order], np.log(C[order]),
                                      left=np.nan, right=np.nan)))
    if not np.isfinite(estimate):
        estimate = float(np.exp((H_close - alpha) / beta))     # outside the ladder: the log fit
    log(f"neutral  sticks near λ={neutral['lam_last_converged']:.4g} (last converged); "
        f"closest grid gap H_close={H_close:.5f}")
    log(f"estimate C_r* = {estimate:.4g}  (H_r(C_r) = {alpha:.4f} + {beta:.4f} ln C_r)")

    # 2. the branch ends (pseudo-arclength, ``sticking``): contact/fold curve λ_s(C_r)
    curve = []
    # `auto` is the default grid for every state here (each is permeable or repulsive)
    preset = "default" if base.preset == "auto" else base.preset

    def branch_task(Cr):
        st = StickSpec(kappa=kappa, Cr=float(Cr), Lr=base.Lr, R_over_h0=base.R_over_h0,
                       lam_start=min(1.0, base.lam_max), lam_min=base.lam_min, darcy=base.darcy,
                       levels=(preset,), accuracy=spec.accuracy,
                       mesh="presets" if spec.accuracy is None else "adaptive")
        return st, preset, None if spec.accuracy is None else out / f"branch_Cr={Cr:.6g}"

    def branch_slips(Cr, lev=None):
        lev = _branch_end(branch_task(Cr)) if lev is None else lev
        curve.append({"Cr": float(Cr), "status": lev["status"], "lambda_s": lev["lambda_s"],
                      "H_at_lambda_s": lev["H_at_lambda_s"], "lambda_s_error": lev.get("lambda_s_error")})
        log(f"branch   C_r={Cr:<8.4g} {lev['status']}" +
            ("" if lev["lambda_s"] is None else f" at λ_s={lev['lambda_s']:.5g}"))
        if lev["status"] == "solver_failed":
            raise RuntimeError(f"the branch at C_r={Cr:g} could not be traced: {lev['message']}")
        return lev["status"] == "slips"

    def branches_slip(crs):
        return [branch_slips(c, lev) for c, lev in zip(crs, farm.map(_branch_end, [branch_task(c) for c in crs],
                                                                     jobs))]

    b_lo, b_hi = (_bracket(branch_slips, estimate, bisections) if J == 1 else
                  _bracket_concurrent(branches_slip, estimate, bisections, J))
    curve.sort(key=lambda c: c["Cr"])
    log(f"branches C_r* in [{b_lo:.4g}, {b_hi:.4g}] → {np.sqrt(b_lo * b_hi):.4g}")
    cr_lam0 = extrapolated_critical(curve, b_lo, b_hi)

    # 3. bracketing sweeps, bisected in ln C_r
    sweeps = {}

    def check_run(Cr):
        return replace(base, Cr=float(Cr)), out / f"check_Cr={Cr:.6g}"

    def slips(Cr, doc=None):
        doc = run_sweep(*check_run(Cr), progress, trace_end=False) if doc is None else doc
        sweeps[f"{Cr:.6g}"] = {"status": doc["status"], "lam_last_converged": doc["lam_last_converged"]}
        ok = doc["status"] == "complete"
        last = doc["lam_last_converged"]         # None: sticks already at lam_max
        log(f"check    C_r={Cr:<8.4g} {'slips' if ok else 'sticks (' + doc['status'] + ')'} "
            + ("above lam_max" if last is None else f"down to λ={last:.4g}"))
        return ok

    def all_slip(crs):
        return [slips(c, d) for c, d in zip(crs, farm.map(_sweep_task, [(*check_run(c), False) for c in crs],
                                                         jobs))]

    lo, hi = (None, None) if not spec.check_sweeps else (
        _bracket(slips, estimate, bisections) if J == 1 else _bracket_concurrent(all_slip, estimate, bisections, J))
    result = {
        "kappa": kappa, "preset": base.preset, "Lr": base.Lr, "R_over_h0": base.R_over_h0,
        "branch_mesh": "presets" if spec.accuracy is None else f"adaptive (accuracy {spec.accuracy:g})",
        "estimate": {"Cr_star": estimate, "H_close": H_close, "alpha": float(alpha), "beta": float(beta),
                     "plateaus": [{"Cr": float(c), "H_r": float(h), "err": float(e)} for c, h, e in plateaus]},
        "branches": {"Cr_stick": b_lo, "Cr_slip": b_hi, "Cr_star": float(np.sqrt(b_lo * b_hi)),
                     "Cr_star_error": 0.5 * (b_hi - b_lo), "curve": curve,
                     "Cr_star_lambda0": cr_lam0},
        "sweeps": ({"Cr_stick": lo, "Cr_slip": hi, "Cr_star": float(np.sqrt(lo * hi)), "runs": sweeps}
                   if spec.check_sweeps else None),
    }
    if spec.check_sweeps:
        log(f"sweeps   C_r* in [{lo:.4g}, {hi:.4g}] → {np.sqrt(lo * hi):.4g} (estimate {estimate:.4g})")
    if farm.is_root():
        atomic_write(out / "critical.json", json_text(result))
    return result


def _sweep_task(task) -> dict:
    """A farm task: one sweep (spec, directory, trace_end) without a progress bar."""
    spec, out, trace_end = task
    return run_sweep(spec, out, False, trace_end=trace_end)


def _branch_end(task) -> dict:
    """A farm task: the branch end of one C_r (StickSpec, preset, directory of the refined run or None)."""
    st, preset, out = task
    lev = trace_level(st, preset) if out is None else stick_point(st, out, log=lambda *a: None, resume=True)
    return {k: lev.get(k) for k in ("status", "lambda_s", "H_at_lambda_s", "lambda_s_error", "message")}


def extrapolated_critical(curve, lo=None, hi=None):
    """C_r where the contact curve λ_s(C_r) reaches λ = 0, extrapolated linearly from its two
    highest-C_r sticking points (λ_s falls almost linearly to zero there): where the branch would
    slip at every λ > 0, beside the bracket's slip down to lam_min. None with fewer points, or
    outside the bracket: the points are then too far from C_r* for a line (κ̄ = 2.07e-3: 0.238
    from C_r = 0.112 and 0.158, while C_r = 0.188 already slips)."""
    st = sorted((c["Cr"], c["lambda_s"]) for c in curve if c["lambda_s"] is not None)
    if len(st) < 2 or st[-1][0] == st[-2][0]:
        return None
    (c1, l1), (c2, l2) = st[-2], st[-1]
    slope = (l2 - l1) / (c2 - c1)
    if slope >= 0:
        return None
    c0 = float(c2 - l2 / slope)
    return None if (lo is not None and c0 < lo) or (hi is not None and c0 > hi) else c0


def _bracket(slips, estimate, bisections):
    """[lo, hi] with slips(lo) False and slips(hi) True around `estimate` (each end widened by
    factors of 2 up to three times), bisected in ln C_r."""
    lo, hi = estimate / 2.0, estimate * 2.0
    for _ in range(3):
        if not slips(lo):
            break
        lo /= 2.0
    for _ in range(3):
        if slips(hi):
            break
        hi *= 2.0
    for i in range(bisections):
        stages.report(f"critical bracket [{lo:.4g}, {hi:.4g}], bisection {i + 1}", done=i, total=bisections)
        mid = float(np.sqrt(lo * hi))
        lo, hi = (lo, mid) if slips(mid) else (mid, hi)
    return lo, hi


def _bracket_concurrent(slip_all, estimate, bisections, J):
    """``_bracket`` with J evaluations at once: `slip_all(list of C_r)` → list of slips. The ends
    widen as there (each up to three times), both in one round; then (J+1)-section rounds in
    ln C_r, ``bracket_rounds`` of them. After every round the bracket is the tightest the
    evaluated points give: the lowest that slips above the highest that sticks."""
    known = {}                   # C_r → slips

    def evaluate(pts):
        new = sorted({p for p in pts if p not in known})
        known.update(zip(new, slip_all(new)))
        return [known[p] for p in pts]

    def tightest(lo, hi):
        hi = min([c for c, s in known.items() if s and c > lo] + [hi])
        return max([c for c, s in known.items() if not s and c < hi] + [lo]), hi

    lo, hi = estimate / 2.0, estimate * 2.0
    tries = {"lo": 0, "hi": 0}
    done = {"lo": False, "hi": False}           # lo sticks / hi slips (or out of widenings)
    while not (done["lo"] and done["hi"]):
        ends = [e for e in ("lo", "hi") if not done[e]]
        for e, s in zip(ends, evaluate([lo if e == "lo" else hi for e in ends])):
            tries[e] += 1
            if (e == "lo" and not s) or (e == "hi" and s):
                done[e] = True
            elif e == "lo":
                lo /= 2.0
            else:
                hi *= 2.0
            done[e] = done[e] or tries[e] == 3
    lo, hi = tightest(lo, hi)
    rounds = bracket_rounds(bisections, J)
    for i in range(rounds):
        stages.report(f"critical bracket [{lo:.4g}, {hi:.4g}], round {i + 1} of {J} points", done=i, total=rounds)
        evaluate([float(c) for c in np.exp(np.linspace(np.log(lo), np.log(hi), J + 2)[1:-1])])
        lo, hi = tightest(lo, hi)
    return lo, hi


def bracket_rounds(bisections, J) -> int:
    """(J+1)-section rounds that shrink a bracket at least as much as `bisections` bisections."""
    rounds = 0
    while (J + 1) ** rounds < 2 ** bisections:
        rounds += 1
    return rounds
