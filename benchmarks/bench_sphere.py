"""The finite sphere against the half ball as R/h0 grows (not a test).

The states (λ, κ̄, C_r) = (0.1, 2.07e-4, 0) and (0.3, 2.07e-4, 0) on the `default` film preset
with the P1 FEM pore flow, for R/h0 = 10, 100, 1000: the half ball (R_cap = 12 r0, Robin) and
the particle itself, a sphere of radius R_s = sqrt(R/h0) r0 (p = 0 on its upper hemisphere). Each run starts from
an empty on-disk cache and a fresh in-memory one, so "cold" includes meshing (R/h0 ≠ 10; the
R/h0 = 10 sphere is the shipped preset mesh) and reducing the maps of the film grid and of
its sequencing level; "solve" is the solver's own time. A state that does not converge
(`stick`) shows its path's last converged state, at its own λ.

    .venv/bin/python benchmarks/bench_sphere.py | tee benchmarks/results/sphere_rh0.md
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import logging
import os
import tempfile
import time

import fem_slip
from fem_slip import PoreFlowOptions, State
from fem_slip.driver import Cache

STATE = State(lam=0.1, kappa=2.07e-4)
RATIOS = (10.0, 100.0, 1000.0)
# λ = 0.1 lies near or past the sticking point once R/h0 ≥ 100 (the pore
# load c = 12 κ̄ sqrt(R/h0) grows tenfold to R/h0 = 1000): 0.3 compares the caps clear of it
LAMS = (0.1, 0.3)


def run(state: State, R_over_h0: float, geometry: str):
    """(result, cold seconds) of `state` at R_over_h0 with a `geometry` cap, from empty caches."""
    with tempfile.TemporaryDirectory() as d:
        old = os.environ.get("FEM_SLIP_CACHE")
        os.environ["FEM_SLIP_CACHE"] = d
        try:
            t0 = time.perf_counter()
            res = fem_slip.solve(state.with_(R_over_h0=R_over_h0), "default",
                                 pore=PoreFlowOptions(geometry=geometry), cache=Cache())
            return res, time.perf_counter() - t0
        finally:
            if old is None:
                del os.environ["FEM_SLIP_CACHE"]
            else:
                os.environ["FEM_SLIP_CACHE"] = old


def _row(R, name, res, cold, half):
    d = res.darcy
    if res.converged:
        obs = f"{res.H_min:.5g} | {res.Q:.5g}"
    else:               # the last converged state of the path, at its own λ
        lc = res.last_converged
        obs = ("– | –" if lc is None else
               f"{lc.H_min:.5g} (λ = {lc.state.lam:.4g}) | {lc.Q:.5g} (λ = {lc.state.lam:.4g})")
    both = res.converged and half.converged and res is not half
    ratio = f"{res.H_min / half.H_min:.3f} | {res.Q / half.Q:.3f}" if both else "– | –"
    return (f"| {R:g} | {name} | {d.cap_radius:.4g} | {res.report.status} | {obs} | {ratio} | "
            f"{d.base_dofs} / {d.volume_dofs} | {cold:.1f} | {res.wall_time_s:.2f} |")


def main():
    print(stamp(__file__.split("/")[-1]))
    logging.getLogger().setLevel(logging.WARNING)
    for lam in LAMS:
        state = STATE.with_(lam=lam)
        print(f"\nSphere vs half ball, (λ, κ̄, C_r) = ({lam:g}, {state.kappa:g}, 0), `default` film, FEM P1\n")
        print("| R/h0 | cap | cap_radius [r0] | status | H_min | Q | sphere/half ball: H_min | Q | "
              "base / volume dofs | cold [s] | solve [s] |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for R in RATIOS:
            half, t_half = run(state, R, "halfspace")
            print(_row(R, "half ball", half, t_half, half), flush=True)
            print(_row(R, "sphere", *run(state, R, "sphere"), half), flush=True)


if __name__ == "__main__":
    main()
