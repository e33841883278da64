"""Critical repulsion C_r*(κ̄) from the ends of the solution branches (not a
test): for each (κ̄, film preset, pore-flow engine) the published route
(plateau fit at the closest gap before sticking) and the bracket of C_r*
between the last C_r whose branch ends in contact or a fold and the first
that slips, bisected in ln C_r (sweep check skipped: `fem-slip critical`
does it). Columns: both estimates, the bracket, the branch ends λ_s(C_r)
found on the way, time. The refined rows: branch ends by `stick-point
--accuracy` (refined films, half-space map; ``critical --accuracy``), kept in
results/critical_runs/ (gitignored; resumed when rerun).

    .venv/bin/python benchmarks/bench_critical_branches.py [--refined-only] [--kappas=K1,K2]
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

from fem_slip.workflows.critical import CriticalSpec, critical_repulsion

CASES = [(2.07e-4, "coarse", "bem"), (1.03e-3, "coarse", "bem"), (2.07e-3, "coarse", "bem"),
         (2.07e-3, "coarse", "fem"), (1.03e-3, "default", "fem")]
REFINED = [(2.07e-4, 0.02), (1.03e-3, 0.02), (2.07e-3, 0.02)]
RUNS = Path(__file__).parent / "results" / "critical_runs"


def refined_critical(kappa, accuracy, log=lambda *a: None):
    """critical_repulsion with refined branch ends (published route on `coarse`, BEM), resumable in RUNS."""
    spec = CriticalSpec.of(kappa, bisections=4, check_sweeps=False, preset="coarse", darcy="bem",
                           lam_min=1e-3, n=16, accuracy=accuracy)
    return critical_repulsion(spec, RUNS / f"k{kappa:g}_acc{accuracy:g}", log=log)


def _row(kappa, preset, engine, r, t):
    b = r["branches"]
    ends = "; ".join(f"{c['Cr']:.3g}: {c['status']}" + ("" if c["lambda_s"] is None else f" {c['lambda_s']:.4g}")
                     for c in b["curve"])
    return (f"| {kappa:g} | {preset} | {engine} | {r['estimate']['Cr_star']:.4g} | "
            f"{b['Cr_star']:.4g} ± {b['Cr_star_error']:.2g} | [{b['Cr_stick']:.4g}, {b['Cr_slip']:.4g}] | "
            f"{ends} | {t:.0f} |")


def main():
    print(stamp(__file__.split("/")[-1]))
    logging.getLogger().setLevel(logging.WARNING)
    print("| κ̄ | preset | engine | C_r* published route | C_r* branch ends | bracket | λ_s(C_r) on the way | time [s] |")
    print("|---|---|---|---|---|---|---|---|")
    for kappa, preset, engine in ([] if "--refined-only" in sys.argv else CASES):
        t0 = time.perf_counter()
        spec = CriticalSpec.of(kappa, bisections=4, check_sweeps=False, preset=preset, darcy=engine,
                               lam_min=1e-3, n=16)
        with tempfile.TemporaryDirectory() as d:
            r = critical_repulsion(spec, d, log=lambda *a: None)
        print(_row(kappa, preset, engine, r, time.perf_counter() - t0), flush=True)
    only = [float(k) for a in sys.argv if a.startswith("--kappas=") for k in a.split("=", 1)[1].split(",")]
    for kappa, acc in REFINED:
        if only and not any(abs(kappa - k) < 1e-12 for k in only):
            continue
        r = refined_critical(kappa, acc)
        # the branch ends' own level times (a resumed run computes only what is missing); the
        # published route's coarse sweeps take ~20 s more
        spent = sum(lev["time_s"] for f in (RUNS / f"k{kappa:g}_acc{acc:g}").glob("branch_Cr=*/stick.json")
                    for lev in json.loads(f.read_text())["levels"])
        print(_row(kappa, f"refined {acc:g}", "half-space", r, spent), flush=True)


if __name__ == "__main__":
    main()
