"""Run time versus error for the film presets (not a test).

For each preset and state: unknowns, Newton iterations, LU factorisations,
cold time (fresh process: mesh, forms from the JIT disk cache, dense elastic
matrix, solve) and warm time (second solve of the state in the same process),
and the relative error of H_min, F_D, F_L against a much finer reference grid
(n = 56, h = 3/56, cached in benchmarks/reference.json).

    .venv/bin/python benchmarks/bench_presets.py [--states quick|all]
"""
import argparse
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REF_FILE = HERE / "reference.json"
REF_N = 56
STATES = [(0.1, 0.0), (0.01, 0.0), (0.1, 2.0)]


def _one(lam, Cr, preset, n=None):
    """Solve in this process twice: (start-up + solve, warm solve, result dict)."""
    logging.getLogger().setLevel(logging.WARNING)
    t0 = time.perf_counter()
    import fem_slip
    from fem_slip import FilmGrid, State
    grid = FilmGrid(3.0, n, name=f"n{n}") if n else FilmGrid.preset(preset)
    r1 = fem_slip.solve(State(lam=lam, Cr=Cr), grid=grid)
    cold = time.perf_counter() - t0
    r2 = fem_slip.solve(State(lam=lam, Cr=Cr), grid=grid) if n is None else r1
    d = r2.to_dict()
    d.update(cold_s=cold, warm_s=r2.wall_time_s)
    return d


def run_subprocess(lam, Cr, preset=None, n=None):
    code = (f"import sys, json; sys.path.insert(0, {str(HERE)!r}); import bench_presets as b; "
            f"print('@@' + json.dumps(b._one({lam}, {Cr}, {preset!r}, {n})))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    line = [l for l in p.stdout.splitlines() if l.startswith("@@")]
    if not line:
        raise RuntimeError(p.stderr[-2000:])
    return json.loads(line[0][2:])


def reference(lam, Cr):
    refs = json.loads(REF_FILE.read_text()) if REF_FILE.exists() else {}
    key = f"lam={lam:g},Cr={Cr:g},n={REF_N}"
    if key not in refs:
        d = run_subprocess(lam, Cr, n=REF_N)
        if not d["converged"]:
            raise RuntimeError(f"reference {key} did not converge")
        refs[key] = {k: d[k] for k in ("H_min", "F_D", "F_L", "residual", "warm_s", "n_unknowns")}
        REF_FILE.write_text(json.dumps(refs, indent=1))
    return refs[key]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="coarse,default,fine")
    ap.add_argument("--states", default="all", choices=["all", "quick"])
    args = ap.parse_args()
    states = STATES if args.states == "all" else STATES[:1]
    print("| λ | C_r | preset | unknowns | iterations | LU | cold [s] | warm [s] | err H_min | err F_D | err F_L |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for lam, Cr in states:
        ref = reference(lam, Cr)
        for preset in args.presets.split(","):
            d = run_subprocess(lam, Cr, preset=preset)
            err = {k: abs(d[k] - ref[k]) / abs(ref[k]) for k in ("H_min", "F_D", "F_L")}
            print(f"| {lam:g} | {Cr:g} | {preset} | {d['n_unknowns']} | {d['iterations']} | "
                  f"{d['factorizations']} | {d['cold_s']:.2f} | {d['warm_s']:.2f} | "
                  f"{err['H_min']:.1e} | {err['F_D']:.1e} | {err['F_L']:.1e} |", flush=True)
        print(f"| {lam:g} | {Cr:g} | reference n={REF_N} | {ref['n_unknowns']} | | | | {ref['warm_s']:.1f} | | | |", flush=True)


if __name__ == "__main__":
    main()
