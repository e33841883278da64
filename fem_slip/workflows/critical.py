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
sweeps of step 1 run J at a time; the brackets of steps 2 and 3 are the
serial bisection, speculated: each round evaluates at once the J points
nearest the root of the tree of its next steps (breadth first: J = 1 its
next point, J = 3 two steps, J = 7 three; one outcome of each query assumed
first: a widened end holding, a midpoint slipping), then advances it as far
as the evaluated points go. The bracket, C_r* and curve are the serial
run's for every J; points off its path stay on disk only.
"""
from __future__ import annotations

__all__ = ["CriticalSpec", "critical_repulsion", "extrapolated_critical"]

import json
from collections import deque
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .. import farm
from .. import progress as stages      # (`progress` is critical_repulsion's sweep flag)
from ..params import ParameterError, check_accuracy, check_integer
from ..storage import atomic_write, json_text
from .branch_end import same_engine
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
    refined_darcy : {"halfspace", "fem"}
        With accuracy: the branch ends' pore flow, the half-space 1/r map or the FEM on caps refined
        with the film (the sweep's degree and geometry); without, the branch ends use the sweep's
    """
    sweep: SweepSpec
    ladder: tuple = LADDER
    bisections: int = 3
    check_sweeps: bool = True       # also bracket C_r* by full sweeps (the slow check)
    accuracy: float | None = None   # branch ends on refined films to this relative λ_s accuracy (None: preset)
    refined_darcy: str = "halfspace"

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
        if self.refined_darcy not in ("halfspace", "fem"):
            raise ParameterError(f"refined_darcy={self.refined_darcy!r} is unknown; valid: 'halfspace' (the 1/r "
                                 "map) or 'fem' (caps refined with the film)")
        if self.accuracy is None and self.refined_darcy != "halfspace":
            raise ParameterError(f"refined_darcy={self.refined_darcy!r} sets the pore flow of refined branch ends; "
                                 "valid: with accuracy= (without, the branch ends use the sweep's darcy)")
        if self.sweep.cap is not None:
            raise ParameterError(f"sweep.cap={self.sweep.cap!r} would not reach the branch ends (each level "
                                 "takes the cap preset of its film preset); valid: cap=None")
        self.branch_spec(1.0)        # the branch ends' pore-flow options, validated before any work

    def branch_spec(self, Cr) -> StickSpec:
        """The sticking-point request of the branch end at repulsion `Cr`: on the sweep's preset
        with its pore flow, or (accuracy) on refined films with `refined_darcy`."""
        base = self.sweep
        darcy = base.darcy if self.accuracy is None else self.refined_darcy
        fem = {"degree": base.degree, "geometry": base.geometry} if darcy == "fem" else {}
        # `auto` is the default grid for every state here (each is permeable or repulsive)
        preset = "default" if base.preset == "auto" else base.preset
        return StickSpec(kappa=base.kappa, Cr=float(Cr), Lr=base.Lr, R_over_h0=base.R_over_h0,
                         lam_start=min(1.0, base.lam_max), lam_min=base.lam_min, darcy=darcy, **fem,
                         levels=(preset,), accuracy=self.accuracy,
                         mesh="presets" if self.accuracy is None else "adaptive")

    @classmethod
    def of(cls, kappa, ladder=LADDER, bisections=3, check_sweeps=True, accuracy=None, refined_darcy="halfspace",
           **sweep) -> "CriticalSpec":
        """Defaults: λ 2 → 1e-3 in 16 values on `coarse`; `sweep` overrides any SweepSpec field."""
        args = {"lam_max": 2.0, "lam_min": 1e-3, "n": 16, "preset": "coarse", **sweep}
        return cls(SweepSpec(kappa=kappa, Cr=0.0, **args), tuple(ladder), bisections, check_sweeps, accuracy,
                   refined_darcy)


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
        ranks), the same result for every value (module docstring)

    Returns
    -------
    dict
        The critical.json content: kappa, preset, Lr, R_over_h0, branch_mesh, sweep_darcy and
        branch_darcy (the pore flow of the sweeps and of the branch ends: engine, and with fem
        degree and geometry);
        ``estimate`` {Cr_star, H_close, alpha, beta, plateaus}; ``branches``
        {Cr_stick, Cr_slip, Cr_star, Cr_star_error, curve, Cr_star_lambda0};
        ``sweeps`` {Cr_stick, Cr_slip, Cr_star, runs} (None without check_sweeps).

    Raises
    ------
    RuntimeError
        No critical repulsion to find: fewer than two plateaus, or no sticking at C_r = 0 in the λ range
    ParameterError
        `out_dir` holds refined branch ends of another pore flow
    """
    if spec.accuracy is not None:
        _check_branch_dirs(spec, Path(out_dir))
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

    def branch_task(Cr):
        st = spec.branch_spec(Cr)
        return st, st.levels[0], None if spec.accuracy is None else out / f"branch_Cr={Cr:.6g}"

    def record_branch(Cr, lev):
        curve.append({"Cr": float(Cr), "status": lev["status"], "lambda_s": lev["lambda_s"],
                      "H_at_lambda_s": lev["H_at_lambda_s"], "lambda_s_error": lev.get("lambda_s_error")})
        log(f"branch   C_r={Cr:<8.4g} {lev['status']}" +
            ("" if lev["lambda_s"] is None else f" at λ_s={lev['lambda_s']:.5g}"))
        if lev["status"] == "solver_failed":
            raise RuntimeError(f"the branch at C_r={Cr:g} could not be traced: {lev['message']}")

    def run_branches(crs):
        return farm.map(_branch_end, [branch_task(c) for c in crs], jobs)

    b_lo, b_hi = _bracket(run_branches, lambda lev: lev["status"] == "slips", record_branch, estimate,
                          bisections, J)
    curve.sort(key=lambda c: c["Cr"])
    log(f"branches C_r* in [{b_lo:.4g}, {b_hi:.4g}] → {np.sqrt(b_lo * b_hi):.4g}")
    cr_lam0 = extrapolated_critical(curve, b_lo, b_hi)

    # 3. bracketing sweeps, bisected in ln C_r
    sweeps = {}

    def check_run(Cr):
        return replace(base, Cr=float(Cr)), out / f"check_Cr={Cr:.6g}"

    def record_check(Cr, doc):
        sweeps[f"{Cr:.6g}"] = {"status": doc["status"], "lam_last_converged": doc["lam_last_converged"]}
        ok = doc["status"] == "complete"
        last = doc["lam_last_converged"]         # None: sticks already at lam_max
        log(f"check    C_r={Cr:<8.4g} {'slips' if ok else 'sticks (' + doc['status'] + ')'} "
            + ("above lam_max" if last is None else f"down to λ={last:.4g}"))

    def run_checks(crs):
        if J == 1:           # in this process, with the sweeps' progress bars
            return [run_sweep(*check_run(c), progress, trace_end=False) for c in crs]
        return farm.map(_sweep_task, [(*check_run(c), False) for c in crs], jobs)

    lo, hi = (None, None) if not spec.check_sweeps else _bracket(
        run_checks, lambda doc: doc["status"] == "complete", record_check, estimate, bisections, J)
    result = {
        "kappa": kappa, "preset": base.preset, "Lr": base.Lr, "R_over_h0": base.R_over_h0,
        "branch_mesh": "presets" if spec.accuracy is None else f"adaptive (accuracy {spec.accuracy:g})",
        "sweep_darcy": _pore_record(base.pore()),
        "branch_darcy": _pore_record(spec.branch_spec(1.0).pore_options()),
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


def _pore_record(pore) -> dict:
    """The engine of a PoreFlowOptions, with its degree and geometry when they act (fem)."""
    keys = ("engine", "degree", "geometry") if pore.engine == "fem" else ("engine",)
    return {k: v for k, v in asdict(pore).items() if k in keys}


def _check_branch_dirs(spec: CriticalSpec, out: Path):
    """Refuse an --out whose refined branch ends were traced with another pore flow (resuming
    would silently replace them)."""
    for f in sorted(out.glob("branch_Cr=*/stick.json")):
        try:
            doc = json.loads(f.read_text())
            Cr = float(doc["spec"]["Cr"])
        except (ValueError, KeyError, TypeError):
            continue                        # unreadable: stick_point computes that end anew
        if not same_engine(doc, spec.branch_spec(Cr)):
            engine, stored = (doc.get("darcy") or {}).get("engine", "halfspace"), doc.get("spec", {})
            raise ParameterError(f"out={str(out)!r} holds refined branch ends of another pore flow ({f.parent.name}: "
                                 f"{engine}, degree {stored.get('degree')}, geometry {stored.get('geometry')}); "
                                 "use a new --out directory (or that pore flow to resume)")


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


def _serial_bracket(estimate, bisections):
    """The serial bracket as a generator: [lo, hi] around `estimate` with lo sticking and hi
    slipping (each end widened by factors of 2 up to three times), then bisected in ln C_r.
    Yields (C_r, expected, stage): the next C_r, the outcome a speculative round assumes first
    and the progress stage (text, done, total) or None; receives whether that C_r slips;
    returns (lo, hi)."""
    lo, hi = estimate / 2.0, estimate * 2.0
    for _ in range(3):
        if not (yield lo, False, None):
            break
        lo /= 2.0
    for _ in range(3):
        if (yield hi, True, None):
            break
        hi *= 2.0
    for i in range(bisections):
        mid = float(np.sqrt(lo * hi))
        stage = (f"critical bracket [{lo:.4g}, {hi:.4g}], bisection {i + 1}", i, bisections)
        lo, hi = (lo, mid) if (yield mid, True, stage) else (mid, hi)
    return lo, hi


def _replay(outcomes, estimate, bisections):
    """The serial bracket driven by `outcomes` (C_r → slips) as far as they go: (its path, the
    C_r it evaluated in order; its next query (C_r, expected, stage), or None once it ended;
    (lo, hi) once it ended, else None)."""
    gen, path = _serial_bracket(estimate, bisections), []
    try:
        query = next(gen)
        while query[0] in outcomes:
            path.append(query[0])
            query = gen.send(outcomes[query[0]])
    except StopIteration as end:
        return path, None, end.value
    return path, query, None


def _speculate(outcomes, estimate, bisections, J):
    """Up to J C_r of the serial bracket's next steps, unknown to `outcomes`: breadth first
    through the tree of its possible outcomes, each query's expected outcome first."""
    picks, queue = [], deque([outcomes])
    while queue and len(picks) < J:
        assumed = queue.popleft()
        _, query, _ = _replay(assumed, estimate, bisections)
        if query is None:
            continue
        c, expected, _ = query
        if c not in picks:
            picks.append(c)
        queue.extend(({**assumed, c: expected}, {**assumed, c: not expected}))
    return picks


def _bracket(run, slips, record, estimate, bisections, J):
    """``_serial_bracket`` with J evaluations at once: `run(list of C_r)` → their results,
    `slips(result)` → bool, `record(C_r, result)` for each step of the serial path in its order
    (every C_r evaluated but off that path is left out). Returns (lo, hi)."""
    results, recorded = {}, 0                   # C_r → result of every evaluation; steps recorded
    while True:
        outcomes = {c: slips(r) for c, r in results.items()}
        path, query, ends = _replay(outcomes, estimate, bisections)
        for c in path[recorded:]:
            record(c, results[c])
        recorded = len(path)
        if query is None:
            return ends
        points = _speculate(outcomes, estimate, bisections, J)
        if query[2] is not None:
            text, done, total = query[2]
            stages.report(text + ("" if len(points) == 1 else f", {len(points)} points at once"),
                          done=done, total=total)
        results.update(zip(points, run(points)))


def bracket_rounds(steps, J) -> int:
    """Rounds of J points that cover `steps` steps of the serial bracket whatever their outcomes:
    a round covers the full levels of its tree that J points fill, floor(log2(J + 1))."""
    per_round = (J + 1).bit_length() - 1
    return -(-steps // per_round)
