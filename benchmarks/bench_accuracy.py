"""Accuracy against run time: `solve(state, accuracy=REL)` (adaptive quadtree
refinement) beside the uniform presets (not a test).

For every target state (κ̄ = 0, and the permeable state near sticking,
κ̄ = 2.07e-4, λ = 0.06) it runs the adaptive solve at an accuracy
and at 4× tighter, each in a fresh process (cold = first solve, with form
compilation; warm = the faster of two more solves in that process; peak = the
process's maximum resident memory; process = what a user waits for: a fresh
``python -m fem_slip solve …`` timed end to end, imports, compilation and
result files included), and checks that the tighter run lands
within the first run's error estimate (column "honest"; "4× tighter" than
the larger of the request and what the first run achieved, so it goes at
least one level deeper). The uniform presets
are timed on the same states and their errors measured against the tighter
adaptive run, which gives the error-versus-time picture (table and
benchmarks/results/accuracy_curve.{csv,png}).

    .venv/bin/python benchmarks/bench_accuracy.py [--quick | --state LAM,CR[,KAPPA]] [--fresh]

Every finished run is kept as JSON in benchmarks/results/accuracy_runs/
(keyed by its arguments), so an interrupted run resumes where it stopped;
--fresh recomputes everything (after a change to the solver).
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
OBS = ("H_min", "F_D", "F_L")

# (λ, C_r, κ̄, accuracy): the strong-flow states of the presets table, the
# neutral-wall weak flows, and the permeable state near sticking (pore flow by
# the half-space DtN map on the refined film)
TARGETS = [(0.1, 0.0, 0.0, 0.005), (0.1, 2.0, 0.0, 0.005), (0.01, 0.0, 0.0, 0.005), (0.01, 2.0, 0.0, 0.005),
           (1e-3, 0.0, 0.0, 0.01), (1e-4, 0.0, 0.0, 0.02), (0.06, 0.0, 2.07e-4, 0.01)]
MAX_TIME = 600          # per solve [s]: past it no further level is started (time_limit)
CHECK_TIME = 600        # the 4× tighter check run: one (cold) solve within this budget
NO_TIGHT: set = set()     # states whose 4× tighter check exceeds the budget (none since the nested boxes)
COLD_ONLY: set = set()    # states solved once (cold) only
PRESETS = ("coarse", "default", "fine", "xfine")
UNIFORM_STATES = [(1e-3, 0.0), (0.1, 0.0), (0.1, 2.0), (0.01, 0.0), (0.01, 2.0)]


def worker(lam, Cr, kappa, acc, preset, repeat=3, max_time=MAX_TIME):
    """One state in this process, `repeat` times (1: cold only; 3: cold, then
    warm = the faster of two warm solves — wall times on this VM vary by ±20 %
    from run to run): prints a JSON line."""
    import logging
    import resource
    import fem_slip
    from fem_slip import SolverOptions, State
    logging.getLogger().setLevel(logging.WARNING)
    out = {"warm": float("nan")}
    for run in ("cold", "warm", "warm2")[:repeat]:
        fem_slip.clear_cache()
        t = time.perf_counter()
        if preset:
            r = fem_slip.solve(State(lam=lam, Cr=Cr, kappa=kappa), preset, SolverOptions(max_time=max_time))
        else:
            r = fem_slip.solve(State(lam=lam, Cr=Cr, kappa=kappa), accuracy=acc,
                               solver=SolverOptions(max_time=max_time))
        out[run] = time.perf_counter() - t
    out["warm"] = min(out["warm"], out.get("warm2", float("inf")))
    out.update(status=r.report.status, converged=r.converged, mesh=r.mesh,
               obs={k: getattr(r, k) for k in OBS + ("Q",)} if r.converged else None,
               V_change=None if r.accuracy is None else r.accuracy["levels"][-1].get("V_change"),
               estimate=r.error_estimate, reached=None if r.accuracy is None else r.accuracy["reached"],
               levels=None if r.accuracy is None else len(r.accuracy["levels"]),
               peak_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)
    print("RESULT " + json.dumps(out))


RUNS = HERE / "results" / "accuracy_runs"    # one JSON per finished run: a rerun resumes
FRESH = False


def run(lam, Cr, acc=None, preset=None, repeat=3, max_time=MAX_TIME, kappa=0.0):
    args = [sys.executable, __file__, "--worker", str(lam), str(Cr), str(kappa), str(acc or 0), preset or "",
            str(repeat), str(max_time)]
    # the key of κ̄ = 0 runs is the one before κ̄ was an argument (stored runs stay valid)
    key = RUNS / ("_".join([args[3], args[4]] + args[6:]).replace("/", "") + (f"_k{kappa:g}" if kappa else "")
                  + ".json")
    if key.exists() and not FRESH:
        return json.loads(key.read_text())
    p = subprocess.run(args, capture_output=True, text=True)
    line = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
    if not line:
        return {"status": "crashed: " + (p.stderr.strip().splitlines() or ["?"])[-1], "converged": False}
    RUNS.mkdir(parents=True, exist_ok=True)
    key.write_text(line[-1][7:])
    return json.loads(line[-1][7:])


def process(lam, Cr, acc=None, preset=None, kappa=0.0, max_time=MAX_TIME):
    """The wall time [s] of a fresh ``python -m fem_slip solve`` of the state, end to end (the
    interpreter, imports, form compilation, the solve, result.json and fields.npz): a cold
    start as a user runs the command. Stored in RUNS like the runs (None: the command failed)."""
    grid = ["--accuracy", str(acc)] if acc else ["--preset", preset]
    key = RUNS / (f"process_{lam}_{Cr}_{kappa:g}_" + "_".join(grid).replace("-", "") + ".json")
    if key.exists() and not FRESH:
        return json.loads(key.read_text())["process_s"]
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "fem_slip", "solve", "--lam", str(lam), "--Cr", str(Cr),
                            "--kappa", str(kappa), *grid, "--max-time", str(max_time), "--quiet", "--out", out],
                           capture_output=True, text=True)
        t = time.perf_counter() - t
    if p.returncode != 0:
        return None
    RUNS.mkdir(parents=True, exist_ok=True)
    key.write_text(json.dumps({"process_s": t}))
    return t


def _p(x):
    return "–" if x is None else f"{x:.1f}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="the λ = 0.1 states only")
    ap.add_argument("--state", metavar="LAM,CR[,KAPPA]", help="this target state only (and its uniform presets)")
    ap.add_argument("--fresh", action="store_true", help="ignore the stored runs of results/accuracy_runs/")
    ap.add_argument("--worker", nargs=7, help=argparse.SUPPRESS)
    a = ap.parse_args()
    global FRESH
    FRESH = a.fresh
    if a.worker:
        lam, Cr, kappa, acc, preset, repeat, max_time = a.worker
        return worker(float(lam), float(Cr), float(kappa), float(acc), preset or None, int(repeat), float(max_time))
    print(stamp(__file__.split("/")[-1]))
    targets = [t for t in TARGETS if not a.quick or t[0] == 0.1]
    uniform = UNIFORM_STATES
    if a.state:
        want = tuple(float(x) for x in a.state.split(",")) + (0.0,) * (3 - len(a.state.split(",")))
        targets = [t for t in targets if t[:3] == want]
        uniform = [u for u in UNIFORM_STATES if u + (0.0,) == want]
        if not targets:
            ap.error(f"--state {a.state}: not a target; the targets (λ, C_r, κ̄) are "
                     + ", ".join(f"{t[0]:g},{t[1]:g},{t[2]:g}" for t in TARGETS))
    perm = [t for t in targets if t[2] > 0]
    targets = [t for t in targets if t[2] == 0]
    refs = {}
    print("Adaptive solves (κ̄ = 0). est: the run's estimated relative error; honest: the 4× tighter run "
          "lies within the estimate (|O_tight − O| ≤ est · |O| for H_min, F_D, F_L).\n")
    print("| λ | C_r | accuracy | status | reached | levels | nodes | h_min | H_min | est H_min | F_D | est F_D "
          "| F_L | est F_L | cold [s] | warm [s] | process [s] | peak [GB] | honest |")
    print("|" + "---|" * 19)
    rows = []
    for lam, Cr, _, acc in targets:
        pair = [run(lam, Cr, acc, repeat=1 if (lam, Cr) in COLD_ONLY else 3)]
        # "4× tighter" than what the first run achieved (it may overshoot its
        # request), so that the check run really goes deeper
        tight = min(acc, max(pair[0]["estimate"].values()) if pair[0]["converged"] else acc) / 4
        pair.append(run(lam, Cr, tight, repeat=1, max_time=CHECK_TIME) if (lam, Cr) not in NO_TIGHT else
                    {"status": f"not run (> {MAX_TIME} s)", "converged": False})
        refs[(lam, Cr)] = pair[1]
        for k, r in enumerate(pair):
            ok = ""
            if k == 0 and r["converged"] and pair[1]["converged"]:
                ratios = [abs(pair[1]["obs"][o] - r["obs"][o]) / (r["estimate"][o] * abs(r["obs"][o]))
                          for o in OBS]
                ok = ("yes" if max(ratios) <= 1 else "no") + f" ({max(ratios):.2f})"
                if pair[1]["mesh"]["nodes"] <= r["mesh"]["nodes"]:
                    ok = "n/a (the check run went no deeper)"
            acc_k = acc if k == 0 else tight
            if not r["converged"]:
                print(f"| {lam:g} | {Cr:g} | {acc_k:g} | {r['status']} |" + " |" * 15)
                continue
            o, e, m = r["obs"], r["estimate"], r["mesh"]
            proc = process(lam, Cr, acc) if k == 0 else None       # the check run: no whole-process time
            print(f"| {lam:g} | {Cr:g} | {acc_k:g} | {r['status']} | {r['reached']} | {r['levels']} | {m['nodes']} "
                  f"| {m['h_min']:.4g} | {o['H_min']:.6e} | {e['H_min']:.1e} | {o['F_D']:.6f} | {e['F_D']:.1e} "
                  f"| {o['F_L']:.5f} | {e['F_L']:.1e} | {r['cold']:.1f} | {_t(r['warm'])} | {_p(proc)} "
                  f"| {r['peak_gb']:.2f} | {ok} |", flush=True)
            rows.append(("adaptive", lam, Cr, acc_k, r))
    if perm:
        print("\nPermeable (pore flow by the half-space DtN map on the refined film). dV: relative L2 change "
              "of the pore inflow V between the last two levels; honest as above, for H_min, F_D, F_L and Q.\n")
        print("| λ | κ̄ | C_r | accuracy | status | reached | nodes | H_min | est H_min | Q | est Q | dV "
              "| cold [s] | warm [s] | process [s] | peak [GB] | honest |")
        print("|" + "---|" * 17)
    for lam, Cr, kappa, acc in perm:
        first = run(lam, Cr, acc, kappa=kappa)
        tight = min(acc, max(first["estimate"].values()) if first["converged"] else acc) / 4
        pair = [first, run(lam, Cr, tight, repeat=1, max_time=CHECK_TIME, kappa=kappa)]
        for k, r in enumerate(pair):
            ok = ""
            if k == 0 and r["converged"] and pair[1]["converged"]:
                ratios = [abs(pair[1]["obs"][o] - r["obs"][o]) / (r["estimate"][o] * abs(r["obs"][o]))
                          for o in OBS + ("Q",)]
                ok = ("yes" if max(ratios) <= 1 else "no") + f" ({max(ratios):.2f})"
            if not r["converged"]:
                print(f"| {lam:g} | {kappa:g} | {Cr:g} | {(acc, tight)[k]:g} | {r['status']} |" + " |" * 12)
                continue
            o, e = r["obs"], r["estimate"]
            dv = "–" if r.get("V_change") is None else f"{r['V_change']:.3f}"
            proc = process(lam, Cr, acc, kappa=kappa) if k == 0 else None
            print(f"| {lam:g} | {kappa:g} | {Cr:g} | {(acc, tight)[k]:g} | {r['status']} | {r['reached']} "
                  f"| {r['mesh']['nodes']} | {o['H_min']:.6e} | {e['H_min']:.1e} | {o['Q']:.6e} | {e['Q']:.1e} "
                  f"| {dv} | {r['cold']:.1f} | {_t(r['warm'])} | {_p(proc)} | {r['peak_gb']:.2f} | {ok} |", flush=True)
    print("\nUniform presets on the same states; error: relative to the 4× tighter adaptive run (the reference).\n")
    print("| λ | C_r | grid | nodes | status | H_min | error H_min | error F_D | error F_L | warm [s] | process [s] "
          "| peak [GB] |")
    print("|" + "---|" * 12)
    for lam, Cr in uniform:
        if (lam, Cr) not in refs or not refs[(lam, Cr)]["converged"]:
            continue
        ref = refs[(lam, Cr)]["obs"]
        for name in PRESETS:
            r = run(lam, Cr, preset=name)
            rows.append((name, lam, Cr, None, r))
            if not r["converged"]:
                print(f"| {lam:g} | {Cr:g} | {name} | {r.get('mesh', {}).get('nodes', '')} | {r['status']} |" + " |" * 7)
                continue
            err = {o: abs(r["obs"][o] - ref[o]) / abs(ref[o]) for o in OBS}
            print(f"| {lam:g} | {Cr:g} | {name} | {r['mesh']['nodes']} | {r['status']} | {r['obs']['H_min']:.6e} "
                  f"| {err['H_min']:.2e} | {err['F_D']:.2e} | {err['F_L']:.2e} | {r['warm']:.2f} "
                  f"| {_p(process(lam, Cr, preset=name))} | {r['peak_gb']:.2f} |", flush=True)
    if not a.state:                  # one state does not replace the whole curve
        _curve(rows, refs)


def _t(x):
    return "–" if x != x else f"{x:.1f}"


def _curve(rows, refs):
    """Error of H_min against warm time, per state: CSV and PNG."""
    import csv
    res = HERE / "results"
    lines = []
    for kind, lam, Cr, acc, r in rows:
        if not r["converged"] or (lam, Cr) not in refs or not refs[(lam, Cr)]["converged"]:
            continue
        ref = refs[(lam, Cr)]["obs"]["H_min"]
        if kind == "adaptive" and acc is not None and refs[(lam, Cr)] is r:
            continue                                  # the reference itself
        lines.append({"kind": kind, "lam": lam, "Cr": Cr, "accuracy": acc or "", "nodes": r["mesh"]["nodes"],
                      "warm_s": r["warm"] if r["warm"] == r["warm"] else r["cold"], "error_H_min": abs(r["obs"]["H_min"] - ref) / abs(ref)})
    with open(res / "accuracy_curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(lines[0]) if lines else ["kind"])
        w.writeheader()
        w.writerows(lines)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for (lam, Cr) in sorted({(x["lam"], x["Cr"]) for x in lines}):
        for kind, mk in (("uniform", "o-"), ("adaptive", "s--")):
            pts = sorted((x["warm_s"], x["error_H_min"]) for x in lines if x["lam"] == lam and x["Cr"] == Cr
                         and (x["kind"] == "adaptive") == (kind == "adaptive"))
            if pts:
                ax.loglog(*zip(*pts), mk, label=f"{kind} λ={lam:g} C_r={Cr:g}")
    ax.set_xlabel("warm run time [s]")
    ax.set_ylabel("relative error of H_min (vs 4× tighter adaptive)")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(res / "accuracy_curve.png", dpi=120)


if __name__ == "__main__":
    main()
