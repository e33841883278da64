"""The commands a user waits for, timed as a user runs them (not a test).

Each row is one ``fem-slip`` command in a fresh process (``fresh.run_fresh``: the interpreter,
imports, form compilation, the solve and the result files; default threads; the user's
FEM_SLIP_CACHE, so cap meshes of earlier runs are reused as they would be), repeated REPEAT
times where it is short: min and median wall time, since this VM's wall times vary by ±20 %
from run to run, and by ±30 % from hour to hour: each row also gives the reference kernel's time
(``fem_slip.io.stamp.reference_kernel_ms``) just before it. Beside it the goal (issue 22) and the answer, so a faster row that moved its
answer shows it. Run it alone: two processes on the 2 cores slow each other down.

    .venv/bin/python benchmarks/bench_interactive.py [--rows solve,stick,critical] [--out FILE]

→ benchmarks/results/interactive.md (a subset of the rows goes to --out only: the committed
table keeps every row from one run)
"""
from stamp import stamp  # noqa: E402  (benchmarks/stamp.py, beside this script)
from fresh import cli_command, run_fresh  # noqa: E402
from fem_slip.io.stamp import reference_kernel_ms
import argparse
import json
import shutil
import statistics
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = HERE / "results" / "interactive.md"
REPEAT = 3

# (group, CLI arguments after the command, goal [s] or None, repeats)
ROWS = [
    ("solve", ["solve", "--lam", "1e-3", "--kappa", "0", "--Cr", "0", "--accuracy", "0.01"], 8, REPEAT),
    ("solve", ["solve", "--lam", "0.05", "--kappa", "2.07e-4", "--accuracy", "0.01"], 6, REPEAT),
    ("solve", ["solve", "--lam", "1e-4", "--accuracy", "0.02"], 20, REPEAT),
    ("stick", ["stick-point", "--kappa", "2.07e-4", "--accuracy", "0.02"], None, 1),
    ("stick", ["stick-point", "--kappa", "2.07e-4", "--accuracy", "0.005"], 90, 1),
    ("critical", ["critical", "--kappa", "2.07e-4", "--accuracy", "0.02"], 300, 1),
    ("critical", ["critical", "--kappa", "2.07e-3", "--accuracy", "0.02"], 300, 1),
]


def answer(group: str, out: Path) -> str:
    """The row's answer from its output directory."""
    if group == "solve":
        d = json.loads((out / "result.json").read_text())
        e = d["error_estimate"]
        return (f"H_min {d['H_min']:.6g} (±{e['H_min']:.1e}), F_D {d['F_D']:.6g}; "
                f"{d['mesh']['nodes']} nodes, {d['iterations']} Newton / {d['linear_iterations']} GMRES")
    if group == "stick":
        d = json.loads((out / "stick.json").read_text())
        if d.get("lambda_s") is None:
            return d["status"]
        return f"λ_s {d['lambda_s']:.6g} ± {d['lambda_s_error']:.2g} ({d['status']}, {len(d['levels'])} levels)"
    d = json.loads((out / "critical.json").read_text())
    b = d["branches"]
    return f"C_r* {b['Cr_star']:.4g} ± {b['Cr_star_error']:.2g}, bracket [{b['Cr_stick']:.4g}, {b['Cr_slip']:.4g}]"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default="solve,stick,critical", help="groups to run (comma-separated)")
    ap.add_argument("--out", type=Path, default=None, help=f"the table's file (default: {OUT.name} for every row; "
                    "none, printed only, for a subset)")
    args = ap.parse_args()
    groups = set(args.rows.split(","))
    unknown = groups - {g for g, *_ in ROWS}
    if unknown:
        ap.error(f"--rows: unknown group(s) {', '.join(sorted(unknown))}; valid: solve, stick, critical")
    out_file = args.out or (OUT if groups >= {g for g, *_ in ROWS} else None)
    lines = [stamp(Path(__file__).name), "", "# Commands at interactive speed", "",
             "Fresh processes, wall time as the user waits (min / median of the repeats); CPU time and peak "
             "memory of the fastest run; the reference kernel's time just before the row (the machine's "
             "speed then: larger is slower).", "",
             "| command | runs | wall min [s] | median [s] | goal [s] | CPU [s] | peak [GB] | kernel [ms] | answer |",
             "|---|---|---|---|---|---|---|---|---|"]
    tmp = Path(tempfile.mkdtemp(prefix="bench_interactive_"))
    try:
        for group, args, goal, n in ROWS:
            if group not in groups:
                continue
            runs, kernel = [], reference_kernel_ms()
            for _ in range(n):
                out = tmp / "out"
                shutil.rmtree(out, ignore_errors=True)
                runs.append(run_fresh(cli_command(*args, "--quiet", "--out", str(out)), tmp / "log.txt"))
                if runs[-1].exit != 0:
                    break
            best = min(runs, key=lambda r: r.wall_s)
            ok = all(r.exit == 0 for r in runs)
            ans = answer(group, out) if ok else f"exit {runs[-1].exit}: " + (tmp / "log.txt").read_text()[-200:]
            walls = [r.wall_s for r in runs]
            lines.append(f"| `fem-slip {' '.join(args)}` | {len(runs)} | {best.wall_s:.1f} | "
                         f"{statistics.median(walls):.1f} | {'–' if goal is None else goal} | {best.cpu_s:.1f} | "
                         f"{best.peak_gb:.2f} | {kernel:.0f} | {ans} |")
            print(lines[-1], flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if out_file is None:
        print("(a subset of the rows: not written; --out FILE writes it)")
        return
    out_file.write_text("\n".join(lines) + "\n")
    print(f"wrote {out_file}")


if __name__ == "__main__":
    main()
