"""The sticking point as the end of the solution branch, per resolution level
(not a test): for each κ̄ at C_r = 0 (L_r = 0.1, R/h0 = 10) the branch from
λ = 1 traced by pseudo-arclength on the film presets coarse → default → fine
(each with its cap preset, FEM P1), and beside them the BEM map and a P2 cap
on the coarse level (P2 also on the sphere: halfspace vs sphere). Columns: status (fold | contact | slips |
solver_failed), λ_s (the fold λ, or the contact λ), H_min at λ_s, the
approach exponent β ± its standard error (fit within 10 % of λ_s), how the
fold was located, nodes, cap dofs, time. Then the refined levels of
``stick-point --accuracy`` (quadtrees refined on the approach, the half-space
map; ``workflows.sticking_adaptive``) and their λ_s with its error estimate;
their stick.json files are kept in results/sticking_runs/ (gitignored) and
reused when the spec is unchanged.

    .venv/bin/python benchmarks/bench_sticking.py [--kappas 2.07e-4,1.03e-3,2.07e-3] [--levels coarse,default,fine]
        [--accuracy 0.005]
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import argparse
import logging
from pathlib import Path

from fem_slip.workflows.sticking import StickSpec, stick_point, trace_level

RUNS = Path(__file__).parent / "results" / "sticking_runs"


def adaptive_stick(kappa, accuracy, Cr=0.0):
    """stick_point on refined levels, cached in RUNS by its spec."""
    spec = StickSpec(kappa=kappa, Cr=Cr, mesh="adaptive", accuracy=accuracy)
    return stick_point(spec, RUNS / f"k{kappa:g}_Cr{Cr:g}_acc{accuracy:g}", log=lambda *a: None, resume=True)


def _row(kappa, label, lev):
    beta = "–" if lev.get("beta") is None else f"{lev['beta']:.3f} ± {lev['beta_error']:.3f} ({lev['beta_points']})"
    fold = ", ".join(f"{f['method']} ({f['iterations']} it.)" for f in lev.get("folds", [])) or "–"
    beyond = f"contact beyond at {lev['contact_beyond']:.6g}" if lev.get("contact_beyond") else ""
    lam_s = "–" if lev["lambda_s"] is None else f"{lev['lambda_s']:.6g}"
    h = "–" if lev["H_at_lambda_s"] is None else f"{lev['H_at_lambda_s']:.4g}"
    return (f"| {kappa:g} | {label} | {lev['nodes']} | {lev['cap_dofs'] or '–'} | {lev['status']} | {lam_s} | {h} | "
            f"{beta} | {fold} {beyond} | {lev['time_s']:.1f} |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--kappas", default="2.07e-4,1.03e-3,2.07e-3")
    ap.add_argument("--levels", default="coarse,default,fine")
    ap.add_argument("--accuracy", type=float, default=0.005)
    ap.add_argument("--check-kappas", default="2.07e-3",
                    help="κ̄ whose refined λ_s is checked by a run at 4× tighter accuracy (honesty of the estimate)")
    args = ap.parse_args()
    print(stamp(__file__.split("/")[-1]))
    logging.getLogger().setLevel(logging.WARNING)
    print("| κ̄ | level | nodes | cap dofs | status | λ_s | H_min(λ_s) | β ± err (points) | fold located by | time [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    levels = args.levels.split(",")
    for kappa in map(float, args.kappas.split(",")):
        lam_s = []
        for preset in levels:
            lev = trace_level(StickSpec(kappa=kappa, levels=(preset,)), preset)
            lam_s.append(lev["lambda_s"])
            print(_row(kappa, f"{preset} (FEM P1)", lev), flush=True)
        for label, spec in (("coarse (BEM)", StickSpec(kappa=kappa, darcy="bem", levels=("coarse",))),
                            ("coarse (FEM P2)", StickSpec(kappa=kappa, degree=2, levels=("coarse",))),
                            ("coarse (FEM P2 sphere)", StickSpec(kappa=kappa, degree=2, geometry="sphere",
                                                                 levels=("coarse",)))):
            print(_row(kappa, label, trace_level(spec, "coarse")), flush=True)
        if len(lam_s) >= 2 and None not in lam_s[-2:]:
            d = abs(lam_s[-1] - lam_s[-2])
            print(f"|  | λ_s change {levels[-2]}→{levels[-1]} | | | | {d:.2g} ({d / lam_s[-1]:.1%}) | | | | |",
                  flush=True)
        doc = adaptive_stick(kappa, args.accuracy)
        for lev in doc["levels"]:
            print(_row(kappa, f"{lev['preset']} (half-space; h_min {lev['h']:.3g})", lev), flush=True)
        err = doc["lambda_s_error"]
        est = "–" if err is None or doc["lambda_s"] is None else f"{err:.2g} ({err / doc['lambda_s']:.2%})"
        total = sum(lev["time_s"] for lev in doc["levels"])
        beta = "–" if doc["beta"] is None else f"{doc['beta']:.3f} ± {doc['beta_error']:.3f}"
        print(f"| **{kappa:g}** | **refined, accuracy {args.accuracy:g}: "
              f"{'reached' if doc['accuracy_reached'] else 'NOT reached'}** | | | **{doc['status']}** | "
              f"**{doc['lambda_s'] if doc['lambda_s'] is None else round(doc['lambda_s'], 7)}** ± {est} | | "
              f"**{beta}** | | {total:.0f} |", flush=True)
        if any(abs(kappa - float(k)) < 1e-12 for k in args.check_kappas.split(",") if k):
            tight = adaptive_stick(kappa, args.accuracy / 4)
            d = abs(tight["lambda_s"] - doc["lambda_s"])
            print(f"| {kappa:g} | check: accuracy {args.accuracy / 4:g} | | | {tight['status']} | "
                  f"{tight['lambda_s']:.7g} ± {tight['lambda_s_error']:.2g} | | | |Δλ_s| = {d:.2g} = "
                  f"{d / err:.2f} × the estimate | {sum(lev['time_s'] for lev in tight['levels']):.0f} |", flush=True)


if __name__ == "__main__":
    main()
