# # A permeable particle at a neutral wall: approaching the sticking point
#
# Fluid in the lubricating film can leave through the particle's pores
# (Darcy flow, docs/formulation.md §5). The pore flow is a 3D Laplace problem in
# the particle, solved here by finite elements on a gmsh mesh of a large cap of
# the half-space z > 0, with the film pressure as Dirichlet data on its flat
# base. Its variationally consistent flux (the weak-form residual at the base
# dofs) is the inflow V that enters the film equation (R).
#
# As the flow weakens (λ ↓) the film pressure that holds the particle up
# drains into the pores: H_min falls faster than λ^{1/2} and the gap closes at
# a finite λ_s — the particle sticks. This demo walks λ down to that point
# with a sweep, then writes, for three states on the way (strong flow, half
# way, and the last converged state right before sticking):
#
# * `film.vtu` (P, H, U_Z, P_r, V on Ω₂) and `pore.vtu` (the 3D pore
#   pressure in the cap) for ParaView or pyvista,
# * off-screen pictures (pyvista) of the film fields, the particle surface and
#   the pore pressure in the cap with the base inflow, right before sticking,
# * PNGs of P and V along the sliding direction (Y = 0).
#
# Run: `.venv/bin/python demos/permeable_neutral_wall.py --out out/permeable`
# (a first run meshes the cap and builds the pore-flow map, ~10 s; both are
# cached on disk for later runs).

import argparse
import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

import fem_slip
from fem_slip import PoreFlowOptions
from fem_slip.driver import CACHE
from fem_slip.fem import backend
from fem_slip.io.render import pore_picture
from fem_slip.io.vtk import write_pore_vtu
from fem_slip.workflows.sweep import SweepSpec, last_converged, run_sweep

parser = argparse.ArgumentParser(
    description="A permeable particle at a neutral wall swept from λ = 2 to its sticking point: three states "
                "with film and 3D pore pressure (VTK), pictures right before sticking, P and V profiles.",
    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
parser.add_argument("--kappa", type=float, default=1.03e-3, help="permeability κ̄ = κ/h0², 0 < kappa <= 1")
parser.add_argument("--preset", default="coarse", help="film grid and cap mesh preset (coarse, default, fine)")
parser.add_argument("--n", type=int, default=12, help="λ values of the sweep from 2 to 0.01 (>= 2)")
parser.add_argument("--out", default="out/permeable",
                    help="output directory (sweep/, lam=*/, pictures/, P_V_profiles.png)")
args = parser.parse_args()
logging.getLogger().setLevel(logging.WARNING)
out = Path(args.out)
if not 0 < args.kappa <= 1:          # bad arguments: one line and exit 2, before any solve
    parser.error(f"--kappa {args.kappa:g} is out of range; valid range: 0 < kappa <= 1 (a permeable particle)")

# ## The sweep
#
# From λ = 2 down to 0.01 with continuation. It stops cleanly where the gap
# closes (status `stick`), after adding states right up to the sticking point,
# and traces the branch on to where it ends: the sticking point λ_s.
spec = SweepSpec(kappa=args.kappa, Cr=0.0, lam_max=2.0, lam_min=0.01, n=args.n, preset=args.preset)
doc = run_sweep(spec, out / "sweep", progress=False)
for r in doc["rows"]:
    h = "" if r["H_min"] is None else f"H_min={r['H_min']:.5f}  Q={r['Q']:.5f}"
    print(f"λ={r['lam']:.5g}  {r['status']:>9s}  {h}")
end = doc.get("branch_end")
if end and end["lambda_s"] is not None:
    print(f"sticking point λ_s = {end['lambda_s']:.5g} ({end['status']}, the branch end); "
          f"last converged λ = {doc['lam_last_converged']:.5g}")

# ## Three states in detail
#
# The last converged state is read back from the sweep (it is its resume
# point), the others are solved directly.
conv = [r for r in doc["rows"] if r["status"] == "converged"]
picks = [conv[0]["lam"], conv[len(conv) // 2]["lam"]]
results = [fem_slip.solve(spec.state(lam), args.preset) for lam in picks]
last = last_converged(out / "sweep")
results.append(fem_slip.solve(last.state, args.preset, start=last))

dmap = CACHE.pore_map(results[0].grid, PoreFlowOptions(engine="fem"))
fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
for res in results:
    if not res.converged:
        raise SystemExit(f"state λ={res.state.lam:g} did not converge; nothing written")
    d = out / f"lam={res.state.lam:.5g}"
    res.save(d)
    res.write_vtk(d)
    p = dmap.pore_pressure(res.P)                                  # 3D pore pressure in the cap
    write_pore_vtu(d / "pore.vtu", p)
    X = res.grid.x
    lab = f"λ={res.state.lam:.4g}, H_min={res.H_min:.4f}"
    a1.plot(X, res.P[:, 0], label=lab)
    a2.plot(X, res.V[:, 0], label=lab)
a1.set_ylabel("P [P_c]")
a2.set_ylabel("V [V_c] (into the particle)")
a2.set_xlabel("X [r0] (sliding direction)")
a1.legend(fontsize=8)
for a in (a1, a2):
    a.grid(alpha=0.3)
a1.set_title(f"permeable particle, neutral wall, κ̄={args.kappa:g}")
fig.tight_layout()
fig.savefig(out / "P_V_profiles.png", dpi=120)
# ## Pictures right before sticking
#
# The last state: film maps and the particle surface (`Result.render`), and
# the pore pressure in the cap with the inflow V on its base.
last_res = results[-1]
pictures = last_res.render(out / "pictures")
pictures.append(pore_picture(*backend.p1_point_data(p), last_res.full_fields(), out / "pictures" / "pore.png",
                             title=f"lam={last_res.state.lam:.4g}"))
print(f"wrote {out}/lam=*/film.vtu, pore.vtu, result.json; {out / 'P_V_profiles.png'}; "
      + ", ".join(str(q) for q in pictures))
