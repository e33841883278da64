# # An impermeable soft particle sliding near a neutral and a repulsive wall
#
# This demo solves the steady soft-lubrication problem of docs/formulation.md for an
# impermeable particle (κ̄ = 0) at one flow strength λ, once near a neutral wall
# (C_r = 0) and once near a repulsive wall (C_r = 2, L_r = 0.1), and compares the
# gap H and film pressure P along the sliding direction (the line Y = 0).
#
# Run it with `make demo` (set-up included) or
# `.venv/bin/python demos/impermeable_repulsive_wall.py --out out/demo`.
#
# What happens underneath, in one call of `fem_slip.solve`:
# * the film grid preset gives a uniform grid on Ω₂ = [−3, 3]², of which only
#   Y ≥ 0 is meshed (the problem is symmetric in Y);
# * the Reynolds equation (R) is discretised with Q1 finite elements (dolfinx);
# * the deflection (E) is the exact integral of the Q1 load against 1/r,
#   applied by zero-padded FFT;
# * Newton's method (GMRES on the exact Jacobian, preconditioned by a lagged
#   single-precision LU of a reduced Jacobian) solves (R)+(G)+(E)+(D), starting
#   from the solution on a grid of half the resolution (grid sequencing) and
#   falling back to continuation in λ when a direct solve fails.

import argparse
import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")            # off-screen
import matplotlib.pyplot as plt

import fem_slip
from fem_slip.driver import resolve_grid

parser = argparse.ArgumentParser(
    description="An impermeable particle at one flow strength, near a neutral (C_r = 0) and a repulsive wall: "
                "result files, VTK, pictures and the gap/pressure profiles along the sliding direction.",
    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
parser.add_argument("--lam", type=float, default=0.01, help="flow strength λ, 0 < lam <= 100")
parser.add_argument("--Cr", type=float, default=2.0, help="repulsion strength of the repulsive wall, > 0")
parser.add_argument("--preset", default="default", help="film grid preset (coarse, default, fine, auto, …)")
parser.add_argument("--out", default="out/demo", help="output directory (neutral/, repulsive/, profiles.png)")
args = parser.parse_args()
logging.getLogger().setLevel(logging.WARNING)
out = Path(args.out)
# bad arguments: one line and exit 2, before any solve
if not args.Cr > 0:
    parser.error(f"--Cr {args.Cr:g} is out of range; valid range: Cr > 0 (the repulsive wall)")
try:
    resolve_grid(args.preset, fem_slip.State(lam=args.lam, Cr=args.Cr))
except ValueError as e:
    parser.error(str(e))

# ## Two states: neutral and repulsive wall
#
# `State` validates its parameters; `solve` returns fields, observables and the
# solver report. A state that did not converge is reported and not written.
results = {}
for label, Cr in (("neutral", 0.0), ("repulsive", args.Cr)):
    state = fem_slip.State(lam=args.lam, Cr=Cr, Lr=0.1)
    res = fem_slip.solve(state, args.preset)
    r = res.report
    print(f"{label:9s} C_r={Cr:<4g} {r.status}: residual {r.residual:.1e}, {r.iterations} Newton "
          f"iterations, {res.wall_time_s:.2f} s | H_min={res.H_min:.4f} F_D={res.F_D:.4f} F_L={res.F_L:.4f}")
    if not res.converged:
        raise SystemExit(f"{label} state did not converge; nothing written")
    res.save(out / label)
    res.write_vtk(out / label)        # film.vtu: open in ParaView or pyvista
    res.render(out / label)           # film_fields.png, surface.png (off-screen pyvista)
    results[label] = res

# ## Profiles along the sliding direction
#
# On Y = 0 (the first grid row of the half domain) the neutral wall shows the
# soft-EHL picture: a thin film with its constriction on the lagging side
# (X < 0) and an antisymmetric pressure; the repulsive wall holds the particle
# up on a nearly flat, thicker gap with a nearly symmetric pressure.
fig, (ax_h, ax_p) = plt.subplots(2, 1, sharex=True, figsize=(6.4, 6.4))
for label, res in results.items():
    x = res.grid.x
    ax_h.plot(x, res.H[:, 0], label=f"{label} (C_r={res.state.Cr:g})")
    ax_p.plot(x, res.state.lam * res.P[:, 0], label=f"λP, {label}")
    if res.state.Cr > 0:
        ax_p.plot(x, res.P_r[:, 0], "--", label=f"P_r, {label}")
ax_h.set_ylabel("gap H  [h0]")
ax_h.set_ylim(0, 2)
ax_h.legend()
ax_p.set_xlabel("X  [r0]   (sliding direction →)")
ax_p.set_ylabel("load  [G_p (h0/R)^1/2]")
ax_p.legend()
ax_h.set_title(f"λ = {args.lam:g}, κ̄ = 0, preset {args.preset}")
fig.tight_layout()
fig.savefig(out / "profiles.png", dpi=120)
print(f"wrote {out}/profiles.png and neutral/, repulsive/ (result.json, fields.npz, film.vtu, film_fields.png, surface.png)")
