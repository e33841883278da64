# # Cross-validating the FEM pore flow against a boundary element method
#
# The published model computed the pore flow with a BEM on the flat base of a
# half-space particle. fem_slip solves it with 3D finite elements on a cap
# mesh instead, and ships a half-space BEM of its own for exactly this check:
# on a plane the double-layer term vanishes and the boundary integral equation
# is ∬ q(Y)/|X − Y| dS = −2π P(X) with q = ∂p/∂z — the 1/r kernel of the
# elastic convolution, with the same exact bilinear influence coefficients.
#
# This demo solves one permeable state with both engines, prints the table of
# relative differences (observables and the max/L2 differences of the P and
# V fields), then writes the BEM result in the `fields.npz` format and reads
# it back — the path for BEM results computed elsewhere
# (`fem-slip compare-bem --bem-file FILE`). It writes VTK files (film fields
# of both engines, the 3D pore pressure of the FEM) and a PNG of P and V
# along the sliding direction.
#
# Run: `.venv/bin/python demos/cross_validate_bem.py --out out/cross_validate`

import argparse
import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

import fem_slip
from fem_slip import PoreFlowOptions
from fem_slip.driver import CACHE, resolve_grid
from fem_slip.io.compare import differences, markdown
from fem_slip.io.reference import Reference
from fem_slip.io.vtk import write_pore_vtu

parser = argparse.ArgumentParser(
    description="One permeable state solved with the FEM and the built-in BEM pore flow: the table of their "
                "relative differences, the fields.npz exchange format read back, VTK files and a P/V figure.",
    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
parser.add_argument("--lam", type=float, default=0.1, help="flow strength λ, 0 < lam <= 100")
parser.add_argument("--kappa", type=float, default=2.07e-4, help="permeability κ̄ = κ/h0², 0 < kappa <= 1")
parser.add_argument("--Cr", type=float, default=0.5, help="repulsion strength C_r, 0 <= Cr <= 1e4")
parser.add_argument("--preset", default="default", help="film grid and cap mesh preset (coarse, default, fine)")
parser.add_argument("--out", default="out/cross_validate", help="output directory (fem/, bem/, P_V_fem_bem.png)")
args = parser.parse_args()
logging.getLogger().setLevel(logging.WARNING)
out = Path(args.out)

try:                                     # bad arguments: one line and exit 2, before any solve
    state = fem_slip.State(lam=args.lam, kappa=args.kappa, Cr=args.Cr)
    if not state.permeable:
        raise ValueError(f"kappa={args.kappa:g} is out of range; valid range: 0 < kappa <= 1 (pore flow to compare)")
    resolve_grid(args.preset, state)
except ValueError as e:
    parser.error(str(e))
fem = fem_slip.solve(state, args.preset, pore=PoreFlowOptions(engine="fem"))
bem = fem_slip.solve(state, args.preset, pore=PoreFlowOptions(engine="bem"))
for name, r in (("FEM", fem), ("BEM", bem)):
    print(f"{name}: {r.report.status}, residual {r.report.residual:.1e}, H_min={r.H_min:.6f} "
          f"F_D={r.F_D:.6f} F_L={r.F_L:.6f} Q={r.Q:.6f}  (map: {r.darcy.engine}, {r.darcy.base_dofs} base dofs)")
    if not r.converged:
        raise SystemExit(f"{name} state did not converge; nothing written")

# ## The comparison table
mine = {**fem.full_fields(), **fem.observable_dict()}
bem_ref = Reference.from_fields({**bem.full_fields(), **bem.observable_dict()}, "built-in BEM")
print("\n" + markdown(differences(mine, bem_ref), "BEM"))

# ## The exchange format
#
# `save` writes fields.npz: X (nx,), Y (ny,) node coordinates in r0, fields
# (nx, ny) on X × Y (P in P_c, V in V_c, …) and the observables as scalars.
# Any code can write this file; `Reference.read` checks and reads it (and also
# VTU/XDMF point data and CSV tables X,Y,P[,V]).
bem.save(out / "bem")
ref = Reference.read(out / "bem" / "fields.npz")
rows = differences(mine, ref)
assert rows == differences(mine, bem_ref), "file round trip"
print(f"\nread back {out / 'bem' / 'fields.npz'}: the same table (checked)")

# ## Files for ParaView and a figure
fem.save(out / "fem")
fem.write_vtk(out / "fem")
bem.write_vtk(out / "bem")
dmap = CACHE.pore_map(fem.grid, PoreFlowOptions(engine="fem"))
write_pore_vtu(out / "fem" / "pore.vtu", dmap.pore_pressure(fem.P))

fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
for name, r, ls in (("FEM", fem, "-"), ("BEM", bem, "--")):
    a1.plot(r.grid.x, r.P[:, 0], ls, label=name)
    a2.plot(r.grid.x, r.V[:, 0], ls, label=name)
a1.set_ylabel("P [P_c]")
a2.set_ylabel("V [V_c]")
a2.set_xlabel("X [r0]")
a1.set_title(f"λ={args.lam:g}, κ̄={args.kappa:g}, C_r={args.Cr:g}: FEM vs BEM pore flow")
for a in (a1, a2):
    a.legend()
    a.grid(alpha=0.3)
fig.tight_layout()
fig.savefig(out / "P_V_fem_bem.png", dpi=120)
print(f"wrote {out}/fem (film.vtu, pore.vtu), {out}/bem (film.vtu, fields.npz), {out / 'P_V_fem_bem.png'}")
