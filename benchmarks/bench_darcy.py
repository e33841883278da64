"""Pore-flow engines (not a test): truncation of the cap, mesh presets, P1/P2,
FEM vs BEM — run time against the error of V and H_min.

A. Truncation: V = M⁻¹ c (D P + d0) on the default film grid for the film
   pressure P of the state (λ, κ̄, C_r) = (0.1, 2.07e-4, 0), for cap radii
   6, 12, 24 and far conditions dirichlet / robin at the default cap mesh
   size; differences against the largest Robin cap, next to the
   discretisation change default → fine cap mesh.
B. Presets: the coupled state solved with each cap preset and P1/P2 and with
   the BEM, errors of V (max and L2 over Ω₂, relative) and H_min against the
   P2 default-cap solution; map set-up time (cold, no disk cache) and solve
   time; "matched" is the default cap with its base as fine as the film grid.
C. Sticking point λ_s (κ̄ = 2.07e-3, C_r = 0) on the coarse film grid per
   engine — the observable most sensitive to the pore-flow map.

    .venv/bin/python benchmarks/bench_darcy.py [--parts A,B,C]
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import argparse
import logging
import tempfile
import time

import numpy as np

import fem_slip
from fem_slip import FilmGrid, State
from fem_slip import PoreFlowOptions
from fem_slip.driver import CACHE
from fem_slip.model.porous.bem_map import DarcyBEM
from fem_slip.model.porous.fem_map import DarcyFEM
from fem_slip.model.porous.meshes import CapMeshSpec
from fem_slip.workflows.sweep import SweepSpec, run_sweep

STATE = State(lam=0.1, kappa=2.07e-4)


def _V(dmap, film, P):
    return film.flux_field(dmap.D @ P + dmap.d0)


def _diff(a, ref):
    return np.abs(a - ref).max() / np.abs(ref).max(), np.sqrt(np.mean((a - ref) ** 2) / np.mean(ref**2))


def part_a():
    """Truncation with a smooth film pressure P = exp(−ρ²) (so that mesh noise
    does not hide it): for each cap radius the far condition's effect on the
    same mesh, and the change against the R_cap = 24 Robin cap (this one also
    contains the change of the mesh itself, non-nested), for V and Q = ∫V."""
    grid = FilmGrid.preset("default")
    X, Y = grid.XY
    P = np.exp(-(X**2 + Y**2)).ravel()
    P[grid.boundary] = 0.0
    film = CACHE.problem(grid).film
    w = grid.weights.ravel()
    base = CapMeshSpec.preset("default")
    maps = {}
    for R in (6.0, 12.0, 24.0):
        for bc in ("dirichlet", "robin"):
            t0 = time.perf_counter()
            spec = CapMeshSpec(**{**base.__dict__, "radius": R})
            dmap = DarcyFEM(grid, spec, 1, bc)
            V = film.flux_field(dmap.D @ P)               # d0 (outer solution) left out: P alone
            maps[(R, bc)] = (V, float(w @ V), time.perf_counter() - t0)
    ref, Qref, _ = maps[(24.0, "robin")]
    print("\nA. truncation: V on Ω₂ for P = exp(−ρ²), default cap mesh size, P1\n")
    print("| R_cap | far condition | ΔV robin↔dirichlet (same mesh), max / L2 | ΔV vs R=24 robin, max / L2 | Q | ΔQ vs R=24 robin | map set-up [s] |")
    print("|---|---|---|---|---|---|---|")
    for (R, bc), (V, Q, t) in maps.items():
        other = maps[(R, "dirichlet" if bc == "robin" else "robin")][0]
        m1, l1 = _diff(other, V)
        m2, l2 = _diff(V, ref)
        print(f"| {R:g} | {bc} | {m1:.1e} / {l1:.1e} | {m2:.1e} / {l2:.1e} | {Q:.6f} | {abs(Q - Qref) / abs(Qref):.1e} | {t:.1f} |")
    fine = DarcyFEM(grid, CapMeshSpec.preset("fine"), 1, "robin")
    Vf = film.flux_field(fine.D @ P)
    m, l = _diff(maps[(12.0, "robin")][0], Vf)
    print(f"| 12 | robin: default vs fine cap mesh (discretisation) | | {m:.1e} / {l:.1e} | {w @ Vf:.6f} | "
          f"{abs(w @ Vf - maps[(12.0, 'robin')][1]) / abs(w @ Vf):.1e} | |")
    bem = DarcyBEM(grid)
    Vb = film.flux_field(bem.D @ P)
    m, l = _diff(Vb, ref)
    print(f"| ∞ | BEM (half-space, film grid) | | {m:.1e} / {l:.1e} | {w @ Vb:.6f} | {abs(w @ Vb - Qref) / abs(Qref):.1e} | |")


def part_b():
    print("\nB. cap presets, P1/P2, FEM vs BEM: coupled state (λ, κ̄, C_r) = (0.1, 2.07e-4, 0) on the default film grid\n")
    grid = FilmGrid.preset("default")
    runs = {}
    for preset, degree in (("coarse", 1), ("default", 1), ("fine", 1), ("matched", 1),
                           ("coarse", 2), ("default", 2)):
        # "matched": the default cap with h_fine = film h (base as fine as the film grid)
        spec = (CapMeshSpec.preset("default", h_fine=grid.h) if preset == "matched"
                else CapMeshSpec.preset(preset))
        t0 = time.perf_counter()
        dmap = DarcyFEM(grid, spec, degree, "robin", store=None)
        setup = time.perf_counter() - t0
        r = fem_slip.solve(STATE, grid, pore=PoreFlowOptions(cap=spec, degree=degree))
        runs[(preset, degree)] = (r, setup, dmap.info)
    t0 = time.perf_counter()
    DarcyBEM(grid)
    setup = time.perf_counter() - t0
    runs[("BEM", None)] = (fem_slip.solve(STATE, grid, pore=PoreFlowOptions(engine="bem")), setup, None)
    ref = runs[("default", 2)][0]
    print("| engine | cap preset | degree | volume dofs | base dofs | map set-up [s] | solve [s] | "
          "max ΔV/max V | L2 ΔV/L2 V | ΔH_min/H_min | ΔQ/Q |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for (preset, degree), (r, setup, info) in runs.items():
        mx, l2 = _diff(r.V, ref.V)
        eng = "BEM" if preset == "BEM" else "FEM"
        vd = info.volume_dofs if info else "–"
        bd = info.base_dofs if info else r.darcy.base_dofs
        print(f"| {eng} | {preset if eng == 'FEM' else '–'} | {degree or '–'} | {vd} | {bd} | {setup:.1f} | "
              f"{r.wall_time_s:.2f} | {mx:.2e} | {l2:.2e} | {abs(r.H_min - ref.H_min) / ref.H_min:.2e} | "
              f"{abs(r.Q - ref.Q) / ref.Q:.2e} |", flush=True)


def part_c():
    print("\nC. sticking point, κ̄ = 2.07e-3, C_r = 0, coarse film grid (sweep 2 → 0.05, 10 values)\n")
    print("| engine | cap preset | degree | status | last converged λ | λ_s (√ fit) | λ_s, β (free-exponent fit) |")
    print("|---|---|---|---|---|---|---|")
    cases = [("fem", "coarse", 1), ("fem", "default", 1), ("fem", "fine", 1), ("fem", "coarse", 2),
             ("fem", "default", 2)]
    cases.append(("bem", None, None))
    for engine, preset, degree in cases:
        kw = {} if engine == "bem" else dict(cap=preset, degree=degree)
        spec = SweepSpec(kappa=2.07e-3, Cr=0.0, lam_max=2.0, lam_min=0.05, n=10, preset="coarse", darcy=engine,
                         **kw)
        with tempfile.TemporaryDirectory() as d:
            doc = run_sweep(spec, d, progress=False)
        f = doc["fits"]
        # an undetermined fit (too few points, or the √ law contradicted) prints as nan
        s = {k: v for k, v in f.get("sticking", {}).get("params", {}).items() if v is not None}
        pw = {k: v for k, v in f.get("sticking_power", {}).get("params", {}).items() if v is not None}
        print(f"| {engine.upper()} | {preset or '–'} | {degree or '–'} | {doc['status']} | "
              f"{doc['lam_last_converged']:.5g} | {s.get('lambda_s', float('nan')):.5g} | "
              f"{pw.get('lambda_s', float('nan')):.5g}, {pw.get('beta', float('nan')):.2f} |", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--parts", default="A,B,C")
    args = ap.parse_args()
    print(stamp(__file__.split("/")[-1]))
    logging.getLogger().setLevel(logging.WARNING)
    for p in args.parts.split(","):
        {"A": part_a, "B": part_b, "C": part_c}[p]()


if __name__ == "__main__":
    main()
