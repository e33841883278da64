"""Stability stress test (not a unit test): a grid of hard states, each solved
on its own from the automatic start (direct solve, else continuation).

λ from 2 down to 1e-4 (log scale) × κ̄ ∈ {0, 2.07e-4, 1.03e-3, 2.07e-3} ×
C_r ∈ {0, 0.5, 1, 2, 3, 10} × L_r ∈ {0.02, 0.1}. Per state it prints status,
iterations, residual, H_min and time, and at the end the counts per status.
It fails (exit 1) if any state crashes, produces a NaN, or claims convergence
with a residual above the tolerance.

    .venv/bin/python benchmarks/stress.py [--preset coarse] [--n-lam 7] [--out benchmarks/stress.csv]

The refined path (``--accuracy REL``, ``refined_grid``): λ ∈ {2, 0.5, 0.1,
0.03, 0.01, 1e-3, 1e-4} × κ̄ ∈ {0, 2.07e-4, 1.03e-3, 2.07e-3} × C_r ∈ {0,
0.2, 0.5, 2, 10} at L_r = 0.1, each state a ``fem-slip solve --accuracy REL``
of its own (a child process, so its peak memory is its own), bounded by
``--max-time`` and ``--max-memory``. It writes benchmarks/results/
stress_refined.csv (lam, kappa, Cr, status, H_min, error_estimate, lambda_s,
lambda_s_error, time_s, peak_memory_gb) and .md, and fails if a state ends in
a traceback or a signal, gives a NaN, is `converged` with an estimate above
the request, or `sticks` without a λ_s above its λ. The status is the one
result.json (or last_converged/) states: `converged` (to the request),
`sticks` (λ_s from the stick workflow), or why not. The states share one
empty cache of their own, so the first sticking state of a particle computes
its sticking point and the next ones read it from the stick store.

    .venv/bin/python benchmarks/stress.py --accuracy 0.02 [--max-time 900] [--max-memory 8] [--states 0:3]
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import argparse
import collections
import csv
import json
import logging
import math
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

import fem_slip
from fem_slip import PoreFlowOptions, SolverOptions, State

KAPPAS = (0.0, 2.07e-4, 1.03e-3, 2.07e-3)
CRS = (0.0, 0.5, 1.0, 2.0, 3.0, 10.0)
LRS = (0.02, 0.1)
TOL = 1e-8


REFINED_LAMS = (2.0, 0.5, 0.1, 0.03, 0.01, 1e-3, 1e-4)
REFINED_KAPPAS = (0.0, 2.07e-4, 1.03e-3, 2.07e-3)
REFINED_CRS = (0.0, 0.2, 0.5, 2.0, 10.0)
REFINED_LR = 0.1
RESULTS = Path(__file__).resolve().parent / "results"


def refined_state(lam, kappa, Cr, accuracy, max_time, max_memory, work):
    """One state by `fem-slip solve --accuracy` in a child process: (row, failure or None)."""
    out = work / f"lam={lam:g}_kappa={kappa:g}_Cr={Cr:g}"
    cmd = [sys.executable, "-m", "fem_slip", "solve", "--lam", repr(lam), "--accuracy", repr(accuracy),
           "--max-time", repr(max_time), "--quiet", "--out", str(out)]
    cmd += (["--kappa", repr(kappa)] if kappa else []) + (["--Cr", repr(Cr), "--Lr", repr(REFINED_LR)] if Cr else [])
    if max_memory is not None:
        cmd += ["--max-memory", repr(max_memory)]
    t0 = time.perf_counter()
    with open(work / "child.stderr", "w+") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        # the child's own limits end it; this is the backstop for one that ignores them
        deadline = time.monotonic() + 1.5 * max_time + 120
        while True:
            pid, code, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                proc.kill()
                pid, code, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.2)
        proc.returncode = os.waitstatus_to_exitcode(code)
        err.seek(0)
        stderr = err.read()
    dt = time.perf_counter() - t0
    row = dict(lam=lam, kappa=kappa, Cr=Cr, status="", H_min=math.nan, error_estimate=math.nan, lambda_s=math.nan,
               lambda_s_error=math.nan, time_s=dt, peak_memory_gb=usage.ru_maxrss * 1e3 / 1e9)
    fail = None
    doc = None
    for f in (out / "result.json", out / "last_converged" / "result.json"):
        if f.exists():
            doc = json.loads(f.read_text())
            break
    if doc is not None:
        row["H_min"] = doc["H_min"]
        est = doc.get("error_estimate") or {}
        # null (or, before result.json was standard JSON, Infinity): no estimate — one level only
        vals = [math.inf if v is None else v for v in est.values()]
        row["error_estimate"] = max(vals) if vals else math.nan
        st = doc.get("sticking") or {}
        for k in ("lambda_s", "lambda_s_error"):
            row[k] = math.nan if st.get(k) is None else st[k]
    rc = proc.returncode
    if rc == 0:
        # the answer's own status: converged to the request, or sticks with λ_s
        row["status"] = doc["status"] if doc is not None else "no result.json"
        if row["status"] == "converged":
            if not np.isfinite(row["H_min"]) or not np.isfinite(row["error_estimate"]):
                fail = "NaN in a converged result"
            elif row["error_estimate"] > accuracy:
                fail = f"converged with an estimate {row['error_estimate']:.3g} above the request"
        elif row["status"] == "sticks":
            if not (np.isfinite(row["lambda_s"]) and lam <= row["lambda_s"] + np.nan_to_num(row["lambda_s_error"])):
                fail = f"sticks without a lambda_s above lam ({row['lambda_s']})"
        else:
            fail = f"exit 0 with status {row['status']}"
    elif rc == 3:
        m = re.search(r"not (?:converged|answered) \((\w+)|memory_limit|time_limit", stderr)
        row["status"] = (m.group(1) or m.group(0)) if m else "not_converged"
    else:
        row["status"] = f"exit {rc}" if rc > 0 else f"killed by signal {-rc}"
        fail = row["status"] + (": " + stderr.strip().splitlines()[-1] if stderr.strip() else "")
    if "Traceback" in stderr:
        fail = "traceback: " + stderr.strip().splitlines()[-1]
    return row, fail


def refined_grid(args):
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    # an empty cache of its own: the first sticking state of each particle computes its sticking
    # point (the stick store), as a user's first state does
    cache = Path(tempfile.mkdtemp(prefix="cache-", dir=work))
    os.environ["FEM_SLIP_CACHE"] = str(cache)
    states = [(lam, k, c) for k in REFINED_KAPPAS for c in REFINED_CRS for lam in REFINED_LAMS]
    if args.states:
        a, b = (int(x) if x else None for x in args.states.split(":"))
        states = states[a:b]
    md = []

    def out(line=""):
        print(line, flush=True)
        md.append(line)
    out(stamp(__file__.split("/")[-1]))
    out(f"refined path: --accuracy {args.accuracy:g}, --max-time {args.max_time:g} s, --max-memory "
          f"{args.max_memory if args.max_memory is not None else 'default'} GB, L_r = {REFINED_LR:g}\n")
    out("| λ | κ̄ | C_r | status | H_min | error estimate | λ_s (sticks) | time [s] | peak memory [GB] |")
    out("|---|---|---|---|---|---|---|---|---|")
    rows, bad = [], []
    for lam, kappa, Cr in states:
        row, fail = refined_state(lam, kappa, Cr, args.accuracy, args.max_time, args.max_memory, work)
        rows.append(row)
        if fail:
            bad.append((lam, kappa, Cr, fail))
        h = f"{row['H_min']:.4g}" if np.isfinite(row["H_min"]) else "–"
        if np.isfinite(row["H_min"]) and row["status"] == "sticks":
            h += " (branch end)"
        elif np.isfinite(row["H_min"]) and row["status"] != "converged":
            h += " (last converged)"
        e = f"{row['error_estimate']:.2g}" if np.isfinite(row["error_estimate"]) else "–"
        ls = (f"{row['lambda_s']:.5g} ± {row['lambda_s_error']:.2g}" if np.isfinite(row["lambda_s"]) else "–")
        out(f"| {lam:g} | {kappa:g} | {Cr:g} | {row['status']} | {h} | {e} | {ls} | {row['time_s']:.1f} | "
            f"{row['peak_memory_gb']:.2f} |")
    counts = collections.Counter(r["status"] for r in rows)
    out("\nstatus counts: " + ", ".join(f"{k}: {v}" for k, v in counts.most_common()))
    out(f"total time {sum(r['time_s'] for r in rows):.0f} s for {len(rows)} states, peak memory "
          f"{max(r['peak_memory_gb'] for r in rows):.2f} GB")
    csv_path = Path(args.out) if args.out else RESULTS / "stress_refined.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    csv_path.with_suffix(".md").write_text("\n".join(md) + "\n")
    if bad:
        print("FAILURES:")
        for b in bad:
            print("  ", b)
        raise SystemExit(1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="coarse")
    ap.add_argument("--n-lam", type=int, default=7)
    ap.add_argument("--darcy", default="fem")
    ap.add_argument("--out", default=None, help="CSV (refined: default benchmarks/results/stress_refined.csv)")
    ap.add_argument("--accuracy", type=float, default=None,
                    help="0 < REL < 1: the refined-path grid (solve --accuracy REL per state) instead of --preset")
    ap.add_argument("--max-time", type=float, default=900.0, help="refined: --max-time of each state [s]")
    ap.add_argument("--max-memory", type=float, default=None,
                    help="refined: --max-memory of each state [GB] (default: solve's, the available memory)")
    ap.add_argument("--states", default=None, help="refined: a slice START:STOP of the grid (κ̄, C_r, λ order)")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "fem_slip_stress_refined"),
                    help="refined: the states' output folders")
    args = ap.parse_args()
    if args.accuracy is not None:
        return refined_grid(args)
    print(stamp(__file__.split("/")[-1]))
    logging.getLogger().setLevel(logging.WARNING)
    lams = np.geomspace(2.0, 1e-4, args.n_lam)
    rows, bad = [], []
    print("| λ | κ̄ | C_r | L_r | status | iterations | residual | H_min | time [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for Lr in LRS:
        for kappa in KAPPAS:
            for Cr in CRS:
                for lam in lams:
                    t0 = time.perf_counter()
                    try:
                        r = fem_slip.solve(State(lam=float(lam), kappa=kappa, Cr=Cr, Lr=Lr),
                                           args.preset, SolverOptions(tol=TOL),
                                           PoreFlowOptions(engine=args.darcy))
                        rep = r.report
                        status, it, res = rep.status, rep.iterations + rep.coarse_iterations, rep.residual
                        h = r.H_min if r.converged else (r.last_converged.H_min if r.last_converged else math.nan)
                        if r.converged and not (res <= TOL and np.isfinite(r.H_min) and r.H_min > 0
                                                and all(np.all(np.isfinite(getattr(r, f)))
                                                        for f in ("P", "H", "V"))):
                            bad.append((lam, kappa, Cr, Lr, "converged with bad residual/NaN"))
                    except Exception as e:            # a crash is a failure of this test
                        status, it, res, h = "crash", 0, math.nan, math.nan
                        bad.append((lam, kappa, Cr, Lr, repr(e)))
                        traceback.print_exc()
                    dt = time.perf_counter() - t0
                    rows.append(dict(lam=lam, kappa=kappa, Cr=Cr, Lr=Lr, status=status, iterations=it,
                                     residual=res, H_min=h, time_s=dt))
                    hs = f"{h:.4g}" + ("" if status == "converged" else " (last converged)") if np.isfinite(h) else "–"
                    print(f"| {lam:.2e} | {kappa:g} | {Cr:g} | {Lr:g} | {status} | {it} | {res:.1e} | {hs} | {dt:.2f} |",
                          flush=True)
    counts = collections.Counter(r["status"] for r in rows)
    print("\nstatus counts: " + ", ".join(f"{k}: {v}" for k, v in counts.most_common()))
    print(f"total time {sum(r['time_s'] for r in rows):.0f} s for {len(rows)} states")
    if args.out:
        with open(args.out, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    if bad:
        print("FAILURES:")
        for b in bad:
            print("  ", b)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
