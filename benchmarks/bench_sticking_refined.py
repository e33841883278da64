"""The approach to sticking on refined films (not a test): a permeable particle
(κ̄ = 2.07e-4, C_r = 0, L_r = 0.1, R/h0 = 10) solved with `accuracy=` — the
quadtree refinement and the half-space DtN pore-flow map — on λ values
falling towards its sticking point, each solve in a fresh process (cached as
JSON in results/sticking_refined_runs/, so a rerun resumes; --fresh
recomputes). The square-root law H_min² = A² (λ − λ_s) and the free exponent
H_min = A (λ − λ_s)^β are fitted through the states that reached the
request (``workflows.fits``); natural continuation in λ with refinement (the
fold location is `stick-point --accuracy`'s).

    .venv/bin/python benchmarks/bench_sticking_refined.py [--fresh]
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUNS = HERE / "results" / "sticking_refined_runs"
KAPPA, ACCURACY, MAX_TIME = 2.07e-4, 0.01, 300.0
LAMS = (0.06, 0.05, 0.045, 0.042, 0.04, 0.039, 0.038, 0.037)


def worker(lam):
    import time
    import fem_slip
    from fem_slip import SolverOptions, State
    t = time.perf_counter()
    r = fem_slip.solve(State(lam=lam, kappa=KAPPA), accuracy=ACCURACY, solver=SolverOptions(max_time=MAX_TIME))
    out = {"lam": lam, "status": r.report.status, "converged": r.converged, "time_s": time.perf_counter() - t,
           "message": r.report.message}
    if r.converged:
        out.update(H_min=r.H_min, Q=r.Q, F_D=r.F_D, estimate=r.error_estimate, mesh=r.mesh,
                   reached=r.accuracy["reached"])
    print("RESULT " + json.dumps(out))


def run(lam, fresh):
    key = RUNS / f"{lam:g}.json"
    if key.exists() and not fresh:
        return json.loads(key.read_text())
    p = subprocess.run([sys.executable, __file__, "--worker", str(lam)], capture_output=True, text=True)
    line = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
    if not line:
        return {"lam": lam, "status": "crashed: " + (p.stderr.strip().splitlines() or ["?"])[-1], "converged": False}
    RUNS.mkdir(parents=True, exist_ok=True)
    key.write_text(line[-1][7:])
    return json.loads(line[-1][7:])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fresh", action="store_true")
    ap.add_argument("--worker", type=float, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker is not None:
        return worker(a.worker)
    from fem_slip.workflows.fits import sticking_point, sticking_power
    print(stamp(__file__.split("/")[-1]))
    print(f"κ̄ = {KAPPA:g}, C_r = 0, accuracy {ACCURACY:g} (half-space DtN map), {MAX_TIME:g} s per solve. "
          "est: the run's estimated relative error.\n")
    print("| λ | status | reached | nodes | h_min | H_min | est H_min | Q | est Q | time [s] |")
    print("|" + "---|" * 10)
    ok = []
    for lam in LAMS:
        r = run(lam, a.fresh)
        if not r["converged"]:
            print(f"| {lam:g} | {r['status']} | – | | | | | | | {r.get('time_s', float('nan')):.0f} |", flush=True)
            continue
        e = r["estimate"]
        print(f"| {lam:g} | {r['status']} | {r['reached']} | {r['mesh']['nodes']} | {r['mesh']['h_min']:.3g} "
              f"| {r['H_min']:.5e} | {e['H_min']:.1e} | {r['Q']:.5e} | {e['Q']:.1e} | {r['time_s']:.0f} |", flush=True)
        if r["reached"]:
            ok.append((lam, r["H_min"]))
    if len(ok) >= 3:
        lam, h = zip(*ok)
        sq = sticking_point(lam, h, n_last=4)
        pw = sticking_power(lam, h, n_last=min(6, len(lam)))
        print(f"\nSquare-root law through the 4 lowest λ that reached the request: λ_s = "
              f"{sq.params['lambda_s']:.5g} ± {sq.errors['lambda_s']:.2g}; free exponent through "
              f"{pw.n_points}: λ_s = {pw.params['lambda_s']:.5g} ± {pw.errors['lambda_s']:.2g}, "
              f"β = {pw.params['beta']:.3f} ± {pw.errors['beta']:.3f}.")


if __name__ == "__main__":
    main()
