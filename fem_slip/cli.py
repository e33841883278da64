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
    from . import __version__
    p = _Parser(prog="fem-slip", description="Soft lubrication of permeable particles near repulsive walls (FEM).")
    p.add_argument("--version", action="version", version=f"fem-slip {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="one steady state (λ, κ̄, C_r)")
    s.add_argument("--lam", type=float, required=True, help="flow strength λ (> 0; study range 1e-4 … 2)")
    s.add_argument("--kappa", type=float, default=0.0, help="permeability κ̄ = κ/h0² (>= 0)")
    s.add_argument("--Cr", type=float, default=0.0, help="repulsion strength C_r (>= 0)")
    s.add_argument("--Lr", type=float, default=0.1, help="repulsion length L_r = l_r/h0 (> 0)")
    s.add_argument("--R-over-h0", type=float, default=10.0, help="size ratio R/h0 (> 1)")
    s.add_argument("--preset", default="default",
                   help="film grid preset (meshes/film_presets.toml), or auto: default, refined for a "
                        "neutral-wall weak flow it cannot resolve")
    s.add_argument("--tol", type=float, default=1e-8, help="full-system residual tolerance (max norm)")
    s.add_argument("--max-iterations", type=int, default=40, help="Newton iterations per continuation step")
    _solver_args(s)
    s.add_argument("--out", default=None, help="output directory (result.json, fields.npz)")
    s.add_argument("--vtk", action="store_true", help="also write film.xdmf (and pore.xdmf) for ParaView")
    _darcy_args(s)
    c = sub.add_parser("compare-bem", help="the same state with the FEM and BEM pore-flow engines")
    c.add_argument("--lam", type=float, required=True)
    c.add_argument("--kappa", type=float, required=True)
    c.add_argument("--Cr", type=float, default=0.0)
    c.add_argument("--Lr", type=float, default=0.1)
    c.add_argument("--R-over-h0", type=float, default=10.0)
    c.add_argument("--preset", default="default")
    c.add_argument("--tol", type=float, default=1e-8)
    c.add_argument("--max-iterations", type=int, default=40)
    c.add_argument("--bem-file", default=None,
                   help="compare the FEM result against this file (fields.npz format) instead of the built-in BEM")
    _darcy_args(c, engine=False)

    w = sub.add_parser("sweep", help="walk λ from strong to weak flow (continuation), stop at sticking, fit")
    w.add_argument("--kappa", type=float, default=None, help="permeability κ̄ (>= 0; or use --batch)")
    w.add_argument("--Cr", type=float, default=None, help="repulsion strength C_r (>= 0; or use --batch)")
    w.add_argument("--batch", default=None, help="file of 'kappa, Cr' lines: one sweep per pair (MPI: pairs over ranks)")
    w.add_argument("--Lr", type=float, default=0.1)
    w.add_argument("--R-over-h0", type=float, default=10.0)
    w.add_argument("--lam-max", type=float, default=2.0)
    w.add_argument("--lam-min", type=float, default=1e-4)
    w.add_argument("--n", type=int, default=20, help="number of λ values (log-spaced, >= 2)")
    w.add_argument("--preset", default="default")
    w.add_argument("--darcy", choices=["fem", "bem"], default="fem")
    w.add_argument("--tol", type=float, default=1e-8)
    w.add_argument("--out", required=True, help="output directory (sweep.csv, sweep.json; resumable)")
    w.add_argument("--figures", action="store_true", help="also write H_min(λ), F_D(λ) figures (PNG + CSV)")
    w.add_argument("--no-progress", action="store_true")

    k = sub.add_parser("critical", help="critical repulsion C_r*(κ̄): estimate by the published route, check by sweeps")
    k.add_argument("--kappa", type=float, required=True)
    k.add_argument("--Lr", type=float, default=0.1)
    k.add_argument("--R-over-h0", type=float, default=10.0)
    k.add_argument("--lam-max", type=float, default=2.0)
    k.add_argument("--lam-min", type=float, default=1e-3)
    k.add_argument("--n", type=int, default=16)
    k.add_argument("--preset", default="coarse")
    k.add_argument("--darcy", choices=["fem", "bem"], default="fem")
    k.add_argument("--bisections", type=int, default=3)
    k.add_argument("--out", required=True)
    return p


def _solver_args(p):
    p.add_argument("--solver", choices=["newton", "picard"], default="newton",
                   help="newton (default: Newton-GMRES + continuation) or picard (the published fixed-point baseline)")
    p.add_argument("--picard-omega", type=float, default=0.1, help="picard: under-relaxation factor of U_Z (0 < omega <= 1)")
    p.add_argument("--picard-rule", choices=["residual", "published"], default="residual",
                   help="picard stopping rule: full-system residual <= tol, or the published pressure-change/forces rule")


def _solver_options(args, picard=True):
    """SolverOptions from the flags (validated there: a bad value → exit 2)."""
    from .options import SolverOptions
    extra = (dict(solver=args.solver, picard_omega=args.picard_omega, picard_rule=args.picard_rule,
                  picard_max_iterations=max(args.max_iterations, 20000)) if picard else {})
    return SolverOptions(tol=args.tol, max_iterations=args.max_iterations, **extra)


def _darcy_args(p, engine=True):
    if engine:
        p.add_argument("--darcy", choices=["fem", "bem"], default="fem", help="pore-flow engine (κ̄ > 0)")
    p.add_argument("--geometry", choices=["halfspace", "sphere"], default="halfspace", help="cap geometry (fem)")
    p.add_argument("--degree", type=int, choices=[1, 2], default=1, help="Lagrange degree of the 3D pore pressure (fem)")
    p.add_argument("--far-bc", choices=["robin", "dirichlet"], default="robin", help="far-boundary condition (fem, halfspace)")


def _summary(res) -> str:
    s, r = res.state, res.report
    lines = [
        f"state    lam={s.lam:g} kappa={s.kappa:g} Cr={s.Cr:g} Lr={s.Lr:g} R/h0={s.R_over_h0:g}",
        f"grid     preset={res.grid.name} L={res.grid.L:g} h={res.grid.h:g} unknowns={res.n_unknowns}",
        f"solver   {r.status}: residual={r.residual:.2e} iterations={r.iterations} "
        f"({r.solver}) continuation steps={r.continuation_steps} LU factorisations={r.factorizations} "
        f"time={res.wall_time_s:.2f}s",
    ]
    if res.converged:
        o = res.observables
        lines.append(f"result   H_min={o.H_min:.6g} at (X, Y)=({o.X_min:g}, {o.Y_min:g})  "
                     f"F_D={o.F_D:.6g}  F_L={o.F_L:.6g}  Q={o.Q:.6g}")
        lines += [f"warning  {w}" for w in res.warnings]
    return "\n".join(lines)


def _state(args):
    from .params import State
    return State(lam=args.lam, kappa=args.kappa, Cr=args.Cr, Lr=args.Lr, R_over_h0=args.R_over_h0)


def _solve(args) -> int:
    from . import driver

    logging.getLogger().setLevel(logging.WARNING)   # ffcx's compiler chatter
    state = _state(args)
    solver, pore = _solver_options(args), _pore_options(args, args.darcy)
    grid = driver.resolve_grid(args.preset, state)
    res = driver.solve(state, grid, solver, pore)
    print(_summary(res))
    if not res.converged:
        r = res.report
        hint = (f"; last converged lam={r.lam_reached:g}" if r.lam_reached else "")
        if r.lam_critical is not None:
            hint += f"; estimated lam_c={r.lam_critical:.6g}"
        hint += _STATUS_HINTS.get(r.status, "")
        written = ""
        if args.out and res.last_converged is not None:
            d = Path(args.out) / "last_converged"
            res.last_converged.save(d)
            written = f"; last converged state written to {d}"
        print(f"fem-slip: not converged ({r.status}{hint}); no result written{written}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    if args.out:
        out = Path(args.out)
        written = res.save(out)
        if args.vtk:
            written.append(res.write_vtk(out))
            if state.permeable and pore.engine == "fem":
                from .io.files import write_pore_xdmf
                dmap = driver.CACHE.pore_map(grid, pore)
                written.append(write_pore_xdmf(out / "pore.xdmf", dmap.pore_pressure(res.P)))
        print("wrote    " + ", ".join(str(w) for w in written))
    return EXIT_OK


_STATUS_HINTS = {
    "stick": " (the gap closes like (lam - lam_c)^1/2: the particle sticks)",
    "fold": " (a turning point of the solution branch)",
    "under_resolved": (" (the gap closes at a neutral wall: the film grid cannot resolve the outlet"
                       " constriction; --preset auto picks one that can)"),
    "diverged": " (picard: lower --picard-omega)",
    "stagnated": " (picard: the iteration oscillates; lower --picard-omega)",
}


def _pore_options(args, engine):
    from .options import PoreFlowOptions
    return PoreFlowOptions(engine=engine, geometry=args.geometry, degree=args.degree, far_bc=args.far_bc)


def _compare(args) -> int:
    from . import driver
    from .io.files import load_fields

    logging.getLogger().setLevel(logging.WARNING)
    state = _state(args)
    if not state.permeable:
        raise ValueError(f"kappa={args.kappa!r} is out of range; valid range for compare-bem: kappa > 0")
    grid = driver.resolve_grid(args.preset, state)
    solver = _solver_options(args, picard=False)
    solve = lambda engine: driver.solve(state, grid, solver, _pore_options(args, engine))
    fem_res = solve("fem")
    print(_summary(fem_res))
    if args.bem_file:
        ref, label = load_fields(args.bem_file), args.bem_file
    else:
        bem_res = solve("bem")
        print(_summary(bem_res))
        ref, label = ({**bem_res.full_fields(), **bem_res.observable_dict()} if bem_res.converged else None), "built-in BEM"
    if not fem_res.converged or ref is None:
        print("fem-slip: a state did not converge; no comparison", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    from .io.compare import differences, markdown
    mine = {**fem_res.full_fields(), **fem_res.observable_dict()}
    print(f"\nFEM vs {label} (relative differences)")
    print(markdown(differences(mine, ref), label="reference"))
    return EXIT_OK


def _sweep(args) -> int:
    from .workflows import sweep as sw
    logging.getLogger().setLevel(logging.WARNING)
    if args.batch is None and (args.kappa is None or args.Cr is None):
        raise ValueError("sweep needs --kappa and --Cr (or --batch FILE)")
    kappa = 0.0 if args.kappa is None else args.kappa
    Cr = 0.0 if args.Cr is None else args.Cr
    spec = sw.SweepSpec(kappa=kappa, Cr=Cr, Lr=args.Lr, R_over_h0=args.R_over_h0, lam_max=args.lam_max,
                        lam_min=args.lam_min, n=args.n, preset=args.preset, darcy=args.darcy, tol=args.tol)
    if args.batch:
        docs = sw.run_batch(sw.read_pairs(args.batch), spec, args.out, progress=not args.no_progress)
        if docs is not None:
            print(f"batch    {len(docs)} sweeps → {Path(args.out) / 'batch.csv'}")
        return EXIT_OK
    doc = sw.run_distributed(spec, args.out, progress=not args.no_progress)
    if doc is None:                     # an MPI rank other than 0
        return EXIT_OK
    print(_sweep_summary(doc))
    if args.figures:
        from .workflows.figures import sweep_figures
        print("wrote    " + ", ".join(str(p) for p in sweep_figures([doc], Path(args.out))))
    return EXIT_OK


def _sweep_summary(doc) -> str:
    a = doc["args"]
    conv = [r for r in doc["rows"] if r["status"] == "converged"]
    lines = [f"sweep    kappa={a['kappa']:g} Cr={a['Cr']:g} λ {a['lam_max']:g} → {a['lam_min']:g} "
             f"({a['n']} values, preset {a['preset']}): {doc['status']}, {len(conv)} converged states",
             f"         last converged λ={doc['lam_last_converged']}"]
    for name, fit in doc["fits"].items():
        ps = ", ".join(f"{k}={v:.5g} ± {fit['errors'][k]:.1e}" for k, v in fit["params"].items())
        lines.append(f"fit      {name}: {ps}  ({fit['n_points']} points)")
    return "\n".join(lines)


def _critical(args) -> int:
    from .workflows.critical import CriticalSpec, critical_repulsion
    logging.getLogger().setLevel(logging.WARNING)
    spec = CriticalSpec.of(args.kappa, bisections=args.bisections, Lr=args.Lr, R_over_h0=args.R_over_h0,
                           lam_max=args.lam_max, lam_min=args.lam_min, n=args.n, preset=args.preset,
                           darcy=args.darcy)
    critical_repulsion(spec, args.out)
    print(f"wrote    {Path(args.out) / 'critical.json'}")
    return EXIT_OK


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "solve":
            return _solve(args)
        if args.command == "compare-bem":
            return _compare(args)
        if args.command == "sweep":
            return _sweep(args)
        if args.command == "critical":
            return _critical(args)
    except RuntimeError as e:                        # a workflow that found no answer
        print(f"fem-slip: {e}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    except (ValueError, OSError, KeyError) as e:    # ParameterError is a ValueError
        print(f"fem-slip: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
