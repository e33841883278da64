"""The FEM pore flow on refined films against the half-space map, and the finite sphere
(docs/pore-flow.md, "Refined films"; the summary in docs/validation.md).

    .venv/bin/python benchmarks/bench_pore_refined.py [--parts a,b,c,d] [--jobs N]

Parts:
  a. single states (κ̄, C_r, λ) at accuracy 0.01: the FEM half ball (P1, P2) and the half-space
     map level by level: H_min, F_D, Q, max|ΔV|/max|V| (ΔV: the FEM level's V minus the
     half-space level's, interpolated exactly onto the FEM grid), run time and peak memory;
  b. λ_s (stick-point --accuracy 0.01) at C_r = 0 for the three κ̄ by the FEM half ball (P2)
     and by the half-space map, each with its estimate;
  c. the finite sphere (P2, accuracy 0.02): λ_s for the three κ̄ at R/h0 = 10, Q at 1.05 λ_s
     (sphere and half-space map), sphere → half space as R/h0 grows (10 … 10⁵) at κ̄ = 2.07e-3,
     the sphere's radius √(R/h0) r0, and C_r* at κ̄ = 2.07e-4 by branch ends;
  d. one table: what the half-space assumption changes at R/h0 = 10;
  t. (only when asked: --parts t) the run-time target of part b: `fem-slip stick-point --darcy fem
     --degree 2 --accuracy 0.01` for the slowest κ̄ as a user runs it: the command in a fresh
     process with the default threads, a cold cap-mesh cache (its own FEM_SLIP_CACHE), nothing else
     running (the load average before and after is recorded); wall time, CPU time, peak memory.

Every task runs in a fresh process (its time is what a user waits, cold; its peak memory its
own) and its result is an entry of a DiskStore in benchmarks/results/pore_refined_runs/
(gitignored): a rerun computes only what is missing, so the hours of runs can be spread over
several sessions and resume after an interruption; stick-points resume inside their own
directories there. Output: benchmarks/results/pore_refined.md (stamped) and .json.
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
RUNS = HERE / "results" / "pore_refined_runs"
OUT_MD = HERE / "results" / "pore_refined.md"
OUT_JSON = HERE / "results" / "pore_refined.json"

KAPPAS = (2.07e-4, 1.03e-3, 2.07e-3)
STATES = ((2.07e-4, 0.0, 0.06), (2.07e-4, 2.0, 0.06), (2.07e-3, 0.0, 0.2))
STATE_ACCURACY = 0.01
STICK_ACCURACY = 0.01
SPHERE_ACCURACY = 0.02
R_SERIES = (10.0, 100.0, 1000.0, 10000.0, 100000.0)
# the branch's start above λ_s (the half-space map's: 1.21 at 1e4, 2.31 at 1e5; a start at λ = 6
# does not converge on the root grid)
LAM_START = {10000.0: 3.0, 100000.0: 4.0}
CRITICAL_KAPPA = 2.07e-4
# C_r*'s branch ends (preset, accuracy, bisections): on the coarse and default presets (P2 sphere
# cap), 5 bisections (a bracket of ±1–3 %; critical's default 3: ±4–13 %), and refined to 0.02
# for both engines (the FEM sphere's 3-bisection ends took 469 s in all; the task resumes its
# branch ends, so more bisections add only theirs)
CRITICAL_LEVELS = (("coarse", None, 5), ("default", None, 5), ("coarse", SPHERE_ACCURACY, 5))
CRITICAL_REFINED = ("halfspace", "fem")
ENGINES = (("halfspace", None), ("fem", 1), ("fem", 2))


# -- tasks (run in a child process) -------------------------------------------------------
def task_state(kappa, Cr, lam, engine, degree, geometry="halfspace", R_over_h0=10.0, accuracy=STATE_ACCURACY):
    from fem_slip import PoreFlowOptions, State
    from fem_slip.model.grid import FilmGrid
    from fem_slip.solvers.adaptive import solve_adaptive
    pore = (PoreFlowOptions(engine="halfspace") if engine == "halfspace" else
            PoreFlowOptions(engine="fem", degree=degree, geometry=geometry))
    run = solve_adaptive(State(lam=lam, kappa=kappa, Cr=Cr, R_over_h0=R_over_h0), accuracy,
                         FilmGrid.preset("default"), pore=pore)
    g = run.problem.grid if run.problem is not None else None
    arrays = {}
    for k, L in enumerate(run.levels):
        arrays.update({f"V{k}": L.V, f"depths{k}": L.grid.depths, f"ii{k}": L.grid.ii, f"jj{k}": L.grid.jj})
    info = None if run.problem is None or run.problem.darcy is None else run.problem.darcy.info
    doc = {"converged": run.report.converged, "status": run.report.status, "reached": run.accuracy_reached,
           "levels": [{"nodes": L.nodes, **L.observables, "time_s": L.time_s} for L in run.levels],
           "error": {k: float(v) for k, v in run.error_estimate.items()},
           "newton": run.report.iterations, "gmres": run.report.linear_iterations,
           "darcy": None if info is None else {k: getattr(info, k) for k in ("engine", "degree", "base_dofs",
                                                                            "volume_dofs", "cap_h_min")},
           "L": None if g is None else g.L, "n0": None if g is None else g.n0}
    return doc, arrays


def task_stick(kappa, engine, degree, geometry="halfspace", R_over_h0=10.0, accuracy=STICK_ACCURACY, Cr=0.0,
               lam_start=1.0):
    from fem_slip.workflows.sticking import StickSpec, stick_point
    kw = {} if engine == "halfspace" else {"degree": degree, "geometry": geometry}
    spec = StickSpec(kappa=kappa, Cr=Cr, R_over_h0=R_over_h0, mesh="adaptive", accuracy=accuracy, darcy=engine,
                     lam_start=lam_start, **kw)
    d = stick_point(spec, RUNS / "stick" / _name("stick", kappa, engine, degree, geometry, R_over_h0, accuracy, Cr,
                                                 *(() if lam_start == 1.0 else (lam_start,))),
                    log=lambda *a: None, resume=True)
    keep = ("status", "lambda_s", "lambda_s_error", "beta", "beta_error", "accuracy_reached", "darcy")
    return {k: d.get(k) for k in keep} | {"levels": len(d["levels"])}, {}


def task_q(kappa, engine, degree, geometry, lam, R_over_h0=10.0, accuracy=SPHERE_ACCURACY):
    doc, _ = task_state(kappa, 0.0, lam, engine, degree, geometry, R_over_h0, accuracy)
    last = doc["levels"][-1] if doc["levels"] else {}
    return {k: doc[k] for k in ("converged", "status", "reached", "error")} | {
        k: last.get(k) for k in ("H_min", "F_D", "Q", "nodes")}, {}


def task_critical(kappa, engine, degree, geometry, preset, R_over_h0=10.0, accuracy=None, bisections=3):
    """C_r* by critical's branch ends on the film preset `preset` (its cap, P`degree`), or with
    `accuracy` on refined films; the sweeps on `preset`, no check sweeps. Resumable in its own
    directory (named without `bisections`: more bisections reuse the branch ends of fewer)."""
    from fem_slip.workflows.critical import CriticalSpec, critical_repulsion
    kw = {} if engine == "halfspace" else {"degree": degree, "geometry": geometry}
    spec = CriticalSpec.of(kappa, bisections=bisections, check_sweeps=False, preset=preset, darcy=engine,
                           R_over_h0=R_over_h0, accuracy=accuracy,
                           refined_darcy=engine if accuracy else "halfspace", **kw)
    d = critical_repulsion(spec, RUNS / "critical" / _name("critical", kappa, engine, degree, geometry, preset,
                                                           R_over_h0, accuracy), log=lambda *a: None, jobs=1)
    b = d["branches"]
    return {"Cr_star": b["Cr_star"], "Cr_star_error": b["Cr_star_error"], "Cr_stick": b["Cr_stick"],
            "Cr_slip": b["Cr_slip"], "curve": b["curve"], "estimate": d["estimate"]["Cr_star"],
            "branch_darcy": d["branch_darcy"]}, {}


TASKS = {"state": task_state, "stick": task_stick, "q": task_q, "critical": task_critical}


def _name(kind, *args) -> str:
    return kind + "_" + "_".join("-" if a is None else f"{a:g}" if isinstance(a, float) else str(a) for a in args)


TIMED_KAPPAS = (2.07e-4,)      # the slowest FEM stick-point of part b (the others took less under load)
TARGET_S, TARGET_GB = 45 * 60, 8.0


def time_stick(kappa):
    """Part t: the FEM stick-point of part b as a user runs it (module docstring), stored as a task."""
    import shutil
    import tempfile
    from fresh import cli_command, run_fresh
    cmd = cli_command("stick-point", "--kappa", f"{kappa:g}", "--darcy", "fem", "--degree", "2", "--accuracy",
                      f"{STICK_ACCURACY:g}", "--quiet")
    tmp = Path(tempfile.mkdtemp(prefix="timed_stick_"))
    try:
        run = run_fresh(cmd + ["--out", str(tmp / "out")], tmp / "log.txt", cache=tmp / "cache")
        # exit 3 (accuracy not reached, a failed level) still writes stick.json
        d = json.loads((tmp / "out" / "stick.json").read_text()) if (tmp / "out" / "stick.json").exists() else {}
        doc = {"command": " ".join(["fem-slip"] + cmd[-10:]), "exit": run.exit, "wall_s": run.wall_s,
               "cpu_s": run.cpu_s, "peak_gb": run.peak_gb, "load_before": run.load_before,
               "load_after": run.load_after, "cores": os.cpu_count(),
               **{k: d.get(k) for k in ("status", "lambda_s", "lambda_s_error", "accuracy_reached")},
               "level_s": [L["time_s"] for L in d.get("levels", [])],
               "log": "" if run.exit == 0 else (tmp / "log.txt").read_text()[-2000:]}
        _store(_name("timed_stick", kappa), doc)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def part_t(compute) -> list[str]:
    from fem_slip.storage import DiskStore
    store = DiskStore(RUNS, prefix="task")
    out = [f"T. the run-time target of B (≤ {TARGET_S / 60:.0f} min, ≤ {TARGET_GB:g} GB): `fem-slip stick-point --darcy "
           f"fem --degree 2 --accuracy {STICK_ACCURACY:g}` in a fresh process, default threads, cold cap-mesh cache, "
           "nothing else running (`--parts t`)", "",
           "| κ̄ | λ_s ± est | accuracy reached | wall [min] | CPU [min] | peak [GB] | level times [s] | "
           "load before / after | target met | commit |", "|---|---|---|---|---|---|---|---|---|---|"]
    for k in TIMED_KAPPAS:
        if compute:
            print(f"  timing stick-point at kappa = {k:g} (load average {os.getloadavg()[0]:.2f})", flush=True)
            time_stick(k)
        hit = store.get(_name("timed_stick", k))
        if hit is None:
            out.append(f"| {k:g} | not run | | | | | | | | |")
            continue
        d = json.loads(hit["json"].tobytes())
        met = d["exit"] == 0 and d["wall_s"] <= TARGET_S and d["peak_gb"] <= TARGET_GB
        answer = _pm(d) if d["exit"] == 0 else f"exit {d['exit']}: {_pm(d)}"
        out.append(f"| {k:g} | {answer} | {d['accuracy_reached']} | "
                   f"{d['wall_s'] / 60:.1f} | {d['cpu_s'] / 60:.1f} | {d['peak_gb']:.2f} | "
                   f"{' / '.join(f'{t:.0f}' for t in d['level_s'])} | {d['load_before']:.2f} / {d['load_after']:.2f} | "
                   f"{'yes' if met else 'NO'} | {d['_commit']} |")
    return out + [""]


def _child(spec_json):
    """Run one task (this process is fresh) and store its result with time and peak memory; the
    CLI's default memory limit applies (a level or cap projected over it is not built)."""
    from fem_slip import limits
    limits.configure(limits.default_limit_gb())
    spec = json.loads(spec_json)
    t0 = time.perf_counter()
    doc, arrays = TASKS[spec["kind"]](*spec["args"])
    doc["_time_s"] = time.perf_counter() - t0
    doc["_peak_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    _store(spec["name"], doc, **arrays)


def _store(name, doc, **arrays):
    """A task's document (with the commit that computed it) and arrays as an entry of the store."""
    from fem_slip.storage import DiskStore
    git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True, text=True)
    doc["_commit"] = git.stdout.strip() or None
    DiskStore(RUNS, prefix="task").put(name, json=np.frombuffer(json.dumps(doc, default=float).encode(),
                                                                dtype=np.uint8), **arrays)


COMPUTE = True          # --cached: tables from the stored tasks only ("not computed" for the rest)


def run_tasks(specs, jobs):
    """Each task not in the store computed in a fresh process (`jobs` at a time); their entries."""
    from fem_slip.farm import THREAD_VARS
    from fem_slip.storage import DiskStore
    store = DiskStore(RUNS, prefix="task")

    def one(spec):
        if COMPUTE and store.get(spec["name"]) is None:
            t0 = time.perf_counter()
            env = dict(os.environ, **({v: "1" for v in THREAD_VARS} if jobs > 1 else {}))   # no oversubscription
            p = subprocess.run([sys.executable, __file__, "--task", json.dumps(spec)], capture_output=True, text=True,
                               env=env)
            print(f"  task {spec['name']}: {time.perf_counter() - t0:.0f} s"
                  + ("" if p.returncode == 0 else f" FAILED ({p.stderr.strip().splitlines()[-1:]})"), flush=True)
        hit = store.get(spec["name"])
        if hit is None:
            return None
        doc = json.loads(hit.pop("json").tobytes())
        return doc, hit
    with ThreadPoolExecutor(jobs) as ex:
        return dict(zip([s["name"] for s in specs], ex.map(one, specs)))


def spec(kind, *args):
    return {"kind": kind, "args": list(args), "name": _name(kind, *args)}


# -- tables -----------------------------------------------------------------------------
def _rel(a, b):
    return abs(a / b - 1) if a is not None and b not in (None, 0) else None


def _f(v, fmt=".4g"):
    return "–" if v is None else format(v, fmt)


def part_a(jobs) -> list[str]:
    from fem_slip.model.quadtree import QuadGrid
    specs = [spec("state", k, c, lam, e, d) for (k, c, lam) in STATES for e, d in ENGINES]
    res = run_tasks(specs, jobs)
    out = [f"A. single states at accuracy {STATE_ACCURACY:g}: FEM half ball (P1, P2) and the half-space map, "
           "level by level", ""]
    for (k, c, lam) in STATES:
        runs = {(e, d): res[_name("state", k, c, lam, e, d)] for e, d in ENGINES}
        out += [f"(κ̄, C_r, λ) = ({k:g}, {c:g}, {lam:g})", "",
                "| level | engine | nodes | H_min | F_D | Q | max\\|ΔV\\|/max\\|V\\| vs half-space | level time [s] |",
                "|---|---|---|---|---|---|---|---|"]
        hs = runs[("halfspace", None)]
        for lev in range(max(len(r[0]["levels"]) for r in runs.values() if r)):
            for (e, d), r in runs.items():
                if r is None or lev >= len(r[0]["levels"]):
                    continue
                L = r[0]["levels"][lev]
                dv = None
                if e != "halfspace" and hs is not None and lev < len(hs[0]["levels"]):
                    gf = QuadGrid(r[0]["L"], r[0]["n0"], r[1][f"depths{lev}"], r[1][f"ii{lev}"], r[1][f"jj{lev}"])
                    gh = QuadGrid(hs[0]["L"], hs[0]["n0"], hs[1][f"depths{lev}"], hs[1][f"ii{lev}"], hs[1][f"jj{lev}"])
                    Vh = gf.transfer_from(gh) @ hs[1][f"V{lev}"]
                    dv = np.abs(r[1][f"V{lev}"] - Vh).max() / np.abs(Vh).max()
                label = "half-space" if e == "halfspace" else f"FEM P{d}"
                out.append(f"| {lev} | {label} | {L['nodes']} | {L['H_min']:.6g} | {L['F_D']:.6g} | {L['Q']:.6g} | "
                           f"{_f(dv, '.2e')} | {L['time_s']:.1f} |")
        out += ["", "| engine | status | reached | est. H_min / F_D / Q | ΔH_min / ΔF_D / ΔQ vs half-space | "
                "Newton / GMRES | cap volume dofs | run [s] | peak [GB] |", "|---|---|---|---|---|---|---|---|---|"]
        for (e, d), r in runs.items():
            if r is None:
                out.append(f"| {e} P{d} | not computed | | | | | | | |")
                continue
            doc = r[0]
            last, ref = doc["levels"][-1], hs[0]["levels"][-1] if hs else None
            est = " / ".join(f"{doc['error'][q]:.1e}" for q in ("H_min", "F_D", "Q"))
            dif = "–" if ref is None or e == "halfspace" else " / ".join(
                f"{_rel(last[q], ref[q]):.1e}" for q in ("H_min", "F_D", "Q"))
            vol = "–" if not doc["darcy"] or not doc["darcy"]["volume_dofs"] else doc["darcy"]["volume_dofs"]
            out.append(f"| {'half-space' if e == 'halfspace' else f'FEM P{d}'} | {doc['status']} | {doc['reached']} | "
                       f"{est} | {dif} | {doc['newton']} / {doc['gmres']} | {vol} | {doc['_time_s']:.0f} | "
                       f"{doc['_peak_gb']:.2f} |")
        out.append("")
    return out


def part_b(jobs) -> list[str]:
    specs = [spec("stick", k, e, d) for k in KAPPAS for e, d in (("halfspace", None), ("fem", 2))]
    res = run_tasks(specs, jobs)
    out = [f"B. λ_s at C_r = 0, stick-point --accuracy {STICK_ACCURACY:g}: FEM half ball P2 and the half-space map",
           "", "| κ̄ | half-space λ_s ± est | FEM P2 λ_s ± est | apart | max(1 %, estimates) | agree | "
           "FEM: accuracy reached, levels, run [s], peak [GB] |", "|---|---|---|---|---|---|---|"]
    for k in KAPPAS:
        h, f = (res[_name("stick", k, e, d)] for e, d in (("halfspace", None), ("fem", 2)))
        if h is None or f is None or h[0]["lambda_s"] is None or f[0]["lambda_s"] is None:
            out.append(f"| {k:g} | {_f(h and h[0]['lambda_s'])} | {_f(f and f[0]['lambda_s'])} | | | "
                       f"{'not computed' if h is None or f is None else 'no λ_s'} | |")
            continue
        h, f = h[0], f[0]
        apart = abs(f["lambda_s"] - h["lambda_s"]) / h["lambda_s"]
        bound = max(0.01, (f["lambda_s_error"] + h["lambda_s_error"]) / h["lambda_s"])
        out.append(f"| {k:g} | {h['lambda_s']:.6f} ± {h['lambda_s_error']:.1e} | {f['lambda_s']:.6f} ± "
                   f"{f['lambda_s_error']:.1e} | {100 * apart:.2f} % | {100 * bound:.2f} % | "
                   f"{'yes' if apart <= bound else 'NO'} | {f['accuracy_reached']}, {f['levels']}, "
                   f"{f['_time_s']:.0f}, {f['_peak_gb']:.2f} |")
    return out + [""]


def _series_tail(R):
    """The stick task's arguments after R/h0: the accuracy, and from R/h0 = 1e4 on (λ_s > 1) C_r = 0
    and the start λ."""
    return (SPHERE_ACCURACY,) + ((0.0, LAM_START[R]) if R in LAM_START else ())


def part_c(jobs) -> tuple[list[str], dict]:
    sticks = [spec("stick", k, "fem", 2, "sphere", 10.0, SPHERE_ACCURACY) for k in KAPPAS]
    sticks += [spec("stick", k, "halfspace", None) for k in KAPPAS]       # part B's (accuracy 0.01)
    sticks += [spec("stick", 2.07e-3, e, d, g, R, *_series_tail(R)) for R in R_SERIES[1:]
               for e, d, g in (("fem", 2, "sphere"), ("halfspace", None, "halfspace"))]
    res = run_tasks(sticks, jobs)
    lam_s = {}
    for s in sticks:
        r = res[s["name"]]
        lam_s[s["name"]] = None if r is None else r[0]
    rows = [(k, 10.0) for k in KAPPAS] + [(2.07e-3, R) for R in R_SERIES[1:]]
    qs = []            # (sphere, half-space map) pairs, each at 1.05 × its own λ_s (the map sticks above
    for k, R in rows:  # the sphere's λ_s: a common λ would find it stuck)
        s = lam_s[_name("stick", k, "fem", 2, "sphere", R, *_series_tail(R))]
        h = lam_s[_name("stick", k, "halfspace", None) if R == 10.0 else
                  _name("stick", k, "halfspace", None, "halfspace", R, *_series_tail(R))]
        if s and s["lambda_s"] and h and h["lambda_s"]:
            tail = () if R == 10.0 else (R,)
            qs += [spec("q", k, "fem", 2, "sphere", round(1.05 * s["lambda_s"], 6), *tail),
                   spec("q", k, "halfspace", None, "halfspace", round(1.05 * h["lambda_s"], 6), *tail)]
    qres = run_tasks(qs, jobs)
    out = [f"C. the finite sphere (P2, accuracy {SPHERE_ACCURACY:g}; the half-space map at R/h0 = 10: part B's, "
           f"accuracy {STICK_ACCURACY:g})", "",
           "| κ̄ | R/h0 | sphere λ_s ± est | half-space λ_s ± est | apart | the two estimates | "
           "sphere run [s], peak [GB] |", "|---|---|---|---|---|---|---|"]
    for k, R in rows:
        s = lam_s[_name("stick", k, "fem", 2, "sphere", R, *_series_tail(R))]
        h = lam_s[_name("stick", k, "halfspace", None) if R == 10.0 else
                  _name("stick", k, "halfspace", None, "halfspace", R, *_series_tail(R))]
        apart = est = "–"
        if s and h and s["lambda_s"] and h["lambda_s"]:
            apart = f"{100 * abs(s['lambda_s'] / h['lambda_s'] - 1):.2f} %"
            if s.get("lambda_s_error") is not None and h.get("lambda_s_error") is not None:
                est = f"{100 * (s['lambda_s_error'] + h['lambda_s_error']) / h['lambda_s']:.2f} %"
        cost = "–" if not s else f"{s['_time_s']:.0f}, {s['_peak_gb']:.2f}"
        out.append(f"| {k:g} | {R:g} | {_pm(s)} | {_pm(h)} | {apart} | {est} | {cost} |")
    out += ["", "Q at λ = 1.05 λ_s, each particle at its own λ_s (the half-space map sticks above the "
            f"sphere's), both at accuracy {SPHERE_ACCURACY:g}", "",
            "| κ̄ | R/h0 | λ sphere, half-space | sphere Q ± est | half-space Q ± est | sphere / half-space | "
            "sphere H_min | half-space H_min |", "|---|---|---|---|---|---|---|---|"]
    for i in range(0, len(qs), 2):
        s, h = qres[qs[i]["name"]], qres[qs[i + 1]["name"]]
        k, lams = qs[i]["args"][0], f"{qs[i]['args'][4]:g}, {qs[i + 1]['args'][4]:g}"
        R = qs[i]["args"][5] if len(qs[i]["args"]) > 5 else 10.0
        if s is None or h is None:
            out.append(f"| {k:g} | {R:g} | {lams} | {'not computed' if s is None else _q(s[0])} | "
                       f"{'not computed' if h is None else _q(h[0])} | | | |")
            continue
        s, h = s[0], h[0]
        if not _answered(s) or not _answered(h):
            out.append(f"| {k:g} | {R:g} | {lams} | {_q(s)} | {_q(h)} | | | |")
            continue
        out.append(f"| {k:g} | {R:g} | {lams} | {_q(s)} | {_q(h)} | {s['Q'] / h['Q']:.3f} | {s['H_min']:.5g} | "
                   f"{h['H_min']:.5g} |")
    q = {(s["args"][0], s["args"][1]): (None if qres[s["name"]] is None else qres[s["name"]][0]) for s in qs
         if len(s["args"]) == 5}          # R/h0 = 10 (part D)
    crit = [spec("critical", CRITICAL_KAPPA, e, d, g, pre, 10.0, acc, nb) for pre, acc, nb in CRITICAL_LEVELS
            for e, d, g in (("fem", 2, "sphere"), ("halfspace", None, "halfspace"))
            if acc is None or e in CRITICAL_REFINED]
    cres = {k: (None if v is None else v[0]) for k, v in run_tasks(crit, jobs).items()}
    out += ["", f"C_r* at κ̄ = {CRITICAL_KAPPA:g}, R/h0 = 10: critical's branch ends (no check "
            "sweeps) on each film preset with its cap (sphere: P2), or refined (stick-point --accuracy) "
            "ends; ± half the bracket", "",
            "| branch ends | sphere C_r* [C_stick, C_slip] | half-space map C_r* [C_stick, C_slip] | "
            "sphere run [s] |", "|---|---|---|---|"]
    for pre, acc, nb in CRITICAL_LEVELS:
        row = []
        for e, d, g in (("fem", 2, "sphere"), ("halfspace", None, "halfspace")):
            r = cres.get(_name("critical", CRITICAL_KAPPA, e, d, g, pre, 10.0, acc, nb))
            row.append(("not run" if acc is not None and e not in CRITICAL_REFINED else "not computed")
                       if r is None else
                       f"{r['Cr_star']:.4f} ± {r['Cr_star_error']:.4f} [{r['Cr_stick']:.4g}, {r['Cr_slip']:.4g}]")
        r = cres.get(_name("critical", CRITICAL_KAPPA, "fem", 2, "sphere", pre, 10.0, acc, nb))
        out.append(f"| {pre if acc is None else f'refined {acc:g} (sweeps {pre})'}, {nb} bisections | {row[0]} | "
                   f"{row[1]} | "
                   f"{'–' if r is None else format(r['_time_s'], '.0f')} |")
    return out + [""], {"lam_s": lam_s, "q": q, "critical": cres}


def _answered(d):
    """A state task with an answer: converged, or its last level converged before the memory limit."""
    return d["converged"] or d["status"] == "memory_limit"


def _q(d):
    """Q ± its estimate of a state task, or its status when it did not converge."""
    if not _answered(d):
        return f"not converged ({d['status']})"
    # memory_limit: the last level that fitted, converged, is the answer with its estimate
    return f"{d['Q']:.5g} ± {d['error']['Q'] * d['Q']:.1e}" + (
        "" if d["reached"] else " (memory limit: accuracy not reached)" if not d["converged"]
        else " (accuracy not reached)")


def _pm(d):
    if not d or d.get("lambda_s") is None:
        return "–" if not d else d.get("status", "–")
    err = d.get("lambda_s_error")
    return f"{d['lambda_s']:.5f} ± {err:.1e}" if err is not None else f"{d['lambda_s']:.5f}"


def part_d(c) -> list[str]:
    out = ["D. what the published half-space assumption changes at R/h0 = 10 (sphere P2 against the half-space "
           f"map; λ_s, Q, H_min at accuracy {SPHERE_ACCURACY:g}, C_r* by branch ends on "
           f"`{CRITICAL_LEVELS[1][0]}`)", "",
           "| κ̄ | Δλ_s / λ_s | Q sphere / half-space at 1.05 λ_s | H_min sphere / half-space there | "
           "C_r* sphere / half-space |", "|---|---|---|---|---|"]
    for k in KAPPAS:
        s = c["lam_s"].get(_name("stick", k, "fem", 2, "sphere", 10.0, SPHERE_ACCURACY))
        h = c["lam_s"].get(_name("stick", k, "halfspace", None))
        dl = "–" if not (s and h and s["lambda_s"] and h["lambda_s"]) else f"{s['lambda_s'] / h['lambda_s'] - 1:+.1%}"
        sph, hs = c["q"].get((k, "fem")), c["q"].get((k, "halfspace"))
        qr = hr = "–"
        if sph and hs and _answered(sph) and _answered(hs):
            mark = "" if sph["converged"] and hs["converged"] else " (memory limit)"
            qr, hr = f"{sph['Q'] / hs['Q']:.3f}{mark}", f"{sph['H_min'] / hs['H_min']:.3f}{mark}"
        cr = "–"
        pre, acc, nb = CRITICAL_LEVELS[1]          # the finer preset
        cs, ch = (c["critical"].get(_name("critical", k, e, d, g, pre, 10.0, acc, nb))
                  for e, d, g in (("fem", 2, "sphere"), ("halfspace", None, "halfspace")))
        if cs and ch:
            cr = f"{cs['Cr_star']:.4f} / {ch['Cr_star']:.4f} ({cs['Cr_star'] / ch['Cr_star'] - 1:+.1%})"
        out.append(f"| {k:g} | {dl} | {qr} | {hr} | {cr} |")
    return out + ["", f"(C_r* is computed at κ̄ = {CRITICAL_KAPPA:g} only.)", ""]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="a,b,c,d", help="the parts to compute (all are written, from the store; "
                    "t, the timed run, only when named)")
    ap.add_argument("--jobs", type=int, default=1, help="tasks at a time (each a fresh process)")
    ap.add_argument("--cached", action="store_true", help="tables from the stored tasks only, computing none")
    ap.add_argument("--task", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.task is not None:
        return _child(a.task)
    global COMPUTE
    from fem_slip.io.stamp import stamp
    from fem_slip.storage import atomic_write
    parts = set(a.parts.split(","))
    lines = [stamp("bench_pore_refined.py"), "",
             "Each task is computed once, in its own process, and stored; its commit is in its stored entry "
             "(tasks before that field: an earlier commit of the same code path). Times were taken while "
             "other jobs ran unless said otherwise.", ""]
    # every part is written (the file holds them all); only the parts asked for compute what is missing
    COMPUTE = "a" in parts and not a.cached
    lines += part_a(a.jobs)
    COMPUTE = "b" in parts and not a.cached
    lines += part_b(a.jobs)
    lines += part_t("t" in parts and not a.cached)
    COMPUTE = bool({"c", "d"} & parts) and not a.cached
    cl, c = part_c(a.jobs)
    lines += cl + part_d(c)
    RUNS.mkdir(parents=True, exist_ok=True)
    atomic_write(OUT_MD, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
