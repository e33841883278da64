"""Command line: ``fem-slip solve --lam L --kappa K --Cr C [...]``.

Exit codes: 0 converged (result files written), 3 not converged (nothing that
looks like a result is written), 2 invalid input (one-line message)."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

EXIT_OK, EXIT_INPUT, EXIT_NOT_CONVERGED = 0, 2, 3


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        # argparse's own errors: one line, exit 2
        sys.stderr.write(f"fem-slip: error: {message}\n")
        sys.exit(EXIT_INPUT)


def _parser():
    p = _Parser(prog="fem-slip", description="Soft lubrication of permeable particles near repulsive walls (FEM).")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="one steady state (λ, κ̄, C_r)")
    s.add_argument("--lam", type=float, required=True, help="flow strength λ (> 0; study range 1e-4 … 2)")
    s.add_argument("--kappa", type=float, default=0.0, help="permeability κ̄ = κ/h0² (only 0 for now)")
    s.add_argument("--Cr", type=float, default=0.0, help="repulsion strength C_r (>= 0)")
    s.add_argument("--Lr", type=float, default=0.1, help="repulsion length L_r = l_r/h0 (> 0)")
    s.add_argument("--R-over-h0", type=float, default=10.0, help="size ratio R/h0 (> 1)")
    s.add_argument("--preset", default="default", help="film grid preset (meshes/film_presets.toml)")
    s.add_argument("--tol", type=float, default=1e-8, help="full-system residual tolerance (max norm)")
    s.add_argument("--max-iterations", type=int, default=40, help="Newton iterations per continuation step")
    s.add_argument("--out", default=None, help="output directory (result.json, fields.npz)")
    s.add_argument("--vtk", action="store_true", help="also write film.xdmf for ParaView")
    return p


def _summary(res) -> str:
    s, r = res.state, res.report
    lines = [
        f"state    lam={s.lam:g} kappa={s.kappa:g} Cr={s.Cr:g} Lr={s.Lr:g} R/h0={s.R_over_h0:g}",
        f"grid     preset={res.grid.name} L={res.grid.L:g} h={res.grid.h:g} unknowns={res.n_unknowns}",
        f"solver   {r.status}: residual={r.residual:.2e} iterations={r.iterations} "
        f"continuation steps={r.continuation_steps} LU factorisations={r.factorizations} "
        f"time={res.wall_time_s:.2f}s",
    ]
    if res.converged:
        o = res.observables
        lines.append(f"result   H_min={o.H_min:.6g} at (X, Y)=({o.X_min:g}, {o.Y_min:g})  "
                     f"F_D={o.F_D:.6g}  F_L={o.F_L:.6g}  Q={o.Q:.6g}")
    return "\n".join(lines)


def _solve(args) -> int:
    from .params import State
    from .grid import FilmGrid
    from . import coupled

    logging.getLogger().setLevel(logging.WARNING)   # ffcx's compiler chatter
    state = State(lam=args.lam, kappa=args.kappa, Cr=args.Cr, Lr=args.Lr, R_over_h0=args.R_over_h0)
    if state.permeable:
        raise ValueError(f"kappa={args.kappa!r}: permeable particles are not available yet; valid range: kappa = 0")
    if not (args.tol > 0 and args.tol < 1):
        raise ValueError(f"tol={args.tol!r} is out of range; valid range: 0 < tol < 1")
    if args.max_iterations < 1:
        raise ValueError(f"max-iterations={args.max_iterations!r} is out of range; valid range: >= 1")
    grid = FilmGrid.preset(args.preset)
    res = coupled.solve(state, grid=grid, tol=args.tol, max_iterations=args.max_iterations)
    print(_summary(res))
    if not res.converged:
        r = res.report
        hint = (f"; last converged lam={r.lam_reached:g}" if r.lam_reached else "")
        if r.status == "gap_closing":
            hint += " (the gap closes along the path: refine the film grid, e.g. --preset fine)"
        print(f"fem-slip: not converged ({r.status}{hint}); no result written", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    if args.out:
        out = Path(args.out)
        written = res.save(out)
        if args.vtk:
            written.append(res.write_vtk(out))
        print("wrote    " + ", ".join(str(w) for w in written))
    return EXIT_OK


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "solve":
            return _solve(args)
    except ValueError as e:            # ParameterError is a ValueError
        print(f"fem-slip: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
