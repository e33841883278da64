"""Critical-range repulsion (not a test): the states the published fixed-point
method could not reach, on every preset — grid convergence of H_min there.

For (κ̄, C_r, λ*) = (2.07e-4, 0.5, 0.02), (1.03e-3, 2, 0.08), (2.07e-3, 3, 0.1):
a sweep from λ = 2 to λ* (continuation, so the branch is the physical one
reached from strong flow), then H_min at λ* per preset, its change between
presets, and the observed order from the three presets (h = 0.15, 0.094, 0.0625).

    .venv/bin/python benchmarks/bench_critical.py [--presets coarse,default,fine]
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import argparse
import logging
import tempfile
import time

import numpy as np

from fem_slip.model.grid import FilmGrid
from fem_slip.workflows.sweep import SweepSpec, run_sweep

TARGETS = [(2.07e-4, 0.5, 0.02), (1.03e-3, 2.0, 0.08), (2.07e-3, 3.0, 0.1)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="coarse,default,fine")
    ap.add_argument("--n", type=int, default=10)
    args = ap.parse_args()
    print(stamp(__file__.split("/")[-1]))
    logging.getLogger().setLevel(logging.WARNING)
    presets = args.presets.split(",")
    print("| κ̄ | C_r | λ* | preset | h | status | states | max residual | H_min(λ*) | F_D(λ*) | sweep time [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for kappa, Cr, lam in TARGETS:
        hs, H = [], []
        for preset in presets:
            spec = SweepSpec(kappa=kappa, Cr=Cr, lam_max=2.0, lam_min=lam, n=args.n, preset=preset)
            t0 = time.perf_counter()
            with tempfile.TemporaryDirectory() as d:
                doc = run_sweep(spec, d, progress=False)
            dt = time.perf_counter() - t0
            conv = [r for r in doc["rows"] if r["status"] == "converged"]
            end = conv[-1] if conv and conv[-1]["lam"] == lam else None
            h = FilmGrid.preset(preset).h
            print(f"| {kappa:g} | {Cr:g} | {lam:g} | {preset} | {h:.4f} | {doc['status']} | {len(conv)} | "
                  f"{max(r['residual'] for r in conv):.1e} | "
                  f"{end['H_min'] if end else float('nan'):.6f} | {end['F_D'] if end else float('nan'):.5f} | {dt:.1f} |",
                  flush=True)
            if end:
                hs.append(h)
                H.append(end["H_min"])
        if len(H) == 3:
            d1, d2 = abs(H[1] - H[0]), abs(H[2] - H[1])
            # observed order p from three grids with ratios r1 = h0/h1, r2 = h1/h2 (solve d1/d2 = (h0^p - h1^p)/(h1^p - h2^p))
            ps = np.linspace(0.2, 4, 3801)
            f = lambda p: (hs[0] ** p - hs[1] ** p) / (hs[1] ** p - hs[2] ** p) - d1 / d2
            p = ps[np.argmin(np.abs([f(x) for x in ps]))]
            print(f"|  |  |  | change coarse→default {d1:.2e}, default→fine {d2:.2e}; observed order ≈ {p:.2f} |"
                  "  |  |  |  |  |  |  |", flush=True)


if __name__ == "__main__":
    main()
