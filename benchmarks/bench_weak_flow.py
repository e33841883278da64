"""Weak flow at a neutral wall (κ̄ = 0, C_r = 0) — resolution study (not a test).

The impermeable particle always slips, but its film develops an outlet
constriction (side lobes of the horseshoe, behind the contact) much narrower
than the contact. On a uniform grid of spacing h the discrete gap closes at a
node below λ_res(h); above it the state converges but H_min — a nodal minimum
in the constriction — converges slowly, while the central film H(0, 0) and the
forces converge fast. This script prints, per λ and grid, convergence status,
Newton iterations, warm time, H_min, H(0, 0), F_D, F_L, and the smallest λ a
grid reaches (bisection between a converged and a failed direct solve).

Each state is solved directly (grid sequencing, no continuation): that is how
the CLI solves it too; continuation is only its fallback.

    .venv/bin/python benchmarks/bench_weak_flow.py [--quick]
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import argparse
import logging
import time

import numpy as np

import fem_slip
from fem_slip import FilmGrid, SolverOptions, State
from fem_slip.analytic import SOFT_EHL_FILM_EXPONENT
from fem_slip.model.grid import lam_res

# (L, n): the default domain L = 3 and the weak-flow domain L = 2
GRIDS = [(3.0, 32), (3.0, 48), (2.0, 48), (3.0, 96), (2.0, 80), (2.0, 96), (2.0, 128)]
LAMS = [1e-3, 3e-4, 1e-4]


def _solve(lam, grid):
    t = time.perf_counter()
    r = fem_slip.solve(State(lam=lam), grid, SolverOptions(continuation=False))
    return r, time.perf_counter() - t


def _reach(grid, lo_fail, hi_ok, steps=5):
    """Bisection in log λ for the smallest λ with a converged direct solve."""
    for _ in range(steps):
        mid = np.sqrt(lo_fail * hi_ok)
        if _solve(mid, grid)[0].converged:
            hi_ok = mid
        else:
            lo_fail = mid
    return hi_ok


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="grids up to 9000 nodes only")
    args = ap.parse_args()
    print(stamp(__file__.split("/")[-1]))
    logging.getLogger().setLevel(logging.WARNING)
    grids = [FilmGrid(L, n, name=f"L{L:g}n{n}") for L, n in GRIDS]
    if args.quick:
        grids = [g for g in grids if g.size <= 9000]
    print("| λ | L | n | h | nodes | status | Newton it. | time [s] | H_min | H(0,0) | F_D | F_L |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    central = {}
    for lam in LAMS:
        for g in grids:
            r, t = _solve(lam, g)
            if r.converged:
                H0 = r.H[g.n, 0]
                central.setdefault(g.name, []).append((lam, H0))
                print(f"| {lam:g} | {g.L:g} | {g.n} | {g.h:.4f} | {g.size} | converged | {r.report.iterations} "
                      f"| {t:.1f} | {r.H_min:.4e} | {H0:.4e} | {r.F_D:.4f} | {r.F_L:.2f} |", flush=True)
            else:
                print(f"| {lam:g} | {g.L:g} | {g.n} | {g.h:.4f} | {g.size} | {r.report.status} | "
                      f"{r.report.iterations} | {t:.1f} | | | | |", flush=True)
    print()
    print(f"Central film exponent (log-log slope of H(0,0) in λ; soft-EHL theory {SOFT_EHL_FILM_EXPONENT:g}):")
    for name, pts in central.items():
        if len(pts) >= 2:
            lam, H0 = np.array(pts).T
            print(f"  {name}: {np.polyfit(np.log(lam), np.log(H0), 1)[0]:.3f} over λ = {lam.min():g} … {lam.max():g}")
    print()
    print("Smallest λ with a converged direct solve (bisection, 5 steps in log λ):")
    for g in grids:
        if g.size > 9000:
            continue
        ok = [lam for lam in LAMS if _solve(lam, g)[0].converged]
        if not ok:
            continue
        lo = min(ok)
        if lo == min(LAMS):
            print(f"  h = {g.h:.4f} (L = {g.L:g}): ≤ {lo:g}")
            continue
        reach = _reach(g, lo / 10 if lo / 10 < min(LAMS) else max(l for l in LAMS if l < lo), lo)
        print(f"  h = {g.h:.4f} (L = {g.L:g}): {reach:.2e}   (0.6 h^2.57 = {lam_res(g.h):.2e})")


if __name__ == "__main__":
    main()
