# # Slip or stick? Sweeps, fits and the regime map of a permeable particle
#
# A permeable particle at a neutral wall sticks: as the flow weakens, fluid
# drains into its pores, the film cannot hold the gap open and H_min → 0 at a
# finite λ_s (H_min ≈ A (λ − λ_s)^{1/2}). A repulsive wall can prevent that:
# above a critical repulsion C_r* the particle slips at every λ and H_min ends
# on a plateau H_r at weak flow (H_min ≈ a λ + b λ^{1/2} + H_r).
#
# This demo maps that behaviour for one permeability with a handful of sweeps
# on the coarse film preset (about 1.5 min on two cores, 96 s measured with warm caches):
#
# 1. λ sweeps from strong (λ = 2) to weak flow (λ = 1e-3) for several C_r,
#    each walked by continuation and stopped cleanly where the gap closes;
# 2. the fits written with every sweep (strong-flow exponent, sticking point,
#    plateau);
# 3. figures: H_min(λ) and F_D(λ) families, the slip/stick regime map over
#    (λ, C_r), and the fields of one state (profiles, V map, deflection split).
#
# Run: `.venv/bin/python demos/slip_stick_map.py --out out/slip_stick`
# (the same sweeps from the command line: `fem-slip sweep --kappa … --Cr …`).

import argparse
import json
import logging
from pathlib import Path

import fem_slip
from fem_slip.workflows.figures import regime_map, state_figures, sweep_figures
from fem_slip.workflows.sticking import StickSpec, trace_level
from fem_slip.workflows.sweep import SweepSpec, run_sweep

parser = argparse.ArgumentParser(
    description="Slip/stick map of a permeable particle: λ sweeps (2 → 1e-3) for several C_r, their fits and "
                "branch ends, H_min(λ)/F_D(λ) figures, the regime map and one state in detail.",
    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
parser.add_argument("--kappa", type=float, default=2.07e-3, help="permeability κ̄, 0 < kappa <= 1")
parser.add_argument("--Cr", default="0,0.15,0.3,1,3", help="repulsion strengths C_r (comma list)")
parser.add_argument("--preset", default="coarse", help="film grid preset of every sweep (coarse, default, …)")
parser.add_argument("--darcy", default="bem", choices=["fem", "bem"],
                    help="pore-flow engine (bem: the fast built-in half-space reference)")
parser.add_argument("--n", type=int, default=14, help="λ values per sweep (>= 2)")
parser.add_argument("--out", default="out/slip_stick", help="output directory (Cr=*/ sweeps, figures, state/)")
args = parser.parse_args()
logging.getLogger().setLevel(logging.WARNING)
out = Path(args.out)

# Every sweep's arguments are checked before the first one runs (one line, exit 2),
# and so is a directory holding this demo's sweeps of other arguments.
try:
    Crs = [float(c) for c in args.Cr.split(",")]
    specs = [SweepSpec(kappa=args.kappa, Cr=Cr, lam_max=2.0, lam_min=1e-3, n=args.n, preset=args.preset,
                       darcy=args.darcy) for Cr in Crs]
except ValueError as e:
    parser.error(f"{e} (--Cr takes a comma list of numbers >= 0)" if "float" in str(e) else str(e))
if args.kappa <= 0:
    parser.error(f"--kappa {args.kappa:g} is out of range; valid range: 0 < kappa <= 1 (a permeable particle)")
for spec in specs:
    old = out / f"Cr={spec.Cr:g}" / "sweep.json"
    if old.exists() and json.loads(old.read_text()).get("args") != spec.signature():
        parser.error(f"--out {args.out}: {old.parent} holds a sweep with other arguments; use another --out")

# ## The sweeps
#
# `run_sweep` writes sweep.csv / sweep.json into its own directory after every
# state, so rerunning this demo resumes (and finishes instantly once done).
docs = []
for Cr, spec in zip(Crs, specs):
    doc = run_sweep(spec, out / f"Cr={Cr:g}", progress=False)
    docs.append(doc)
    # a fit its points cannot support (too few in its λ range) is "undetermined"
    fits = {k: (None if f.get("undetermined") else f) for k, f in doc["fits"].items()}
    line = f"C_r={Cr:<5g} {doc['status']:>8s}, last converged λ={doc['lam_last_converged']:.4g}"
    end = doc.get("branch_end")
    if end and end["lambda_s"] is not None:
        line += f" | λ_s = {end['lambda_s']:.4g} ({end['status']}, branch end)"
    if fits.get("sticking_power"):
        p = fits["sticking_power"]["params"]
        line += f" (free-exponent fit: β = {p['beta']:.2f})"
    if "plateau" in fits:
        f = fits["plateau"]
        line += " | H_r undetermined" if f is None else f" | H_r = {f['params']['H_r']:.4f} ± {f['errors']['H_r']:.1e}"
    if "strong_flow" in fits:
        f = fits["strong_flow"]
        line += (" | strong-flow exponent undetermined" if f is None else
                 f" | strong-flow exponent a = {f['params']['a']:.3f} ± {f['errors']['a']:.1e}")
    print(line)

# ## Where each branch ends
#
# A sweep only says where natural continuation stopped. The branch itself,
# traced by pseudo-arclength from λ = 1 (`trace_level`), says how it ends:
# in contact (the gap closes), at a fold (a turning point), or not at all
# (slips). Its end points λ_s(C_r) are the phase boundary of the map.
curve = []
for Cr in Crs:
    lev = trace_level(StickSpec(kappa=args.kappa, Cr=Cr, darcy=args.darcy, levels=(args.preset,)), args.preset)
    curve.append({"Cr": Cr, "status": lev["status"], "lambda_s": lev["lambda_s"]})
    print(f"C_r={Cr:<5g} branch: {lev['status']}" + ("" if lev["lambda_s"] is None else f" at λ_s={lev['lambda_s']:.5g}"))

# ## Figures
#
# Every PNG has a CSV with the numbers behind it. The H_min(λ) family shows
# the λ^{1/2} guide; sticking sweeps end at a dashed line at their branch end λ_s.
written = sweep_figures(docs, out, stem="sweeps")
written += regime_map(docs, out, curve=curve)

# ## One state in detail
#
# The strongest repulsion at λ = 0.05: the pressure is nearly symmetric, the
# particle is held up by repulsion, and the pore inflow V concentrates where
# the film pressure is high.
res = fem_slip.solve(fem_slip.State(lam=0.05, kappa=args.kappa, Cr=docs[-1]["args"]["Cr"]),
                     args.preset, pore=fem_slip.PoreFlowOptions(engine=args.darcy))
if res.converged:
    written += state_figures(res, out, stem="state")
    res.save(out / "state")
print("wrote " + ", ".join(str(p) for p in written))
