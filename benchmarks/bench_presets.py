"""Run time versus error for the film presets and both solvers (not a test).

For each state and preset: unknowns, Newton iterations (fine level; coarse
levels of the grid sequencing in brackets), cold time (a fresh process: mesh,
forms from the JIT disk cache, elastic matrix, pore-flow map from its disk
cache, solve), warm time (the same state solved again in that process, best
of three), and
the relative error of H_min, F_D, F_L, Q against a Richardson-extrapolated
reference (film grids n = 48 and 64, order 2: f* = f64 + (f64 − f48)/((64/48)² − 1)).
With --picard the published fixed-point baseline solves the same state on the
same grid to the same full-system tolerance (1e-8), with the largest
under-relaxation factor of a ladder that converges (chosen in hindsight per
state: the strictest baseline), and at the CLI's fixed factor ω = 0.1 (one
factor for every state, as a published run would use); best of two runs each.
Its errors equal Newton's
(same discrete solution), so only its time and iterations are shown.

Permeable states use the cap mesh of the preset; the references use the fine
cap mesh for both grids (the film-grid error only: the cap-mesh error is in
benchmarks/bench_darcy.py).

    .venv/bin/python benchmarks/bench_presets.py [--presets coarse,default,fine] [--picard]
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
import argparse
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REF_FILE = HERE / "reference.json"
REF_N = (48, 64)
STATES = [(0.1, 0.0, 0.0), (0.1, 2.0, 0.0), (0.01, 0.0, 0.0), (0.01, 2.0, 0.0),
          (0.1, 0.0, 2.07e-4), (0.1, 2.0, 2.07e-4)]
OMEGAS = (0.5, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002)
DEFAULT_OMEGA = 0.1     # the CLI's --picard-omega: one fixed factor for every state
KEYS = ("H_min", "F_D", "F_L", "Q")


def _one(lam, Cr, kappa, preset, n=None, picard=False):
    """In this process: start-up + solve (cold), the same solve again (warm),
    optionally Picard. Returns a dict."""
    logging.getLogger().setLevel(logging.WARNING)
    t0 = time.perf_counter()
    import fem_slip
    from fem_slip import FilmGrid, PoreFlowOptions, State
    from fem_slip.model.porous.meshes import CapMeshSpec
    s = State(lam=lam, Cr=Cr, kappa=kappa)
    grid = FilmGrid(3.0, n, name=f"n{n}") if n else FilmGrid.preset(preset)
    cap = CapMeshSpec.preset("fine") if n else None
    pore = PoreFlowOptions(cap=cap)
    r1 = fem_slip.solve(s, grid, pore=pore)
    cold = time.perf_counter() - t0
    # warm: the best of three (this VM's throughput varies by ±30 %)
    warm = [fem_slip.solve(s, grid, pore=pore) for _ in range(3 if n is None else 0)]
    r2 = min(warm, key=lambda r: r.wall_time_s) if warm else r1
    d = r2.to_dict()
    d.update(cold_s=cold, warm_s=r2.wall_time_s, coarse_iterations=r2.report.coarse_iterations)
    if picard:
        d["picard"] = d["picard_default"] = None
        for om in OMEGAS:
            p = _picard(fem_slip, s, grid, om)
            if om == DEFAULT_OMEGA:
                d["picard_default"] = p
            if p is not None and d["picard"] is None:
                d["picard"] = p
            if d["picard"] is not None and om <= DEFAULT_OMEGA:
                break
    return d


def _picard(fem_slip, s, grid, om):
    """Picard at under-relaxation om: best of two runs (Newton's warm time is a
    best of three), or None if it does not converge."""
    p = fem_slip.solve(s, grid, fem_slip.SolverOptions(solver="picard", picard_omega=om))
    if not p.converged:
        return None
    p = min(p, fem_slip.solve(s, grid, fem_slip.SolverOptions(solver="picard", picard_omega=om)), key=lambda r: r.wall_time_s)
    return dict(omega=om, iterations=p.report.iterations, time_s=p.wall_time_s, residual=p.report.residual)


def run_subprocess(*args, **kw):
    code = (f"import sys, json; sys.path.insert(0, {str(HERE)!r}); import bench_presets as b; "
            f"print('@@' + json.dumps(b._one(*{args!r}, **{kw!r})))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    line = [l for l in p.stdout.splitlines() if l.startswith("@@")]
    if not line:
        raise RuntimeError(p.stderr[-3000:])
    return json.loads(line[0][2:])


def reference(lam, Cr, kappa):
    refs = json.loads(REF_FILE.read_text()) if REF_FILE.exists() else {}
    key = f"lam={lam:g},Cr={Cr:g},kappa={kappa:g},n={REF_N}"
    if key not in refs:
        rows = []
        for n in REF_N:
            d = run_subprocess(lam, Cr, kappa, None, n=n)
            if not d["converged"]:
                raise RuntimeError(f"reference {key} n={n} did not converge")
            rows.append(d)
        q = (REF_N[1] / REF_N[0]) ** 2 - 1.0
        refs[key] = {k: rows[1][k] + (rows[1][k] - rows[0][k]) / q for k in KEYS}
        refs[key].update({f"{k}_n{REF_N[1]}": rows[1][k] for k in KEYS},
                         time_s=[r["warm_s"] for r in rows])
        REF_FILE.write_text(json.dumps(refs, indent=1))
    return refs[key]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="coarse,default,fine")
    ap.add_argument("--picard", action="store_true")
    ap.add_argument("--states", default=None, help="indices into STATES, e.g. 0,2")
    args = ap.parse_args()
    print(stamp(__file__.split("/")[-1]))
    states = STATES if args.states is None else [STATES[int(i)] for i in args.states.split(",")]
    head = "| λ | C_r | κ̄ | preset | unknowns | Newton it. | cold [s] | warm [s] |"
    if args.picard:
        head += (" Picard best ω | Picard it. | Picard [s] | speed-up |"
                 f" Picard at ω = {DEFAULT_OMEGA:g} (CLI default): speed-up |")
    head += " err H_min | err F_D | err F_L | err Q |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for lam, Cr, kappa in states:
        ref = reference(lam, Cr, kappa)
        for preset in args.presets.split(","):
            d = run_subprocess(lam, Cr, kappa, preset, picard=args.picard)
            err = {k: (abs(d[k] - ref[k]) / abs(ref[k]) if ref[k] else 0.0) for k in KEYS}
            row = (f"| {lam:g} | {Cr:g} | {kappa:g} | {preset} | {d['n_unknowns']} | "
                   f"{d['iterations']} (+{d['coarse_iterations']}) | {d['cold_s']:.2f} | {d['warm_s']:.2f} |")
            if args.picard:
                p, q = d["picard"], d["picard_default"]
                row += (" diverged for all ω | | | |" if p is None else
                        f" {p['omega']:g} | {p['iterations']} | {p['time_s']:.1f} | {p['time_s'] / d['warm_s']:.0f}× |")
                row += (" diverged |" if q is None else
                        f" {q['iterations']} it., {q['time_s']:.1f} s: {q['time_s'] / d['warm_s']:.0f}× |")
            row += "".join(f" {err[k]:.1e} |" if kappa or k != "Q" else " – |" for k in KEYS)
            print(row, flush=True)


if __name__ == "__main__":
    main()
