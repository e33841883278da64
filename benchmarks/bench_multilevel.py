"""The quadtree cycle against the near-field LU (``solvers/precond/quadtree_cycle.py``).

Part A, the preconditioners themselves: at each adaptive level's converged state
(``solve --accuracy 0.01``; the levels the loop builds), right-preconditioned
GMRES from zero on a random right-hand side to relative residuals 1e-2, 1e-4,
1e-6 with each preconditioner (the exact near-field LU, its incomplete LU that
Newton uses, the cycle), its build time and the time per iteration
(product + preconditioner). Independent of the depth means a flat column.

Part B, the runs: ``fem-slip solve --accuracy 0.01 --precond near|cycle`` (near:
the incomplete LU) in
fresh processes (``fresh.run_fresh``; the FEM rows with their own empty cache,
so both build their cap meshes), wall and CPU time, peak memory, Newton and
GMRES iterations per level, and the answer's difference between the two
(FEM: each run meshes its own caps, and HXT meshes are not repeatable run to
run, so its Δ is the meshes' too).

Usage: python benchmarks/bench_multilevel.py [--parts ab] [--out FILE]
Output: benchmarks/results/multilevel.md (stamped; one part alone is printed, or goes to --out).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla

sys.path.insert(0, str(Path(__file__).parent))
from fresh import cli_command, run_fresh  # noqa: E402  (benchmarks/fresh.py, beside this script)
from stamp import stamp  # noqa: E402

OUT = Path(__file__).parent / "results" / "multilevel.md"
ACCURACY = 0.01
# (λ, κ̄): lubricated (the film block carries the load), a neutral wall at moderate and strong
# flow, a dry contact, and the approach to sticking
QUALITY_STATES = [(0.05, 2.07e-4), (0.01, 0.0), (1e-3, 0.0)]
RUN_STATES = [(0.1, 0.0), (0.05, 2.07e-4), (0.01, 0.0), (3e-3, 0.0), (1e-3, 0.0), (0.04, 2.07e-4)]
FEM_STATES = [(0.05, 2.07e-4)]
RTOLS = (1e-2, 1e-4, 1e-6)


def _gmres(pb, z, pc, b, rtol):
    from fem_slip.fem import backend as fx     # scipy's GMRES tolerance keyword by version
    matvec, n = pb.jacobian_operator(z)
    count = [0]

    def op(v):
        count[0] += 1
        return matvec(pc.apply(v))

    t0 = time.perf_counter()
    _, info = fx.gmres(spla.LinearOperator((n, n), matvec=op, dtype=float), b, rtol, restart=400)
    return (count[0] if info == 0 else None), time.perf_counter() - t0


def part_a() -> list[str]:
    from fem_slip.model.grid import FilmGrid
    from fem_slip.params import State
    from fem_slip.solvers import adaptive
    from fem_slip.solvers.precond import TwoLevel
    from fem_slip.solvers.precond.multilevel import quadtree_transfer
    lines = ["## A. GMRES iterations at each level's state (random right-hand side)", "",
             f"`solve --accuracy {ACCURACY:g}`'s levels; iterations to a relative residual of "
             + " / ".join(f"{r:g}" for r in RTOLS) + "; build [s]; time per iteration [ms]. The cycle's "
             "levels: the root and the coarser quadtrees, each with ≥ 1.7× the nodes of the one below.", "",
             "| λ | κ̄ | nodes | near-field LU | build | ms/it | near-field ILU (Newton's) | build | ms/it "
             "| cycle | levels | build | ms/it |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for lam, kappa in QUALITY_STATES:
        state = State(lam=lam, kappa=kappa)
        seen = []
        orig = adaptive.LevelSolver.newton

        def spy(self, pb, pc, z0, report, tol=None):
            z, rep = orig(self, pb, pc, z0, report, tol)
            seen.append((self, pb, pc, z.copy()))
            return z, rep

        adaptive.LevelSolver.newton = spy
        try:
            run = adaptive.solve_adaptive(state, ACCURACY, FilmGrid.preset("default"), precond="cycle")
        finally:
            adaptive.LevelSolver.newton = orig
        final = {L.grid.size for L in run.levels}
        done = set()
        for sv, pb, pc, z in seen:
            if pb.grid.size not in final or pb.grid.size in done or pb.state != state:
                continue
            done.add(pb.grid.size)
            rng = np.random.default_rng(0)
            b = rng.standard_normal(z.size)
            transfer = quadtree_transfer(sv.root, pb.grid)
            near = TwoLevel(sv.coarse, transfer=transfer, cycle="near")
            ilu = TwoLevel(sv.coarse, transfer=transfer, cycle="near", incomplete=True)
            row = [f"{lam:g}", f"{kappa:g}", str(pb.grid.size)]
            for p in (near, ilu, pc):
                t0 = time.perf_counter()
                p.refresh(pb, z)
                build = time.perf_counter() - t0
                its, ts = zip(*(_gmres(pb, z, p, b, r) for r in RTOLS))
                per = sum(ts) / max(sum(i or 0 for i in its), 1) * 1e3
                row += [" / ".join("–" if i is None else str(i) for i in its)]
                if p is pc:
                    row += [str(len(getattr(pc, "levels", [])) or "–")]
                row += [f"{build:.2f}", f"{per:.0f}"]
            lines.append("| " + " | ".join(row) + " |")
            print("  " + lines[-1], flush=True)
    return lines + [""]


def _run(lam, kappa, precond, fem, tmp):
    args = ["solve", "--lam", f"{lam:g}", "--kappa", f"{kappa:g}", "--accuracy", f"{ACCURACY:g}",
            "--precond", precond, "--quiet", "--out", str(tmp / "out")]
    if fem:
        args += ["--darcy", "fem"]
    shutil.rmtree(tmp / "out", ignore_errors=True)
    run = run_fresh(cli_command(*args), tmp / "log.txt", cache=(tmp / f"cache-{precond}") if fem else None)
    d = json.loads((tmp / "out" / "result.json").read_text()) if run.exit == 0 else None
    return run, d


def part_b() -> list[str]:
    lines = ["## B. Whole runs in fresh processes", "",
             f"`fem-slip solve --lam L --kappa K --accuracy {ACCURACY:g} --precond P` (FEM: `--darcy fem`, each with "
             "its own empty cache). Newton / GMRES iterations per level; max |Δ| relative of H_min, F_D, F_L, Q "
             "between the two (FEM: each run meshes its own caps, and HXT meshes are not repeatable run to run, "
             "so its Δ is the meshes' too).", "",
             "| λ | κ̄ | pore flow | P | wall [s] | CPU [s] | peak [GB] | Newton / GMRES per level | Δ answer |",
             "|---|---|---|---|---|---|---|---|---|"]
    tmp = Path(tempfile.mkdtemp(prefix="bench_multilevel_"))
    try:
        for fem, states in ((False, RUN_STATES), (True, FEM_STATES)):
            for lam, kappa in states:
                res = {}
                for precond in ("near", "cycle"):
                    run, d = _run(lam, kappa, precond, fem, tmp)
                    res[precond] = (run, d)
                ref = res["near"][1]
                for precond, (run, d) in res.items():
                    if d is None:
                        per, diff = f"exit {run.exit}", "–"
                    else:
                        per = ", ".join(f"{L['newton']}/{L['gmres']}" for L in d["accuracy"]["levels"])
                        diff = ("–" if precond == "near" or ref is None else
                                f"{max(abs(d[k] - ref[k]) / max(abs(ref[k]), 1e-300) for k in ('H_min', 'F_D', 'F_L', 'Q')):.1e}")
                    lines.append(f"| {lam:g} | {kappa:g} | {'fem' if fem else 'half-space'} | {precond} | "
                                 f"{run.wall_s:.1f} | {run.cpu_s:.1f} | {run.peak_gb:.2f} | {per} | {diff} |")
                    print("  " + lines[-1], flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return lines + [""]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="ab", help="a: the preconditioners at each level; b: whole runs")
    ap.add_argument("--out", type=Path, default=None, help=f"the tables' file (default: {OUT.name} for both "
                    "parts; none, printed only, for one)")
    args = ap.parse_args()
    if not set(args.parts) <= set("ab") or not args.parts:
        ap.error(f"--parts: {args.parts!r}; valid: a, b or ab")
    out = [stamp(Path(__file__).name), "", "# The quadtree cycle against the near-field LU", ""]
    # B first: a forked child's peak memory (ru_maxrss) counts the parent's pages before its exec,
    # and part A's solves grow this process
    b = part_b() if "b" in args.parts else []
    a = part_a() if "a" in args.parts else []
    out += a + b
    out_file = args.out or (OUT if set(args.parts) == set("ab") else None)
    if out_file is None:                 # the committed file keeps both parts of one run
        print("\n".join(out))
        print("(one part: not written; --out FILE writes it)")
        return
    out_file.write_text("\n".join(out) + "\n")
    print(f"wrote {out_file}")


if __name__ == "__main__":
    main()
