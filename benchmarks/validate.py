"""`make validate`: the published BEM study's claims, one by one, checked with
fem_slip's own commands — every number with its discretisation error.

    .venv/bin/python benchmarks/validate.py [--claims 1a,3b]     (or: make validate)

Each claim is an entry of CLAIMS: what it computes, the rule that gives its
verdict, and the prose that reports it. The computation is split into cached
tasks: each task's result is an entry of the project's on-disk store
(``fem_slip.storage.DiskStore``, ``task-<hash>.npz`` keyed by the task's name)
in benchmarks/results/validation_runs/ (gitignored), the sweeps, stick-points
and critical runs resumable in their own directories there, so a rerun only
computes what is missing. The outputs: benchmarks/results/validation.json,
docs/validation.md (generated), and a PNG + CSV per figure in
benchmarks/results/validation/; ``--claims`` computes and prints only the
claims named, writing none of them.

Concurrent: the tasks the claims need (TASK_GROUPS) are independent, all but
the inflow states (they sit at 1.05 λ_s, so they wait for the sticking task);
``--jobs N`` (default: the cores) computes the missing ones first, N at a time
(``fem_slip.farm``: spawned processes with one BLAS thread each; under
``mpirun -n N`` over the ranks, rank 0 then writing the outputs). The claims
are then evaluated in this process from the store, in the serial order, so
the outputs do not depend on N (tests/test_validate.py checks it byte for
byte); ``--jobs 1`` computes each task where a claim first needs it, with
this process's BLAS threads (more than one changes the round-off, ~1e-15
relative: run it with OPENBLAS_NUM_THREADS=1 for the workers' last digits).

Resolution levels and errors (docs/validation.md, "How the errors are made"):
* curves H_min(λ), F_D(λ): sweeps on the `coarse` and `default` presets
  (BEM pore flow, the published model's half-space); the error of a value is
  |default − coarse|, the change of the last refinement;
* plateaus H_r: the plateau fit's standard error and the level change, in
  quadrature;
* sticking: ``stick-point --accuracy`` (refined quadtrees, half-space map),
  its estimated error; beside it the presets' FEM (sphere cap) and BEM λ_s;
* single states (Q, V, table 4): ``solve(state, accuracy=…)`` with its
  error estimate;
* C_r*: the branch-end bracket's half-width and the level change.
"""
import argparse
import csv
import json
import logging
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np

import fem_slip
from fem_slip import farm, progress
from fem_slip.io.stamp import stamp
from fem_slip.model.coupled import CoupledProblem
from fem_slip.model.grid import FilmGrid
from fem_slip.params import State
from fem_slip.storage import DiskStore, atomic_write, json_text
from fem_slip.workflows import fits
from fem_slip.workflows.critical import CriticalSpec, critical_repulsion
from fem_slip.workflows.sticking import StickSpec, stick_point, trace_level
from fem_slip.workflows.sweep import SweepSpec, converged_rows, run_sweep

HERE = Path(__file__).parent
RUNS = HERE / "results" / "validation_runs"
FIGS = HERE / "results" / "validation"
OUT_JSON = HERE / "results" / "validation.json"
OUT_MD = HERE.parent / "docs" / "validation.md"
CRITICAL_RUNS = HERE / "results" / "critical_runs"     # shared with bench_critical_branches.py

KAPPAS = (2.07e-4, 1.03e-3, 2.07e-3)
CR_SET = (0.0, 1.0, 2.0, 10.0)
LADDER = (0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0)
PUBLISHED_CRITICAL = {2.07e-4: (0.5, 0.0668), 1.03e-3: (2.0, 0.241), 2.07e-3: (3.0, 0.327)}
PUBLISHED_EXPONENT = 0.65
PRESET_PAIR = ("coarse", "default")   # the two film presets whose difference is a curve's error
SWEEP = dict(lam_max=2.0, lam_min=1e-3, n=16, darcy="bem")
STICK_ACCURACY = 0.005
STATE_ACCURACY = 0.01
CRITICAL_ACCURACY = 0.02
MAX_STATE_TIME = 600     # [s] budget of one accurate state
Q_OFFSET = 1.05          # claim 5: λ = 1.05 λ_s(C_r = 0) (at λ_s itself the gap is closed)


# -- cached tasks ------------------------------------------------------------------------------
TASK_TIMES = {}          # task → its compute time [s] when it was computed (the from-scratch cost)


def cached(name, fn):
    """Task `name`'s result (a JSON-able dict with its compute time `_time_s` [s]): the
    store's entry in RUNS, or `fn()` computed now and stored."""
    store = DiskStore(RUNS, prefix="task")
    hit = store.get(name)
    if hit is not None:
        doc = json.loads(hit["json"].tobytes())
        TASK_TIMES[name] = doc.get("_time_s", 0.0)
        return doc
    t0 = time.perf_counter()
    # the task and, inside it, the solvers' own stages (levels, branch steps) on one line
    progress.report(f"validate task {name}", done=len(TASK_TIMES), task=name)
    progress.set_context(f"task {name}")
    doc = fn()
    progress.set_context()
    doc["_time_s"] = time.perf_counter() - t0
    TASK_TIMES[name] = doc["_time_s"]
    store.put(name, json=np.frombuffer(json.dumps(doc, indent=1, default=float).encode(), dtype=np.uint8))
    print(f"  task {name}: {doc['_time_s']:.0f} s", flush=True)
    return doc


def _run_task(task):
    """A farm worker's task: (the parent's store directories, a task function, its arguments).
    The function computes and stores its entry (``cached``); nothing comes back but the name."""
    dirs, fn, args = task
    globals().update(dirs)
    logging.getLogger().setLevel(logging.WARNING)
    fn(*args)
    return f"{fn.__name__}{args}"


def swept(kappa, Cr, preset, short=False):
    """The cached sweep of (κ̄, C_r) on `preset`: SWEEP, or (short) the plateau's 6 values from λ = 0.1."""
    if short:
        return cached(f"sweep_k{kappa:g}_Cr{Cr:g}_{preset}_short", lambda: sweep(kappa, Cr, preset, lam_max=0.1, n=6))
    return cached(f"sweep_k{kappa:g}_Cr{Cr:g}_{preset}", lambda: sweep(kappa, Cr, preset))


def sweep(kappa, Cr, preset, **kw):
    args = {**SWEEP, **kw}
    spec = SweepSpec(kappa=kappa, Cr=Cr, preset=preset, **args)
    name = f"sweep_k{kappa:g}_Cr{Cr:g}_{preset}_{args['lam_max']:g}-{args['lam_min']:g}x{args['n']}"
    d = run_sweep(spec, RUNS / "sweeps" / name, progress=False)
    rows = converged_rows(d)
    return {"status": d["status"], "lam_last_converged": d["lam_last_converged"], "fits": d["fits"],
            "lam": [r["lam"] for r in rows], "H_min": [r["H_min"] for r in rows],
            "F_D": [r["F_D"] for r in rows], "F_L": [r["F_L"] for r in rows], "Q": [r["Q"] for r in rows]}


def accurate_state(kappa, Cr, lam, accuracy=STATE_ACCURACY):
    def run():
        r = fem_slip.solve(State(lam=lam, kappa=kappa, Cr=Cr), solver=fem_slip.SolverOptions(max_time=MAX_STATE_TIME),
                           accuracy=accuracy)
        if not r.converged:
            return {"converged": False, "status": r.report.status}
        f = r.full_fields()
        X, Y = f["X"], f["Y"]
        j = int(np.argmin(np.abs(Y)))
        return {"converged": True, "reached": r.accuracy["reached"], "H_min": r.H_min, "F_D": r.F_D, "F_L": r.F_L,
                "Q": r.Q, "error": r.error_estimate, "mesh": r.mesh,
                "X": X.tolist(), "V_Y0": np.asarray(f["V"])[:, j].tolist(), "H_Y0": np.asarray(f["H"])[:, j].tolist()}
    return cached(f"state_k{kappa:g}_Cr{Cr:g}_lam{lam:.6g}_acc{accuracy:g}", run)


def deflection_split(kappa, Cr, lam, preset="default"):
    """U_Z = K(λP) + K(P_r) along Y = 0 on a preset (BEM): the hydrodynamic and
    repulsive parts of the deflection."""
    def run():
        grid = FilmGrid.preset(preset)
        r = fem_slip.solve(State(lam=lam, kappa=kappa, Cr=Cr), grid, pore=fem_slip.PoreFlowOptions(engine="bem"))
        if not r.converged:
            return {"converged": False, "status": r.report.status}
        pb = CoupledProblem(grid)
        U_h = pb.elastic_apply(lam * r.P.ravel()).reshape(r.P.shape)
        U_r = pb.elastic_apply(r.P_r.ravel()).reshape(r.P.shape)
        return {"converged": True, "X": grid.x.tolist(), "U_hyd": U_h[:, 0].tolist(), "U_rep": U_r[:, 0].tolist(),
                "P": r.P[:, 0].tolist(), "H": r.H[:, 0].tolist(), "H_min": r.H_min}
    return cached(f"split_k{kappa:g}_Cr{Cr:g}_lam{lam:.6g}_{preset}", run)


SENS_STATES = ((2.07e-4, 0.0, 0.06), (2.07e-4, 2.0, 0.06))


def sensitivity(kappa, Cr, lam):
    """One state under the choices a reader may doubt: the pore-flow model
    (BEM on the plane, FEM on a half-ball cap of radius 8/12/16, FEM on the
    sphere, P2 on the cap), the film domain L (same h), and the converged
    reference (refined film, half-space map). H_min, Q, F_D of each."""
    from fem_slip.model.porous.meshes import CapMeshSpec

    def run():
        st = State(lam=lam, kappa=kappa, Cr=Cr)
        grid = FilmGrid.preset("default")
        rows = {}

        def add(label, r):
            rows[label] = ({"H_min": r.H_min, "Q": r.Q, "F_D": r.F_D} if r.converged
                           else {"status": r.report.status})
        PO = fem_slip.PoreFlowOptions
        add("default BEM", fem_slip.solve(st, grid, pore=PO(engine="bem")))
        for R in (8.0, 12.0, 16.0):
            add(f"default FEM half-ball R_cap={R:g}",
                fem_slip.solve(st, grid, pore=PO(cap=CapMeshSpec.preset("default", radius=R))))
        add("default FEM sphere", fem_slip.solve(st, grid, pore=PO(geometry="sphere")))
        add("default FEM P2 half-ball", fem_slip.solve(st, grid, pore=PO(degree=2)))
        for L, n in ((2.25, 24), (4.5, 48)):
            add(f"BEM, domain L={L:g} (h = {L / n:.4f})",
                fem_slip.solve(st, FilmGrid(L=L, n=n, name=f"L{L:g}"), pore=PO(engine="bem")))
        ref = accurate_state(kappa, Cr, lam)
        rows["refined, half-space map (reference)"] = {k: ref[k] for k in ("H_min", "Q", "F_D")}
        return {"state": [kappa, Cr, lam], "rows": rows}
    return cached(f"sens_k{kappa:g}_Cr{Cr:g}_lam{lam:g}", run)


def sticking(kappa):
    def run():
        d = stick_point(StickSpec(kappa=kappa, mesh="adaptive", accuracy=STICK_ACCURACY), RUNS / f"stick_k{kappa:g}",
                        log=lambda *a: None, resume=True)
        presets = {}
        for label, spec, preset in (("coarse FEM P1", StickSpec(kappa=kappa, levels=("coarse",)), "coarse"),
                                    ("default FEM P1", StickSpec(kappa=kappa, levels=("default",)), "default"),
                                    ("coarse BEM", StickSpec(kappa=kappa, darcy="bem", levels=("coarse",)), "coarse"),
                                    ("default BEM", StickSpec(kappa=kappa, darcy="bem", levels=("default",)),
                                     "default")):
            lev = trace_level(spec, preset)
            presets[label] = {k: lev.get(k) for k in ("status", "lambda_s", "H_at_lambda_s", "beta", "beta_error")}
            presets[label]["last4_fit"] = _last_points_fit(lev)
        return {**{k: d[k] for k in ("status", "lambda_s", "lambda_s_error", "beta", "beta_error", "H_at_lambda_s",
                                     "accuracy_reached")},
                "levels": [{k: L.get(k) for k in ("preset", "nodes", "h", "status", "lambda_s", "beta", "beta_points",
                                                  "time_s")} for L in d["levels"]],
                "branch": _branch_of(RUNS / f"stick_k{kappa:g}"),
                "presets": presets}
    return cached(f"stick_k{kappa:g}_acc{STICK_ACCURACY:g}", run)


FEM_STICK_ACCURACY = 0.01
FEM_STICK_RUNS = HERE / "results" / "pore_refined_runs" / "stick"   # shared with bench_pore_refined.py


def sticking_fem(kappa):
    """λ_s by the 3D FEM pore flow (P2 half ball, caps refined with the film) at accuracy
    FEM_STICK_ACCURACY: the finite-element check of the half-space map's sticking point."""
    def run():
        spec = StickSpec(kappa=kappa, mesh="adaptive", accuracy=FEM_STICK_ACCURACY, darcy="fem", degree=2)
        name = f"stick_{kappa:g}_fem_2_halfspace_10_{FEM_STICK_ACCURACY:g}_0"   # bench_pore_refined's task name
        d = stick_point(spec, FEM_STICK_RUNS / name, log=lambda *a: None, resume=True)
        return {k: d[k] for k in ("status", "lambda_s", "lambda_s_error", "beta", "accuracy_reached", "darcy")} | {
            "levels": len(d["levels"])}
    return cached(f"stick_fem_k{kappa:g}_acc{FEM_STICK_ACCURACY:g}", run)


def _branch_of(out_dir):
    rows = list(csv.DictReader(open(Path(out_dir) / "branch.csv")))
    last = rows[-1]["level"]
    return [{"lam": float(r["lam"]), "H_min": float(r["H_min"])} for r in rows if r["level"] == last]


def _last_points_fit(lev):
    """The published procedure: a square-root law through the 4 converged
    branch points closest to the end (as a fixed point that stops there sees)."""
    b = [x for x in lev["branch"] if x["H_min"] > 0 and x["dp_ds"] < 0]
    if len(b) < 4:
        return None
    lam = np.array([x["lam"] for x in b])
    h = np.array([x["H_min"] for x in b])
    try:
        f = fits.sticking_power(lam, h, 4)
    except (ValueError, RuntimeError):
        return None
    return {"lambda_s": f.params["lambda_s"], "beta": f.params["beta"], "beta_error": f.errors["beta"]}


def critical_refined(kappa):
    """C_r* with branch ends on refined films (``critical --accuracy``): the spec and
    directory of bench_critical_branches.py's refined rows, so either script resumes
    the branch ends the other computed (in CRITICAL_RUNS)."""
    def run():
        spec = CriticalSpec.of(kappa, bisections=4, check_sweeps=False, preset="coarse", darcy="bem",
                               lam_min=1e-3, n=16, accuracy=CRITICAL_ACCURACY)
        d = critical_repulsion(spec, CRITICAL_RUNS / f"k{kappa:g}_acc{CRITICAL_ACCURACY:g}", log=lambda *a: None)
        return {"published_route": d["estimate"]["Cr_star"], "Cr_star": d["branches"]["Cr_star"],
                "Cr_star_error": d["branches"]["Cr_star_error"], "Cr_star_lambda0": d["branches"]["Cr_star_lambda0"],
                "bracket": [d["branches"]["Cr_stick"], d["branches"]["Cr_slip"]], "curve": d["branches"]["curve"]}
    return cached(f"critical_k{kappa:g}_refined{CRITICAL_ACCURACY:g}", run)


def _level_times(files):
    """[s] The summed level times of these stick.json files."""
    return float(sum(lev["time_s"] for f in files for lev in json.loads(f.read_text())["levels"]))


def _stored_branch_times():
    """Level times of the stick-point runs the refined tasks resumed (computed by a benchmark)."""
    return _level_times(list(CRITICAL_RUNS.glob("*/branch_Cr=*/stick.json")) + list(RUNS.glob("stick_k*/stick.json")))


def _fem_stick_times():
    """[s] Level times of the FEM stick-points claim 4d reads (computed by bench_pore_refined.py)."""
    return _level_times(FEM_STICK_RUNS.glob(f"stick_*_fem_2_halfspace_10_{FEM_STICK_ACCURACY:g}_0/stick.json"))


def critical(kappa, preset):
    def run():
        spec = CriticalSpec.of(kappa, check_sweeps=False, preset=preset, darcy="bem")
        d = critical_repulsion(spec, RUNS / f"critical_k{kappa:g}_{preset}", progress=False, log=lambda *a: None)
        return {"published_route": d["estimate"]["Cr_star"], "H_close": d["estimate"]["H_close"],
                "Cr_star": d["branches"]["Cr_star"], "Cr_star_error": d["branches"]["Cr_star_error"],
                "bracket": [d["branches"]["Cr_stick"], d["branches"]["Cr_slip"]], "curve": d["branches"]["curve"]}
    return cached(f"critical_k{kappa:g}_{preset}_bem", run)


# -- helpers -----------------------------------------------------------------------------------
def at(s, lam, key="H_min"):
    """s[key] at λ (log-log interpolation of a sweep's converged rows)."""
    x, y = np.log(s["lam"][::-1]), np.array(s[key][::-1])
    if not (x[0] - 1e-9 <= np.log(lam) <= x[-1] + 1e-9):
        return None
    return float(np.interp(np.log(lam), x, y))


def leveled(a, b):
    """(finest value, error = |finest − coarser|)."""
    return (None, None) if a is None or b is None else (b, abs(b - a))


def plateau_value(s):
    f = s["fits"].get("plateau")
    return None if f is None or f.get("undetermined") else (f["params"]["H_r"], f["errors"]["H_r"])


def fit_exp_law(Cr, Hr, err):
    """C_r = a exp(b H_r) + c, weighted by the H_r errors mapped through the slope."""
    from scipy.optimize import curve_fit
    Cr, Hr, err = map(np.asarray, (Cr, Hr, err))
    b0 = np.polyfit(Hr, np.log(Cr), 1)[0]
    f = lambda h, a, b, c: a * np.exp(b * h) + c
    p0 = [float(np.exp(np.polyfit(Hr, np.log(Cr), 1)[1])), b0, 0.0]
    sigma = np.maximum(np.abs(p0[0] * b0 * np.exp(b0 * Hr)) * err, 1e-3 * Cr)
    p, cov = curve_fit(f, Hr, Cr, p0=p0, sigma=sigma, absolute_sigma=False, maxfev=20000)
    e = np.sqrt(np.maximum(np.diag(cov), 0))
    return {"a": float(p[0]), "b": float(p[1]), "c": float(p[2]),
            "errors": {"a": float(e[0]), "b": float(e[1]), "c": float(e[2])}}


def power_fit(x, y, yerr):
    """y ≈ C x^g in log-log (weighted): (g, its error)."""
    lx, ly = np.log(x), np.log(y)
    w = 1.0 / np.maximum(np.asarray(yerr) / np.asarray(y), 1e-6) ** 2
    A = np.vstack([lx, np.ones_like(lx)]).T
    W = np.diag(w)
    cov = np.linalg.inv(A.T @ W @ A)
    c = cov @ A.T @ W @ ly
    res = ly - A @ c
    chi2 = float(res @ W @ res) / max(len(x) - 2, 1)
    return float(c[0]), float(np.sqrt(cov[0, 0] * max(chi2, 1.0)))


def write_csv(name, header, rows):
    FIGS.mkdir(parents=True, exist_ok=True)
    with open(FIGS / f"{name}.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


# -- the quantities the claims share -------------------------------------------------------------
# the sweeps (κ̄, C_r): κ̄ ∈ {0, 2.07e-4} × C_r ∈ CR_SET; the published critical strengths; C_r = 0, 10 at
# the other κ̄ — each on both presets of PRESET_PAIR
SWEEP_PAIRS = ([(k, c) for k in (0.0, 2.07e-4) for c in CR_SET] + [(k, PUBLISHED_CRITICAL[k][0]) for k in KAPPAS]
               + [(k, c) for k in KAPPAS[1:] for c in (0.0, 10.0)])


def confirmed(ok) -> str:
    return "confirmed" if ok else "differs"


class Study:
    """The numbers several claims share, each computed (from cached tasks) on first use,
    so a subset of the claims runs only the tasks it needs. The properties named in
    SECTIONS are validation.json's sections."""

    def __init__(self):
        self.sweeps, self._stick = {}, {}

    def sweep(self, kappa, Cr, preset):
        if (kappa, Cr, preset) not in self.sweeps:
            self.sweeps[kappa, Cr, preset] = swept(kappa, Cr, preset)
        return self.sweeps[kappa, Cr, preset]

    @cached_property
    def exponent(self):
        """H_min ∝ λ^a of the impermeable particle at a neutral wall, per level, and the local slope."""
        a_lv = []
        for p in PRESET_PAIR:
            f = fits.strong_flow_exponent(self.sweep(0.0, 0.0, p)["lam"], self.sweep(0.0, 0.0, p)["H_min"])
            a_lv.append((f.params["a"], f.errors["a"]))
        sd = self.sweep(0.0, 0.0, "default")
        lam_d, h_d = np.array(sd["lam"]), np.array(sd["H_min"])
        slope = np.diff(np.log(h_d)) / np.diff(np.log(lam_d))
        return {"value": a_lv[-1][0], "error": float(np.hypot(a_lv[-1][1], a_lv[-1][0] - a_lv[0][0])),
                "lam_range": [0.25, 2.0], "levels": a_lv,
                "local": {"lam": np.sqrt(lam_d[:-1] * lam_d[1:]).tolist(), "slope": slope.tolist()}}

    @cached_property
    def weak(self):
        """The refined neutral-wall states below the presets' reach: λ = 1e-4 and 1e-3."""
        return accurate_state(0.0, 0.0, 1e-4, 0.02), accurate_state(0.0, 0.0, 1e-3, 0.01)

    @cached_property
    def plateau(self):
        """H_r(C_r) of short impermeable sweeps over LADDER, and the law C_r = a e^(b H_r) + c."""
        plat = []
        for c in LADDER:
            v = [plateau_value(swept(0.0, c, p, short=True)) for p in PRESET_PAIR]
            if None in v:
                continue
            H, e_fit = v[-1]
            plat.append((c, H, float(np.hypot(e_fit, v[-1][0] - v[0][0]))))
        Cr_p, Hr_p, Er_p = map(list, zip(*plat))
        return {"Cr": Cr_p, "H_r": Hr_p, "H_r_error": Er_p, "fit": fit_exp_law(Cr_p, Hr_p, Er_p)}

    @cached_property
    def forces(self):
        """F_D at λ = 2 and F_D, F_L at λ = 1e-3 per C_r, each (value, error); the neutral wall's
        weak-flow values from the refined state (the presets cannot resolve it at 1e-3)."""
        def lv(c, lam, key):
            return leveled(at(self.sweep(0.0, c, "coarse"), lam, key), at(self.sweep(0.0, c, "default"), lam, key))
        weak3 = self.weak[1]
        return {"FD_hi": {c: lv(c, 2.0, "F_D") for c in CR_SET},
                "FD_lo": {0.0: (weak3["F_D"], weak3["error"]["F_D"] * abs(weak3["F_D"])),
                          **{c: lv(c, 1e-3, "F_D") for c in CR_SET[1:]}},
                "FL_lo": {0.0: (weak3["F_L"], weak3["error"]["F_L"] * abs(weak3["F_L"])),
                          **{c: lv(c, 1e-3, "F_L") for c in CR_SET[1:]}}}

    def stick_of(self, kappa):
        """The sticking task at κ̄ (C_r = 0: refined branch ends and the presets' beside them)."""
        if kappa not in self._stick:
            self._stick[kappa] = sticking(kappa)
        return self._stick[kappa]

    @property
    def stick(self):
        return {k: self.stick_of(k) for k in KAPPAS}

    @cached_property
    def sticking(self):
        # H_close: the published quantity — H_min at the last converged λ of a sweep before it sticks
        # (default preset, BEM); H_at_lambda_s: the gap at the branch end (0 at contact)
        ST = self.stick
        return [{"kappa": k, "lambda_s": ST[k]["lambda_s"], "lambda_s_error": ST[k]["lambda_s_error"],
                 "beta": ST[k]["beta"], "beta_error": ST[k]["beta_error"], "status": ST[k]["status"],
                 "H_at_lambda_s": ST[k]["H_at_lambda_s"], "H_close": self.sweep(k, 0.0, "default")["H_min"][-1],
                 "H_close_lambda": self.sweep(k, 0.0, "default")["lam"][-1],
                 "presets": ST[k]["presets"], "levels": ST[k]["levels"]} for k in KAPPAS]

    @cached_property
    def sticking_fem(self):
        """λ_s by the FEM pore flow on refined films beside the half-space map's (claim 4d); None
        when a FEM run has no λ_s with an estimate (the claim is then left out)."""
        rows = [{"kappa": k, "fem": sticking_fem(k), "halfspace": {key: self.stick[k][key] for key in
                                                                    ("status", "lambda_s", "lambda_s_error")}}
                for k in KAPPAS]
        ok = all(r[e]["lambda_s"] is not None and r[e]["lambda_s_error"] is not None
                 for r in rows for e in ("fem", "halfspace"))
        return rows if ok else None

    @cached_property
    def sticking_exponent(self):
        lam_s = np.array([self.stick[k]["lambda_s"] for k in KAPPAS])
        err_s = np.array([self.stick[k]["lambda_s_error"] for k in KAPPAS])
        g, g_err = power_fit(np.array(KAPPAS), lam_s, err_s)
        return {"value": g, "error": g_err}

    @cached_property
    def inflow(self):
        """Claim 5's accurate states at λ = Q_OFFSET λ_s(κ̄ = 2.07e-4) per C_r (None: one did not converge)."""
        lam_q = Q_OFFSET * self.stick_of(2.07e-4)["lambda_s"]
        QS = {c: accurate_state(*args) for c, args in inflow_tasks(self)}
        if not all(QS[c]["converged"] for c in CR_SET):
            return None

        def side(c, sgn, fn):
            X, V = np.array(QS[c]["X"]), np.array(QS[c]["V_Y0"])
            m = sgn * X > 0
            i = int(np.argmin(V[m]) if fn == "min" else np.argmax(V[m]))
            return float(V[m][i]), float(X[m][i])
        lag, Xl = map(list, zip(*[side(c, -1, "min") for c in CR_SET]))      # lagging side X < 0
        lead, Xr = map(list, zip(*[side(c, +1, "max") for c in CR_SET]))     # leading side X > 0
        return {"lam": lam_q, "states": QS, "Q": [QS[c]["Q"] for c in CR_SET],
                "Q_error": [QS[c]["error"]["Q"] * abs(QS[c]["Q"]) for c in CR_SET],
                "lag": lag, "X_lag": Xl, "lead": lead, "X_lead": Xr}

    @cached_property
    def critical(self):
        CR = {(k, p): critical(k, p) for k in KAPPAS for p in PRESET_PAIR}
        crit = []
        for k in KAPPAS:
            a_, b = CR[k, "coarse"], CR[k, "default"]
            r = critical_refined(k)
            crit.append({"kappa": k, "Cr_star": r["Cr_star"], "Cr_star_error": r["Cr_star_error"],
                         "Cr_star_published_route": r["published_route"], "published_value": PUBLISHED_CRITICAL[k][0],
                         "bracket": r["bracket"], "curve": r["curve"], "Cr_star_lambda0": r["Cr_star_lambda0"],
                         "presets": {"coarse BEM": a_["Cr_star"], "default BEM": b["Cr_star"]},
                         "published_route_levels": [a_["published_route"], b["published_route"]]})
        return crit

    @cached_property
    def table4(self):
        """The published critical strengths: the accurate state at the lowest published λ, and how far
        the default sweep gets."""
        t4 = []
        for k in KAPPAS:
            c, lam = PUBLISHED_CRITICAL[k]
            st, s = accurate_state(k, c, lam), self.sweep(k, c, "default")
            t4.append({"kappa": k, "Cr": c, "lam": lam, "H_min": st.get("H_min"),
                       "H_min_error": None if not st["converged"] else st["error"]["H_min"] * st["H_min"],
                       "lam_min_reached": min(s["lam"]) if s["lam"] else None, "sweep_status": s["status"]})
        return t4

    @cached_property
    def splits(self):
        """Claim 9: the deflection split per κ̄ at its published critical state."""
        return {k: deflection_split(k, *PUBLISHED_CRITICAL[k]) for k in KAPPAS}

    @cached_property
    def sensitivity(self):
        return [sensitivity(*x) for x in SENS_STATES]


SECTIONS = ("exponent", "plateau", "sticking", "sticking_fem", "sticking_exponent", "critical", "table4",
            "sensitivity")


# -- the tasks, for computing them concurrently ---------------------------------------------------
def _sweeps(pairs, presets=PRESET_PAIR):
    return [(swept, (k, c, p)) for k, c in pairs for p in presets]


# the tasks behind each group of numbers, longest first (the farm starts them in this order)
TASK_GROUPS = {
    "critical": lambda: [(critical_refined, (k,)) for k in KAPPAS] + [(critical, (k, p)) for k in KAPPAS
                                                                       for p in PRESET_PAIR],
    "stick": lambda: [(sticking, (k,)) for k in KAPPAS],
    "stick_q": lambda: [(sticking, (2.07e-4,))],          # the inflow states' λ_s
    "stick_fem": lambda: [(sticking_fem, (k,)) for k in KAPPAS],
    "sensitivity": lambda: [(sensitivity, x) for x in SENS_STATES],
    "table4": lambda: [(accurate_state, (k, *PUBLISHED_CRITICAL[k])) for k in KAPPAS] +
                      _sweeps([(k, PUBLISHED_CRITICAL[k][0]) for k in KAPPAS], ("default",)),
    "weak": lambda: [(accurate_state, (0.0, 0.0, 1e-4, 0.02)), (accurate_state, (0.0, 0.0, 1e-3, 0.01))],
    "splits": lambda: [(deflection_split, (k, *PUBLISHED_CRITICAL[k])) for k in KAPPAS],
    "neutral": lambda: _sweeps([(0.0, 0.0)]),
    "impermeable": lambda: _sweeps([(0.0, c) for c in CR_SET]),
    "kappa2": lambda: _sweeps([(2.07e-4, c) for c in CR_SET[1:]]),
    "published": lambda: _sweeps([(k, PUBLISHED_CRITICAL[k][0]) for k in KAPPAS]),
    "strong": lambda: _sweeps([(k, 10.0) for k in KAPPAS], ("default",)),
    "stick_sweeps": lambda: _sweeps([(k, 0.0) for k in KAPPAS], ("default",)),
    "all_sweeps": lambda: _sweeps(SWEEP_PAIRS),
    "plateau": lambda: [(swept, (0.0, c, p, True)) for c in LADDER for p in PRESET_PAIR],
}
# what each claim's numbers need ("inflow": the states at 1.05 λ_s, after "stick_q")
CLAIM_GROUPS = {"1a": ("neutral",), "1b": ("neutral", "weak"), "2a": ("plateau",), "2b": ("impermeable", "kappa2"),
                "3a": ("impermeable", "weak"), "3b": ("impermeable", "weak"), "3c": ("impermeable", "weak"),
                "4a": ("stick",), "4b": ("stick", "stick_sweeps"), "4c": ("stick", "stick_sweeps"),
                "4d": ("stick", "stick_fem"),
                "5a": ("stick_q", "inflow"), "5b": ("stick_q", "inflow"), "6a": ("critical",), "6b": ("critical",),
                "6c": ("critical",), "7a": ("published", "neutral"), "7b": ("table4",), "8": ("strong", "stick"),
                "9": ("splits",)}


def inflow_tasks(study):
    """Claim 5's states, at λ = Q_OFFSET λ_s(κ̄ = 2.07e-4) per C_r (needs the sticking task)."""
    lam_q = Q_OFFSET * study.stick_of(2.07e-4)["lambda_s"]
    return [(c, (2.07e-4, c, round(lam_q, 6))) for c in CR_SET]


def compute_tasks(study, groups, jobs):
    """The tasks of `groups` computed with ``fem_slip.farm`` (`jobs` processes or the MPI ranks),
    each once: the independent ones at once, then the inflow states. They are stored (RUNS);
    the claims read them from there."""
    dirs = {"RUNS": RUNS, "CRITICAL_RUNS": CRITICAL_RUNS, "FEM_STICK_RUNS": FEM_STICK_RUNS}
    order = [g for g in TASK_GROUPS if g in groups]
    waves = [list(dict.fromkeys(t for g in order for t in TASK_GROUPS[g]()))]
    if "inflow" in groups:
        waves.append(lambda: [(accurate_state, args) for _, args in inflow_tasks(study)])
    for w, tasks in enumerate(waves):
        tasks = tasks() if callable(tasks) else tasks
        count = iter(range(1, len(tasks) + 1))
        farm.map(_run_task, [(dirs, fn, args) for fn, args in tasks], jobs,
                 done=lambda i, name: progress.report(f"validate task {name} stored", done=next(count),
                                                      total=len(tasks), wave=w + 1))


# -- the claims --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Claim:
    """One published statement: `compute(study)` gathers its numbers (None: they cannot be had,
    and the claim is left out), `rule(v)` gives the verdict, `evidence(v)` the numbers behind
    it; `use` and `cause` (a text, or a function of v) advise where the claim can differ."""
    id: str
    title: str
    compute: Callable
    rule: Callable
    evidence: Callable
    use: Callable | str | None = None
    cause: Callable | str | None = None

    def check(self, study) -> dict | None:
        v = self.compute(study)
        if v is None:
            return None
        doc = {"claim": f"{self.id}: {self.title}", "verdict": self.rule(v), "evidence": self.evidence(v)}
        for key, text in (("use", self.use), ("cause", self.cause)):
            if text is not None:
                doc[key] = text(v) if callable(text) else text
        return doc


def _fem_apart(r):
    return abs(r["fem"]["lambda_s"] / r["halfspace"]["lambda_s"] - 1)


def _fem_bound(r):
    return max(0.01, (r["fem"]["lambda_s_error"] + r["halfspace"]["lambda_s_error"]) / r["halfspace"]["lambda_s"])


def _exponent(s):
    e = s.exponent
    mid, slope = np.array(e["local"]["lam"]), np.array(e["local"]["slope"])
    strong = slope[mid >= 0.2]
    return {**e, "slope_min": strong.min(), "slope_max": strong.max()}


def _plateaus_vs_kappa(s):
    dk = []
    for c in CR_SET[1:]:
        p0, p1 = plateau_value(s.sweep(0.0, c, "default")), plateau_value(s.sweep(2.07e-4, c, "default"))
        c0, c1 = plateau_value(s.sweep(0.0, c, "coarse")), plateau_value(s.sweep(2.07e-4, c, "coarse"))
        if None in (p0, p1, c0, c1):
            continue
        err = float(np.sqrt(p0[1] ** 2 + p1[1] ** 2 + (p0[0] - c0[0]) ** 2 + (p1[0] - c1[0]) ** 2))
        dk.append((c, p0[0], p1[0], err))
    return dk


def _drag_spread(s):
    vals = [v for v, _ in s.forces["FD_hi"].values()]
    return {"FD": s.forces["FD_hi"], "spread": (max(vals) - min(vals)) / np.mean(vals)}


def _fold_cause(s):
    """4b's cause: the presets' folds, and the free-exponent fits on `coarse`."""
    st = {x["kappa"]: x for x in s.sticking}
    folds = [(k, lab, p) for k in KAPPAS for lab, p in st[k]["presets"].items() if p["status"] == "fold"]
    fit4 = [st[k]["presets"]["coarse BEM"].get("last4_fit") for k in KAPPAS]
    return ("a square root is the signature of a fold (a saddle-node), and unresolved pore flow "
            "makes folds: " + ("; ".join(f"{lab} at κ̄={k:g} turns at λ = {p['lambda_s']:.4g}, "
                                         f"H_min = {p['H_at_lambda_s']:.3g}, approached with β = "
                                         f"{p['beta']:.2f}" for k, lab, p in folds) or "none here") +
            ". The coarseness of the film grid alone does not give it: with the BEM map the "
            "free-exponent fit through the last 4 branch points on `coarse` gives β = " +
            ", ".join("–" if f is None else f"{f['beta']:.2f}" for f in fit4) + ".")


def _exponent_cause(s):
    """4c's cause: the exponent from the uniform presets' λ_s, biased by the grid."""
    st = {x["kappa"]: x for x in s.sticking}
    pre = "; ".join(f"κ̄={k:g}: coarse FEM P1 {st[k]['presets']['coarse FEM P1']['lambda_s']:.4g}, default FEM P1 "
                    f"{st[k]['presets']['default FEM P1']['lambda_s']:.4g}, coarse BEM "
                    f"{st[k]['presets']['coarse BEM']['lambda_s']:.4g} vs refined {st[k]['lambda_s']:.4g}"
                    for k in KAPPAS)
    gp = {}
    for lab in ("coarse FEM P1", "default FEM P1", "coarse BEM", "default BEM"):
        v = [st[k]["presets"][lab]["lambda_s"] for k in KAPPAS]
        if None not in v:
            gp[lab] = float(np.polyfit(np.log(KAPPAS), np.log(v), 1)[0])
    return ("the exponent depends on how well λ_s is resolved — from the uniform presets' λ_s it is " +
            ", ".join(f"{g:.3f} ({lab})" for lab, g in gp.items()) +
            "; a λ_s biased by the grid (" + pre + ") biases the power law.")


def _critical_exponents(s):
    """The strong-flow exponent over [λ_lowest published, 2] at the published critical strengths."""
    ex = []
    for k in KAPPAS:
        c = PUBLISHED_CRITICAL[k][0]
        v = [fits.strong_flow_exponent(s.sweep(k, c, p)["lam"], s.sweep(k, c, p)["H_min"],
                                       lam_from=PUBLISHED_CRITICAL[k][1]).params["a"] for p in PRESET_PAIR]
        ex.append((k, v[-1], abs(v[-1] - v[0])))
    return {"ex": ex, "a": s.exponent["value"]}


def _split(s):
    """Claim 9's comparison at the smallest gap on each side (None per κ̄: not converged)."""
    ev, ok = [], []
    for k, d in s.splits.items():
        c, lam = PUBLISHED_CRITICAL[k]
        if not d["converged"]:
            ev.append(f"κ̄={k:g}: {d['status']}")
            ok.append(None)
            continue
        X = np.array(d["X"])
        Uh, Ur = np.array(d["U_hyd"]), np.array(d["U_rep"])
        i_lag = int(np.argmin(np.where(X < 0, d["H"], np.inf)))
        i_lead = int(np.argmin(np.where(X > 0, d["H"], np.inf)))
        ok.append(abs(Ur[i_lag]) > abs(Uh[i_lag]) and abs(Uh[i_lead]) > abs(Ur[i_lead]))
        ev.append(f"κ̄={k:g}, C_r={c:g}, λ={lam:g}: lagging X={X[i_lag]:.2f} U_rep {Ur[i_lag]:.3g} / U_hyd "
                  f"{Uh[i_lag]:.3g}; leading X={X[i_lead]:.2f} U_rep {Ur[i_lead]:.3g} / U_hyd {Uh[i_lead]:.3g}")
    return {"evidence": ev, "ok": ok}


def _critical_use(v):
    return ("C_r* = " + ", ".join(f"{c['Cr_star']:.3g} ± {c['Cr_star_error']:.2g} (κ̄={c['kappa']:g})" for c in v) +
            " from the refined branch ends.")


def _critical_cause(v):
    return ("the published route equates the impermeable plateau H_r(C_r*) with the closest gap "
            "before sticking at C_r = 0, but the permeable film at C_r* is not the impermeable one: "
            "that route gives " + ", ".join(f"{c['Cr_star_published_route']:.3g}" for c in v) +
            " here too, above the branch ends — a reproduction of the published trend by the "
            "published procedure.")


def _ascending(x):
    return all(b > a for a, b in zip(x, x[1:]))


def _descending(x):
    return all(b < a for a, b in zip(x, x[1:]))


CLAIMS = [
    Claim("1a", "impermeable, neutral wall: H_min ∝ λ^0.5 at strong flow", _exponent,
          lambda v: confirmed(abs(v["value"] - 0.5) <= max(2 * v["error"], 0.03)),
          lambda v: f"fitted exponent {v['value']:.3f} ± {v['error']:.3f} over λ ∈ [0.25, 2] (levels "
                    f"{', '.join(f'{x:.3f}' for x, _ in v['levels'])}); local slope d ln H_min / d ln λ "
                    f"{v['slope_min']:.3f}–{v['slope_max']:.3f} for λ ∈ [0.2, 2] (default), "
                    f"rising below; rule: |a − 0.5| ≤ max(2σ, 0.03)",
          use=lambda v: f"H_min ≈ {v['levels'][-1][0]:.2f}-power of λ over λ ∈ [0.25, 2] (a local power law: the "
                        f"slope never falls below {v['slope_min']:.2f} in the studied range).",
          cause="a square root read off a log-log plot over a decade is within 0.05–0.08 of these slopes; "
                "the slope is not constant (it grows as λ falls, towards weak deformation)."),
    # a neutral-wall sweep ends `under_resolved` where the grid cannot resolve the
    # outlet (docs/formulation.md); it must never end `stick` or `fold`
    Claim("1b", "impermeable, neutral wall: slips at every λ",
          lambda s: {"ends": {p: s.sweep(0.0, 0.0, p)["status"] for p in PRESET_PAIR}, "weak": s.weak},
          lambda v: confirmed(all(e in ("complete", "under_resolved") for e in v["ends"].values()) and
                              all(w["converged"] for w in v["weak"])),
          lambda v: f"sweeps from λ = 2 end {', '.join(f'{e} ({p})' for p, e in v['ends'].items())}, never "
                    f"stick or fold; refined λ = 1e-3 and 1e-4 converged, the latter with "
                    f"H_min = {v['weak'][0].get('H_min', float('nan')):.4g} (estimated error "
                    f"{v['weak'][0].get('error', {}).get('H_min', float('nan')):.1%})"),
    Claim("2a", "repulsive wall: H_min tends to a plateau H_r(C_r) rising with C_r", lambda s: s.plateau,
          lambda v: confirmed(_ascending(v["H_r"])),
          lambda v: "H_r = " + ", ".join(f"{h:.4f}±{e:.1g} (C_r={c:g})"
                                         for c, h, e in zip(v["Cr"], v["H_r"], v["H_r_error"])) +
                    f"; C_r = a e^(b H_r) + c with a = {v['fit']['a']:.3g} ± {v['fit']['errors']['a']:.2g}, "
                    f"b = {v['fit']['b']:.3g} ± {v['fit']['errors']['b']:.2g}, c = {v['fit']['c']:.3g} ± "
                    f"{v['fit']['errors']['c']:.2g}"),
    Claim("2b", "the plateau values do not depend on κ̄", _plateaus_vs_kappa,
          lambda dk: confirmed(all(abs(b - a) <= max(2 * e, 0.005 * a) for _, a, b, e in dk)) if dk
          else "cannot tell",
          lambda dk: "; ".join(f"C_r={c:g}: H_r {a:.4f} (κ̄=0) vs {b:.4f} (κ̄=2.07e-4), "
                               f"difference {b - a:+.4f} ± {e:.1g}" for c, a, b, e in dk)),
    Claim("3a", "F_D independent of C_r at strong flow", _drag_spread,
          lambda v: confirmed(v["spread"] < 0.02),
          lambda v: "F_D(λ=2) = " + ", ".join(f"{v['FD'][c][0]:.4f}±{v['FD'][c][1]:.1g} (C_r={c:g})"
                                              for c in CR_SET) + f": spread {v['spread']:.2%} (rule < 2 %)"),
    Claim("3b", "F_D lower for stronger repulsion at weak flow", lambda s: s.forces["FD_lo"],
          lambda FD: confirmed(_descending([FD[c][0] for c in CR_SET])),
          lambda FD: "F_D(λ=1e-3) = " + ", ".join(f"{FD[c][0]:.4g}±{FD[c][1]:.1g} (C_r={c:g})" for c in CR_SET)),
    Claim("3c", "at a repulsive wall the pressure is nearly symmetric at weak flow (lift ≈ 0)",
          lambda s: {c: s.forces["FL_lo"][c][0] / s.forces["FD_lo"][c][0] for c in CR_SET},
          lambda r: confirmed(max(abs(r[c]) for c in CR_SET[1:]) < 0.1 * abs(r[0.0])),
          lambda r: "F_L/F_D at λ = 1e-3: " + ", ".join(f"{r[c]:.3g} (C_r={c:g})" for c in CR_SET) +
                    "; rule: every C_r > 0 below a tenth of the neutral wall's"),
    Claim("4a", "permeable particle, neutral wall: it sticks at a finite λ_s", lambda s: s.stick,
          lambda ST: confirmed(all(ST[k]["status"] in ("contact", "fold") for k in KAPPAS)),
          lambda ST: "; ".join(f"κ̄={k:g}: {ST[k]['status']} at λ_s = {ST[k]['lambda_s']:.5g} ± "
                               f"{ST[k]['lambda_s_error']:.1g}" for k in KAPPAS)),
    Claim("4b", "H_min ∝ (λ − λ_s)^0.5 on approach",
          lambda s: {"betas": [(s.stick[k]["beta"], s.stick[k]["beta_error"]) for k in KAPPAS],
                     "last4": {k: s.stick[k]["presets"]["coarse BEM"].get("last4_fit") for k in KAPPAS},
                     "cause": _fold_cause(s)},
          lambda v: confirmed(all(abs(b - 0.5) <= 2 * e for b, e in v["betas"])),
          lambda v: "β = " + ", ".join(f"{b:.3f} ± {e:.3f}" for b, e in v["betas"]) +
                    " on the finest refined level (≥ 6 states within 10 % of λ_s): the gap closes "
                    "linearly, at contact, not at a fold. A free-exponent fit through the last 4 "
                    "branch points of the coarse BEM preset (the published procedure) gives: " +
                    "; ".join(f"κ̄={k:g}: {f['beta']:.2f}" for k, f in v["last4"].items() if f),
          use="H_min ≈ A (λ − λ_s) near sticking (β = 1): the gap closes at contact, there is no "
              "turning point and no hysteresis at C_r = 0.",
          cause=lambda v: v["cause"]),
    Claim("4c", "λ_s ∝ κ̄^0.65", lambda s: {**s.sticking_exponent, "cause": _exponent_cause(s)},
          lambda e: confirmed(abs(e["value"] - PUBLISHED_EXPONENT) <= 2 * e["error"]),
          lambda e: f"λ_s ∝ κ̄^{e['value']:.3f} ± {e['error']:.3f} (three κ̄, weighted log-log fit); "
                    f"difference from 0.65: {e['value'] - PUBLISHED_EXPONENT:+.3f}",
          use=lambda e: f"λ_s ∝ κ̄^{e['value']:.3f} ± {e['error']:.3f} (C_r = 0, L_r = 0.1, R/h0 = 10).",
          cause=lambda e: e["cause"]),
    Claim("4d", "cross-check: the 3D FEM pore flow (P2, caps refined with the film) gives the half-space "
          "map's λ_s", lambda s: s.sticking_fem,
          lambda R: confirmed(all(_fem_apart(r) <= _fem_bound(r) for r in R)),
          lambda R: "; ".join(f"κ̄={r['kappa']:g}: FEM {r['fem']['lambda_s']:.5g} ± {r['fem']['lambda_s_error']:.1g}"
                              f" vs half-space {r['halfspace']['lambda_s']:.5g} ± {r['halfspace']['lambda_s_error']:.1g}"
                              f" ({100 * _fem_apart(r):.2f} % apart; FEM accuracy "
                              f"{'reached' if r['fem']['accuracy_reached'] else 'NOT reached'})" for r in R) +
                    "; rule: apart ≤ max(1 %, the two estimates)",
          cause="Not a published claim: the independent finite-element check of the half-space formulation "
                "(docs/pore-flow.md, \"Refined films\")."),
    Claim("5a", "near a repulsive wall Q > 0 and decreasing with C_r", lambda s: s.inflow,
          lambda v: confirmed(all(q > 0 for q in v["Q"]) and _descending(v["Q"])),
          lambda v: f"λ = {v['lam']:.5g} (1.05 λ_s): Q = " +
                    ", ".join(f"{q:.4g}±{e:.1g} (C_r={c:g})" for q, e, c in zip(v["Q"], v["Q_error"], CR_SET))),
    Claim("5b", "V < 0 at the lagging edge, > 0 at the leading edge, both weakening with C_r", lambda s: s.inflow,
          lambda v: confirmed(all(x < 0 for x in v["lag"]) and all(x > 0 for x in v["lead"]) and
                              all(abs(b) < abs(a) for a, b in zip(v["lag"], v["lag"][1:])) and
                              _descending(v["lead"])),
          lambda v: "along Y = 0: min V on X < 0 " + ", ".join(f"{x:.3g} at X={X:.2f}" for x, X in zip(v["lag"], v["X_lag"])) +
                    "; max V on X > 0 " + ", ".join(f"{x:.3g} at X={X:.2f}" for x, X in zip(v["lead"], v["X_lead"])) +
                    f" (C_r = {', '.join(f'{c:g}' for c in CR_SET)})"),
    Claim("6a", "a critical repulsion C_r*(κ̄) exists (slip above, stick below)", lambda s: s.critical,
          lambda crit: confirmed(all(any(x["status"] in ("contact", "fold") for x in c["curve"]) and
                                     any(x["status"] == "slips" for x in c["curve"]) for c in crit)),
          lambda crit: "; ".join(
              f"κ̄={c['kappa']:g}: C_r* = {c['Cr_star']:.3g} ± {c['Cr_star_error']:.2g} (refined branch ends, "
              f"bracket {c['bracket'][0]:.3g}–{c['bracket'][1]:.3g} at lam_min = 1e-3, contact curve "
              f"extrapolated to λ = 0: {'–' if c['Cr_star_lambda0'] is None else format(c['Cr_star_lambda0'], '.3g')}; "
              f"presets coarse/default BEM "
              f"{c['presets']['coarse BEM']:.3g}/{c['presets']['default BEM']:.3g})" for c in crit)),
    Claim("6b", "C_r* grows with κ̄", lambda s: s.critical,
          lambda crit: confirmed(all(y["Cr_star"] - x["Cr_star"] > x["Cr_star_error"] + y["Cr_star_error"]
                                     for x, y in zip(crit, crit[1:]))),
          lambda crit: "branch-end C_r* " + ", ".join(f"{c['Cr_star']:.3g}" for c in crit) +
                       "; the published route (plateau H_r = closest gap) gives " +
                       ", ".join(f"{c['Cr_star_published_route']:.3g}" for c in crit) +
                       (" (growing)" if _ascending([c["Cr_star_published_route"] for c in crit]) else " (not monotone)") +
                       "; rule: each step larger than the two errors",
          use=_critical_use, cause=_critical_cause),
    Claim("6c", "the published critical values C_r = 0.5, 2, 3", lambda s: s.critical,
          lambda crit: confirmed(all(abs(c["published_value"] - c["Cr_star"]) <= 2 * c["Cr_star_error"] for c in crit)),
          lambda crit: "; ".join(f"κ̄={c['kappa']:g}: published {c['published_value']:g}, fem_slip {c['Cr_star']:.3g} ± "
                                 f"{c['Cr_star_error']:.2g} (published route {c['Cr_star_published_route']:.3g})"
                                 for c in crit),
          use=_critical_use, cause=_critical_cause),
    Claim("7a", "at the published critical strengths H_min ∝ λ^0.5 like an impermeable particle", _critical_exponents,
          lambda v: confirmed(all(abs(a - v["a"]) <= 0.05 + 2 * e for _, a, e in v["ex"])),
          lambda v: "exponent over [λ_lowest published, 2]: " +
                    ", ".join(f"{a:.3f}±{e:.2g} (κ̄={k:g})" for k, a, e in v["ex"]) +
                    f"; impermeable neutral wall {v['a']:.3f}"),
    Claim("7b", "the lowest λ reached at the critical strengths (published 0.0668, 0.241, 0.327)", lambda s: s.table4,
          lambda t4: "differs" if all(r["lam_min_reached"] and r["lam_min_reached"] < 0.5 * r["lam"] for r in t4)
          else "cannot tell",
          lambda t4: "; ".join(f"κ̄={r['kappa']:g}, C_r={r['Cr']:g}: H_min(λ={r['lam']:g}) = "
                               f"{r['H_min']:.4g} ± {r['H_min_error']:.1g}, sweep reaches λ = "
                               f"{r['lam_min_reached']:.3g} ({r['sweep_status']})" for r in t4),
          use=lambda t4: ("at those strengths fem_slip's states converge to λ = " +
                          ", ".join(f"{r['lam_min_reached']:.3g}" for r in t4) +
                          " (the end of its sweeps): the published lowest λ are where its fixed point stopped, "
                          "not a property of the model."),
          cause="the under-relaxed fixed point slows down as λ falls (docs/solver.md, Picard baseline)."),
    Claim("8", "two paths in λ: strong repulsion slips to a plateau, weak repulsion sticks",
          lambda s: {"strong": {k: s.sweep(k, 10.0, "default") for k in KAPPAS}, "stick": s.stick},
          lambda v: confirmed(all(x["status"] == "complete" for x in v["strong"].values()) and
                              all(v["stick"][k]["status"] in ("contact", "fold") for k in KAPPAS)),
          lambda v: "C_r = 10: " + ", ".join(f"κ̄={k:g} {x['status']}, H_r = "
                                             f"{(plateau_value(x) or (float('nan'),))[0]:.4f}"
                                             for k, x in v["strong"].items()) +
                    "; C_r = 0: every κ̄ reaches contact (claim 4a)"),
    Claim("9", "at the critical strength the repulsive deflection dominates at the lagging side, "
               "the hydrodynamic at the leading side", _split,
          lambda v: confirmed(all(v["ok"])) if None not in v["ok"] else "cannot tell",
          lambda v: "; ".join(v["evidence"]) + " (Y = 0, at the smallest gap on each side, default preset)"),
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quiet", action="store_true", help="no progress line on stderr (validation_runs/"
                    "progress.jsonl is still written)")
    ap.add_argument("--claims", metavar="ID,ID", help="compute and print only these claims (ids: "
                    f"{', '.join(c.id for c in CLAIMS)}); no output file is written")
    ap.add_argument("--jobs", type=int, default=None, metavar="N", help="tasks computed at once, each in its own "
                    "process (>= 1; default: the cores; under mpirun the ranks; 1: serially, in this process)")
    args = ap.parse_args(argv)
    only = None if args.claims is None else args.claims.split(",")
    if only and not set(only) <= {c.id for c in CLAIMS}:
        ap.error(f"--claims {args.claims}: unknown {', '.join(sorted(set(only) - {c.id for c in CLAIMS}))}; "
                 f"the ids are {', '.join(c.id for c in CLAIMS)}")
    try:
        jobs = farm.workers(args.jobs)
    except fem_slip.ParameterError as e:
        ap.error(f"--jobs: {e}")
    logging.getLogger().setLevel(logging.WARNING)
    t_start = time.perf_counter()
    RUNS.mkdir(parents=True, exist_ok=True)
    progress.activate(RUNS if farm.is_root() else None, quiet=args.quiet or not farm.is_root())
    study = Study()
    if jobs > 1:
        groups = set(TASK_GROUPS) | {"inflow"} if only is None else {g for c in only for g in CLAIM_GROUPS[c]}
        compute_tasks(study, groups, args.jobs)
        if not farm.is_root():          # an MPI rank other than 0: its tasks are stored, rank 0 writes
            return
    if only is None:              # every sweep first, in a fixed order (the from-scratch sum counts them all)
        for k, c in SWEEP_PAIRS:
            for p in PRESET_PAIR:
                study.sweep(k, c, p)
    claims = [d for d in (c.check(study) for c in CLAIMS if only is None or c.id in only) if d is not None]
    if only is not None:
        for c in claims:
            print(f"{c['claim']}\n  {c['verdict']}: {c['evidence']}")
        print(f"validate: {len(claims)} claims computed in {time.perf_counter() - t_start:.0f} s")
        return
    out = {name: getattr(study, name) for name in SECTIONS}
    out["claims"] = claims
    out["run_time_s"] = time.perf_counter() - t_start
    out["jobs"] = jobs
    # from scratch: every task's own compute time (the refined C_r* and sticking tasks resume
    # branch ends computed by the benchmarks: their stored level times are added)
    out["from_scratch_s"] = float(sum(TASK_TIMES.values()) + _stored_branch_times())
    out["fem_stick_s"] = _fem_stick_times()    # apart: hours, run by bench_pore_refined.py and shared
    out["stamp"] = stamp("validate.py")
    figures(study, out)
    out["wall_s"] = time.perf_counter() - t_start        # the whole run: tasks, claims, figures
    atomic_write(OUT_JSON, json_text(out))
    write_markdown(out)
    print(f"validate: {len(claims)} claims, {sum(c['verdict'] == 'confirmed' for c in claims)} confirmed; "
          f"{out['run_time_s']:.0f} s")


def figures(study, out):
    """The PNGs and CSVs of benchmarks/results/validation/ (FIGS)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    FIGS.mkdir(parents=True, exist_ok=True)
    if study.inflow is not None:
        QS = study.inflow["states"]
        write_csv("Q_of_Cr", ["Cr", "Q", "Q_error"], zip(CR_SET, study.inflow["Q"], study.inflow["Q_error"]))
        write_csv("V_Y0", ["X"] + [f"V_Cr{c:g}" for c in CR_SET],
                  zip(QS[0.0]["X"], *[np.interp(QS[0.0]["X"], QS[c]["X"], QS[c]["V_Y0"]) for c in CR_SET]))
    for k, d in study.splits.items():
        if d["converged"]:
            write_csv(f"deflection_split_k{k:g}", ["X", "U_hyd", "U_rep", "P", "H"],
                      zip(np.array(d["X"]), np.array(d["U_hyd"]), np.array(d["U_rep"]), d["P"], d["H"]))
    # κ̄ = 0: H_min and F_D
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    rows = []
    for c in CR_SET:
        s = study.sweep(0.0, c, "default")
        lam_s, h_s, f_s = s["lam"], s["H_min"], s["F_D"]
        if c == 0.0:
            # the neutral wall: the preset where it resolves the outlet (λ ≥ 0.01), refined states below
            keep = [i for i, l in enumerate(lam_s) if l >= 0.01]
            ref = [accurate_state(0.0, 0.0, 1e-3, 0.01), accurate_state(0.0, 0.0, 1e-4, 0.02)]
            lam_s = [lam_s[i] for i in keep] + [1e-3, 1e-4]
            h_s = [h_s[i] for i in keep] + [r["H_min"] for r in ref]
            f_s = [f_s[i] for i in keep] + [r["F_D"] for r in ref]
        ax[0].loglog(lam_s, h_s, ".-", label=f"C_r={c:g}" + (" (λ < 0.01 refined)" if c == 0.0 else ""))
        ax[1].loglog(lam_s, f_s, ".-", label=f"C_r={c:g}")
        rows += [(c, l, h, f) for l, h, f in zip(lam_s, h_s, f_s)]
    lam = np.geomspace(1e-3, 2, 20)
    s0 = study.sweep(0.0, 0.0, "default")
    ax[0].loglog(lam, s0["H_min"][0] * (lam / s0["lam"][0]) ** 0.5, "k:", label="∝ λ^0.5")
    for a_, t in zip(ax, ("H_min [h0]", "F_D")):
        a_.set_xlabel("λ"), a_.set_ylabel(t), a_.grid(alpha=0.3, which="both"), a_.legend(fontsize=8)
    fig.suptitle("impermeable particle (κ̄ = 0), default preset")
    fig.tight_layout(), fig.savefig(FIGS / "kappa0.png", dpi=110), plt.close(fig)
    write_csv("kappa0", ["Cr", "lam", "H_min", "F_D"], rows)
    # κ̄ = 2.07e-4
    fig, ax = plt.subplots(figsize=(6, 4.2))
    rows = []
    for c in CR_SET:
        s = study.sweep(2.07e-4, c, "default")
        ax.loglog(s["lam"], s["H_min"], ".-", label=f"C_r={c:g} ({s['status']})")
        rows += [(c, l, h) for l, h in zip(s["lam"], s["H_min"])]
    ax.set_xlabel("λ"), ax.set_ylabel("H_min [h0]"), ax.grid(alpha=0.3, which="both"), ax.legend(fontsize=8)
    ax.set_title("κ̄ = 2.07e-4, default preset (BEM)")
    fig.tight_layout(), fig.savefig(FIGS / "kappa2.07e-4.png", dpi=110), plt.close(fig)
    write_csv("kappa2.07e-4", ["Cr", "lam", "H_min"], rows)
    # one panel per κ̄: C_r = 0 (refined branch + fit), critical, strong
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    rows = []
    for a_, k in zip(ax, KAPPAS):
        b = study.stick[k]["branch"]
        a_.loglog([x["lam"] for x in b], np.maximum([x["H_min"] for x in b], 1e-5), ".-",
                  label=f"C_r=0 refined ({study.stick[k]['status']})")
        ls, be = study.stick[k]["lambda_s"], study.stick[k]["beta"]
        s0 = study.sweep(k, 0.0, "default")
        a_.loglog(s0["lam"], s0["H_min"], "-", lw=0.8, label="C_r=0 default preset")
        x = ls * (1 + np.geomspace(1e-3, 0.5, 30))
        hb = [q["H_min"] for q in b if q["lam"] > ls]
        lb = [q["lam"] for q in b if q["lam"] > ls]
        if hb:
            A = hb[0] / (lb[0] - ls) ** be
            a_.loglog(x, A * (x - ls) ** be, "k--", lw=0.8, label=f"(λ−λ_s)^{be:.2f}")
        for c in (PUBLISHED_CRITICAL[k][0], 10.0):
            s = study.sweep(k, c, "default")
            a_.loglog(s["lam"], s["H_min"], ".-", label=f"C_r={c:g}")
            rows += [(k, c, l, h) for l, h in zip(s["lam"], s["H_min"])]
        # the neutral wall: the preset where it resolves the outlet (λ ≥ 0.01), refined states below
        s_imp = study.sweep(0.0, 0.0, "default")
        keep = [i for i, l in enumerate(s_imp["lam"]) if l >= 0.01]
        ref = [accurate_state(0.0, 0.0, 1e-3, 0.01), accurate_state(0.0, 0.0, 1e-4, 0.02)]
        a_.loglog([s_imp["lam"][i] for i in keep] + [1e-3, 1e-4], [s_imp["H_min"][i] for i in keep] +
                  [r["H_min"] for r in ref], "k:", lw=0.8, label="κ̄=0, C_r=0 (λ < 0.01 refined)")
        a_.axvline(PUBLISHED_CRITICAL[k][1], color="grey", lw=0.6, ls="-.")
        a_.set_title(f"κ̄ = {k:g}"), a_.set_xlabel("λ"), a_.set_ylabel("H_min [h0]")
        a_.grid(alpha=0.3, which="both"), a_.legend(fontsize=7)
        rows += [(k, 0.0, q["lam"], q["H_min"]) for q in b]
    fig.tight_layout(), fig.savefig(FIGS / "per_kappa.png", dpi=110), plt.close(fig)
    write_csv("per_kappa", ["kappa", "Cr", "lam", "H_min"], rows)
    # Q(C_r), V along Y = 0, deflection split
    if (FIGS / "Q_of_Cr.csv").exists():
        q = np.genfromtxt(FIGS / "Q_of_Cr.csv", delimiter=",", names=True)
        v = np.genfromtxt(FIGS / "V_Y0.csv", delimiter=",", names=True)
        fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
        ax[0].errorbar(q["Cr"], q["Q"], yerr=q["Q_error"], fmt="o-")
        ax[0].set_xlabel("C_r"), ax[0].set_ylabel("Q"), ax[0].set_title("net pore inflow, κ̄ = 2.07e-4")
        for name in v.dtype.names[1:]:
            ax[1].plot(v["X"], v[name], label=name.replace("V_Cr", "C_r="))
        ax[1].set_xlabel("X"), ax[1].set_ylabel("V (Y = 0)"), ax[1].legend(fontsize=8)
        for a_ in ax:
            a_.grid(alpha=0.3)
        fig.tight_layout(), fig.savefig(FIGS / "pore_inflow.png", dpi=110), plt.close(fig)
    # phase boundary: the contact curves λ_s(C_r) of the refined branch ends
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    rows = []
    lam0 = {s_["kappa"]: s_["lambda_s"] for s_ in out["sticking"]}
    for c in out["critical"]:
        pts = sorted([(0.0, lam0[c["kappa"]], "contact")] +
                     [(x["Cr"], x["lambda_s"], x["status"]) for x in c["curve"]])
        st = [(a_, b) for a_, b, s_ in pts if b is not None]
        sl = [a_ for a_, b, s_ in pts if s_ == "slips"]
        line, = ax.semilogy([a_ for a_, _ in st], [b for _, b in st], "o-", label=f"κ̄ = {c['kappa']:g}: sticks")
        ax.semilogy(sl, [1e-3] * len(sl), "v", color=line.get_color(), mfc="none", label="slips to λ = 1e-3")
        ax.axvline(c["Cr_star"], color=line.get_color(), lw=0.6, ls=":")
        rows += [(c["kappa"], a_, "" if b is None else b, s_) for a_, b, s_ in pts]
    ax.set_xlabel("C_r"), ax.set_ylabel("λ_s (contact)"), ax.grid(alpha=0.3, which="both"), ax.legend(fontsize=7)
    ax.set_xlim(-0.01, 0.45)
    ax.set_title("slip/stick boundary: refined branch ends (stick below the curve)")
    fig.tight_layout(), fig.savefig(FIGS / "phase_boundary.png", dpi=110), plt.close(fig)
    write_csv("phase_boundary", ["kappa", "Cr", "lambda_s", "status"], rows)
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for a_, k in zip(ax, KAPPAS):
        f = FIGS / f"deflection_split_k{k:g}.csv"
        if not f.exists():
            continue
        d = np.genfromtxt(f, delimiter=",", names=True)
        a_.plot(d["X"], d["U_hyd"], label="K(λP) hydrodynamic")
        a_.plot(d["X"], d["U_rep"], label="K(P_r) repulsive")
        a_.set_title(f"κ̄ = {k:g}, C_r = {PUBLISHED_CRITICAL[k][0]:g}, λ = {PUBLISHED_CRITICAL[k][1]:g}")
        a_.set_xlabel("X (Y = 0)"), a_.set_ylabel("U_Z part"), a_.grid(alpha=0.3), a_.legend(fontsize=8)
    fig.tight_layout(), fig.savefig(FIGS / "deflection_split.png", dpi=110), plt.close(fig)


def users_section(out) -> list[str]:
    """The verdicts as advice, every number from `out`."""
    ok = [c for c in out["claims"] if c["verdict"] == "confirmed"]
    bad = [c for c in out["claims"] if c["verdict"] == "differs"]
    unk = [c for c in out["claims"] if c["verdict"] == "cannot tell"]
    L = [f"Of {len(out['claims'])} checked statements {len(ok)} are confirmed, {len(bad)} differ beyond the "
         f"discretisation error and {len(unk)} cannot be decided here.", "",
         "**Can be relied on:** " + "; ".join(c["claim"].split(": ", 1)[1] for c in ok) + ".", ""]
    if bad:
        L.append("**Differ — use these instead:**")
        L.append("")
        for c in bad:
            L.append(f"* {c['claim']} — {c.get('use', c['evidence'])}" +
                     (f" *Likely cause:* {c['cause']}" if c.get("cause") else ""))
        L.append("")
    if unk:
        L += ["**Cannot tell:** " + "; ".join(f"{c['claim']} ({c['evidence']})" for c in unk) + ".", ""]
    st = out["sticking"]
    L.append("Sticking points to use (C_r = 0, refined, half-space): " +
             ", ".join(f"κ̄ = {s['kappa']:g}: λ_s = {s['lambda_s']:.4g} ± {s['lambda_s_error']:.1g}" for s in st) +
             f"; λ_s ∝ κ̄^{out['sticking_exponent']['value']:.3f}. Critical repulsion: " +
             ", ".join(f"κ̄ = {c['kappa']:g}: C_r* = {c['Cr_star']:.3g} ± {c['Cr_star_error']:.2g}"
                       for c in out["critical"]) + ".")
    for sv in out["sensitivity"]:
        r = sv["rows"]
        ref = r["refined, half-space map (reference)"]
        dom = [v for k, v in r.items() if k.startswith("BEM, domain") and "Q" in v]
        sph = r.get("default FEM sphere", {})
        k, c, lam = sv["state"]
        if dom and "Q" in sph:
            L += ["", f"At κ̄ = {k:g}, C_r = {c:g}, λ = {lam:g} (sensitivity table): the BEM's Q moves by up to "
                  f"{max(abs(v['Q'] / ref['Q'] - 1) for v in dom):.0%} and F_D by up to "
                  f"{max(abs(v['F_D'] / ref['F_D'] - 1) for v in dom):.0%} when the film domain changes by 1.5–2× "
                  f"(H_min by {max(abs(v['H_min'] / r['default BEM']['H_min'] - 1) for v in dom):.1%}): compare Q and "
                  f"F_D only at the same domain; the sphere's Q is {sph['Q'] / ref['Q']:.2f} × the half-space's."]
    return L


def write_markdown(out):
    L = ["<!-- generated by: benchmarks/validate.py (make validate); do not edit by hand -->",
         "# Validation: what the finite-element check says about the published BEM study", "",
         out["stamp"].splitlines()[-1], "",
         f"*Run time: from scratch (the sum of every task's compute time) {out['from_scratch_s'] / 60:.0f} min on "
         f"this machine, and {out.get('fem_stick_s', 0.0) / 60:.0f} min for the FEM stick-points of claim 4d "
         f"(computed by bench_pore_refined.py, whose runs it reads); this run {out['wall_s']:.0f} s wall time, "
         f"{out['jobs']} task(s) at once (cached tasks reused from benchmarks/results/validation_runs/, "
         "results/critical_runs/ and results/pore_refined_runs/).*", "",
         "L_r = 0.1, R/h0 = 10 throughout. Errors: see the docstring of benchmarks/validate.py — "
         "a curve value's error is its change from `coarse` to `default` (BEM pore flow); sticking points "
         "come from `stick-point --accuracy 0.005` (refined films, half-space map) with their estimated error; "
         "single states from `solve(…, accuracy=0.01)` with theirs.", "",
         "## Verdicts", "", "| claim | verdict | evidence |", "|---|---|---|"]
    for c in out["claims"]:
        L.append(f"| {c['claim']} | **{c['verdict']}** | {c['evidence']} |")
    L += ["", "## What this means for users", ""] + users_section(out)
    L += ["", "## Sticking points (claim 4) and what the discretisation does to them", "",
          "| κ̄ | λ_s refined | ± | β | coarse FEM P1 | default FEM P1 | coarse BEM | default BEM | last-4 fit β (coarse BEM) |",
          "|---|---|---|---|---|---|---|---|---|"]
    for s in out["sticking"]:
        p = s["presets"]
        fmt = (lambda d: "–" if d.get("lambda_s") is None else f"{d['lambda_s']:.5g} ({d['status']})")
        lf = p["coarse BEM"].get("last4_fit")
        L.append(f"| {s['kappa']:g} | {s['lambda_s']:.6g} | {s['lambda_s_error']:.1g} | {s['beta']:.3f} ± "
                 f"{s['beta_error']:.3f} | {fmt(p['coarse FEM P1'])} | {fmt(p['default FEM P1'])} | "
                 f"{fmt(p['coarse BEM'])} | {fmt(p['default BEM'])} | "
                 f"{'–' if not lf else format(lf['beta'], '.2f')} |")
    e = out["sticking_exponent"]
    L += ["", f"λ_s ∝ κ̄^{e['value']:.3f} ± {e['error']:.3f}.", ""]
    if out.get("sticking_fem"):
        L += ["## The FEM pore flow on refined films (claim 4d)", "",
              f"`stick-point --darcy fem --degree 2 --accuracy {FEM_STICK_ACCURACY:g}`: the 3D Darcy problem by P2 "
              "finite elements on half-ball caps refined with each level's film, against the half-space map "
              f"(`stick-point --accuracy {STICK_ACCURACY:g}`); the finite sphere and the single states are in "
              "docs/pore-flow.md (benchmarks/results/pore_refined.md).", "",
              "| κ̄ | FEM P2 λ_s | ± | half-space λ_s | ± | apart | max(1 %, the two estimates) | FEM levels, "
              "accuracy reached |", "|---|---|---|---|---|---|---|---|"]
        for r in out["sticking_fem"]:
            f, h = r["fem"], r["halfspace"]
            L.append(f"| {r['kappa']:g} | {f['lambda_s']:.6f} | {f['lambda_s_error']:.1e} | {h['lambda_s']:.6f} | "
                     f"{h['lambda_s_error']:.1e} | {100 * _fem_apart(r):.2f} % | {100 * _fem_bound(r):.2f} % | "
                     f"{f['levels']}, {'yes' if f['accuracy_reached'] else 'NO'} |")
        L.append("")
    L += ["## Critical repulsion (claim 6)", "",
          "| κ̄ | C_r* (refined branch ends) | ± | bracket | coarse / default BEM branch ends | "
          "published route (coarse, default) | published |",
          "|---|---|---|---|---|---|---|"]
    for c in out["critical"]:
        L.append(f"| {c['kappa']:g} | {c['Cr_star']:.4g} | {c['Cr_star_error']:.2g} | {c['bracket'][0]:.4g}–"
                 f"{c['bracket'][1]:.4g} | {c['presets']['coarse BEM']:.3g} / {c['presets']['default BEM']:.3g} | "
                 f"{c['published_route_levels'][0]:.3g}, {c['published_route_levels'][1]:.3g} | "
                 f"{c['published_value']:g} |")
    L += ["", "## Sensitivity of single states to the model choices", "",
          "Relative to the converged reference (refined film, half-space map). The default preset's "
          "film grid (h = 0.094) under every pore-flow variant, and the film domain size at the same h.", ""]
    for sv in out["sensitivity"]:
        k, c, lam = sv["state"]
        ref = sv["rows"]["refined, half-space map (reference)"]
        L += [f"κ̄ = {k:g}, C_r = {c:g}, λ = {lam:g}:", "", "| variant | H_min | ΔH_min | Q | ΔQ | F_D | ΔF_D |",
              "|---|---|---|---|---|---|---|"]
        for name, r in sv["rows"].items():
            if "H_min" not in r:
                L.append(f"| {name} | {r.get('status')} | | | | | |")
                continue
            d = (lambda key: f"{(r[key] - ref[key]) / abs(ref[key]):+.2%}" if ref[key] else "–")
            L.append(f"| {name} | {r['H_min']:.5g} | {d('H_min')} | {r['Q']:.5g} | {d('Q')} | {r['F_D']:.5g} | "
                     f"{d('F_D')} |")
        L.append("")
    L += ["", "## Table 4 states (claim 7)", "", "| κ̄ | C_r | λ | H_min | ± | lowest λ reached (sweep) |",
          "|---|---|---|---|---|---|"]
    for r in out["table4"]:
        L.append(f"| {r['kappa']:g} | {r['Cr']:g} | {r['lam']:g} | {r['H_min']:.5g} | {r['H_min_error']:.1g} | "
                 f"{r['lam_min_reached']:.3g} ({r['sweep_status']}) |")
    p = out["plateau"]
    L += ["", "## Plateaus (claim 2)", "", "| C_r | H_r | ± |", "|---|---|---|"]
    L += [f"| {c:g} | {h:.5f} | {e:.1g} |" for c, h, e in zip(p["Cr"], p["H_r"], p["H_r_error"])]
    f = p["fit"]
    L += ["", f"C_r = a·exp(b·H_r) + c: a = {f['a']:.4g} ± {f['errors']['a']:.2g}, b = {f['b']:.4g} ± "
              f"{f['errors']['b']:.2g}, c = {f['c']:.4g} ± {f['errors']['c']:.2g}.", "",
          "## Figures", ""]
    for name, cap in (("kappa0", "H_min(λ) and F_D(λ), κ̄ = 0, C_r ∈ {0, 1, 2, 10}"),
                      ("kappa2.07e-4", "H_min(λ), κ̄ = 2.07e-4, C_r ∈ {0, 1, 2, 10}"),
                      ("per_kappa", "per κ̄: C_r = 0 (refined branch, (λ − λ_s)^β fit), the published critical "
                                    "C_r, C_r = 10, the λ^0.5 guide; dash-dot: the lowest published λ"),
                      ("pore_inflow", "Q(C_r) and V along Y = 0 at 1.05 λ_s, κ̄ = 2.07e-4"),
                      ("phase_boundary", "the contact curves λ_s(C_r) (refined branch ends) and C_r*"),
                      ("deflection_split", "hydrodynamic and repulsive deflection at the published critical states")):
        if (FIGS / f"{name}.png").exists():
            data = {"pore_inflow": "Q_of_Cr.csv, V_Y0.csv",
                    "deflection_split": "deflection_split_k*.csv"}.get(name, f"{name}.csv")
            L += [f"![{cap}](../benchmarks/results/validation/{name}.png)", "", f"*{cap}* (data: "
                  f"benchmarks/results/validation/{data})", ""]
    atomic_write(OUT_MD, "\n".join(L) + "\n")


if __name__ == "__main__":
    main()
