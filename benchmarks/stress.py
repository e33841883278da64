"""Stability stress test (not a unit test): a grid of hard states, each solved
on its own from the automatic start (direct solve, else continuation).

λ from 2 down to 1e-4 (log scale) × κ̄ ∈ {0, 2.07e-4, 1.03e-3, 2.07e-3} ×
C_r ∈ {0, 0.5, 1, 2, 3, 10} × L_r ∈ {0.02, 0.1}. Per state it prints status,
iterations, residual, H_min and time, and at the end the counts per status.
It fails (exit 1) if any state crashes, produces a NaN, or claims convergence
with a residual above the tolerance.

    .venv/bin/python benchmarks/stress.py [--preset coarse] [--n-lam 7] [--out benchmarks/stress.csv]
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import argparse
import collections
import csv
import logging
import math
import time
import traceback

import numpy as np

import fem_slip
from fem_slip import PoreFlowOptions, SolverOptions, State

KAPPAS = (0.0, 2.07e-4, 1.03e-3, 2.07e-3)
CRS = (0.0, 0.5, 1.0, 2.0, 3.0, 10.0)
LRS = (0.02, 0.1)
TOL = 1e-8


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="coarse")
    ap.add_argument("--n-lam", type=int, default=7)
    ap.add_argument("--darcy", default="fem")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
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
