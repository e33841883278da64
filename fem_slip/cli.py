"""Command line: ``fem-slip solve --lam L --kappa K --Cr C [...]``.

Exit codes: 0 converged (result files written), 3 not converged (nothing that
looks like a result is written), 2 invalid input (one-line message)."""
from __future__ import annotations

import argparse
import itertools
import functools
import logging
import sys
from pathlib import Path

from .params import ParameterError

EXIT_OK, EXIT_INPUT, EXIT_NOT_CONVERGED = 0, 2, 3


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        # argparse's own errors: one line, exit 2
        sys.stderr.write(f"fem-slip: error: {message}\n")
        sys.exit(EXIT_INPUT)


class _Help(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults after every help string (not for required options); the examples epilog as written."""

    def _get_help_string(self, action):
        if action.required or action.default is None:
            return action.help
        return super()._get_help_string(action)


def _sub(sub, name, help, example):
    return sub.add_parser(name, help=help, description=help, formatter_class=_Help,
                          epilog=f"example:\n  {example}")


# -- option groups: each option declared once, here, and added to the commands it acts in --

def _state_args(p, lam=False, kappa=0.0, Cr=0.0, kappa_range="0 <= kappa <= 1", note=""):
    """The state: --lam (with `lam`), --kappa, --Cr (unless `Cr` is False),
    --Lr, --R-over-h0, each with its range. `kappa`, `Cr`: defaults ("required":
    a required option); `note` ends --kappa's and --Cr's help."""
    if lam:
        p.add_argument("--lam", type=float, required=True,
                       help="flow strength λ = 6ηUR/(G_p h0²); range 0 < lam <= 100 (study range 1e-4 … 2)")
    p.add_argument("--kappa", type=float, required=kappa == "required", default=None if kappa == "required" else kappa,
                   help=f"permeability κ̄ = κ/h0²; range {kappa_range}{note}")
    if Cr is not False:
        p.add_argument("--Cr", type=float, default=Cr, help="repulsion strength C_r = c_r R^1/2/(G_p h0^1/2); "
                       f"range 0 <= Cr <= 1e4 (0: neutral wall){note}")
    p.add_argument("--Lr", type=float, default=0.1, help="repulsion length L_r = l_r/h0; range 1e-3 <= Lr <= 10"
                   + (" (acts with --Cr > 0 only)" if Cr is not False else ""))
    p.add_argument("--R-over-h0", type=float, default=10.0, help="size ratio R/h0; range 1 < R/h0 <= 1e6")


def _lam_range_args(p, of, lam_min, top="lam-max", top_default=2.0, n=None):
    """The λ range a workflow walks: --lam-max (or --lam-start) down to --lam-min, and --n values."""
    p.add_argument(f"--{top}", type=float, default=top_default, help=f"strongest λ, where {of} starts; > lam-min")
    p.add_argument("--lam-min", type=float, default=lam_min, help=f"weakest λ, where {of} ends; > 0")
    if n is not None:
        p.add_argument("--n", type=int, default=n, help=f"number of λ values of {of}, log-spaced (>= 2)")


def _grid_args(p, default="default", tol=True, permeable=False):
    """--preset (`permeable`: the command's particle has kappa > 0) and --tol."""
    p.add_argument("--preset", default=default,
                   help=("film grid: coarse, default, fine (meshes/film_presets.toml)" if permeable else
                         "film grid: coarse, default, fine, xfine, weak (meshes/film_presets.toml; xfine and weak: "
                         "kappa = 0 only)") + " or auto (the preset default, refined for a neutral-wall weak flow "
                        "it cannot resolve)")
    if tol:
        p.add_argument("--tol", type=float, default=1e-8,
                       help="convergence: max norm of the scaled full-system residual; range 0 < tol < 1")


# the pore flow of a permeable particle (kappa > 0): each command takes the options it uses
PORE_ARGS = {
    "--darcy": dict(choices=["fem", "bem", "halfspace"], default="fem",
                    help="pore-flow engine (kappa > 0): 3D FEM on a gmsh cap (solve/stick-point --accuracy: a "
                         "cap refined with the film), half-space BEM (presets only), or the half-space 1/r map "
                         "(no 3D mesh); with solve/stick-point --accuracy the default is halfspace"),
    "--geometry": dict(choices=["halfspace", "sphere"], default="halfspace",
                       help="fem: the cap is a half ball of the half-space, or the particle itself"),
    "--degree": dict(type=int, choices=[1, 2], default=1, help="fem: Lagrange degree of the pore pressure"),
    "--far-bc": dict(choices=["robin", "dirichlet"], default="robin",
                     help="fem, half ball: far-boundary condition (robin: monopole decay; dirichlet: p = 0)"),
}


PORE_OPTIONS = tuple(flag[2:].replace("-", "_") for flag in PORE_ARGS)       # their dests


def _pore_args(p, *flags, **helps):
    """The pore-flow options `flags` (all by default); `helps`: a command's own help texts by dest."""
    for flag in flags or PORE_ARGS:
        dest = flag[2:].replace("-", "_")
        p.add_argument(flag, **{**PORE_ARGS[flag], **({"help": helps[dest]} if dest in helps else {})})


def _accuracy_args(p, of, how):
    """--accuracy REL: one meaning in every command, the relative error asked of its answer."""
    p.add_argument("--accuracy", type=float, default=None, metavar="REL",
                   help=f"the relative error asked of {of}, 0 < REL < 1: {how}")


def _solver_args(p, picard=True):
    p.add_argument("--max-iterations", type=int, default=40, help="Newton iterations of each solve: each "
                   "grid-sequencing level and each continuation step gets this many, and the report counts them "
                   "all (>= 1)" + (f"; with --solver picard the fixed-point iterations (there {PICARD_ITERATIONS} "
                                   "unless given)" if picard else ""))
    if not picard:
        return
    p.add_argument("--solver", choices=["newton", "picard"], default="newton",
                   help="newton (Newton-GMRES + continuation) or picard (the published fixed-point baseline)")
    p.add_argument("--picard-omega", type=float, default=0.1,
                   help="--solver picard only: under-relaxation factor of U_Z, 0 < omega <= 1")
    p.add_argument("--picard-rule", choices=["residual", "published"], default="residual",
                   help="--solver picard only: stopping rule, full-system residual <= --tol, or the published "
                        "pressure-change/forces rule (no --tol)")


def _out_args(p, writes, required=True, vtk=None, exit3=None, resumable=False):
    """--out DIR (refused before any work if it cannot be written; what another run left there
    moves to DIR/previous/; `resumable`: a rerun resumes) and, with `vtk`, --vtk."""
    p.add_argument("--out", required=required, default=None, metavar="DIR",
                   help=f"output directory ({writes}); refused before any work if it cannot be written; "
                        + ("rerun with the same options to resume; another command's files there"
                           if resumable else "an earlier run's files there") + " move to DIR/previous/"
                        + (f"; exit 3 when {exit3}" if exit3 else ""))
    if vtk:
        p.add_argument("--vtk", action="store_true", help=f"also write {vtk}")


def _limit_args(p, max_time=None):
    """--max-memory and --max-time: limits.configure (solve: SolverOptions.max_time)."""
    p.add_argument("--max-memory", type=float, default=None, metavar="GB",
                   help="memory limit [GB] (> 0; default: the memory available at start minus 10 %% or 0.5 GB): "
                        "a refined level or dense pore-flow map projected (from its node count) to exceed it is "
                        "not built — the run ends with status memory_limit (exit 3), its last converged level "
                        "in DIR/last_converged/; a preset whose map cannot fit is refused before any work")
    p.add_argument("--max-time", type=float, default=max_time,
                   help=f"time budget of the run [s] (> 0{'; default: none' if max_time is None else ''}): past it "
                        "the run ends with status time_limit (exit 3)"
                        + (" and its last converged state" if max_time else ""))


def _jobs_arg(p, what):
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help=f"{what} (>= 1; default: the cores; under mpirun the ranks)")


def _progress_args(p):
    p.add_argument("--quiet", action="store_true", help="no progress line on stderr (DIR/progress.jsonl, one "
                   "JSON object per stage with stage and elapsed_s, is still written with --out)")


def _parser():
    from . import __version__
    p = _Parser(prog="fem-slip", formatter_class=_Help,
                description="Soft lubrication of permeable particles near repulsive walls (finite elements).",
                epilog="example:\n  fem-slip solve --lam 0.01 --Cr 2 --out out/state --vtk --png")
    p.add_argument("--version", action="version", version=f"fem-slip {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = _sub(sub, "solve", "one steady state (λ, κ̄, C_r): fields, observables, solver report",
             "fem-slip solve --lam 0.01 --kappa 2.07e-4 --Cr 1 --preset default --out out/x --vtk --png")
    _state_args(s, lam=True, kappa_range="0 <= kappa <= 1 (0: impermeable, no pore-flow work)")
    _grid_args(s, default="auto")
    _accuracy_args(s, "H_min, F_D, F_L and Q", "the film grid is refined locally (quadtree over the default "
                   "preset) until their estimated error is <= REL; not with --preset or --solver picard "
                   "(kappa > 0: pore flow by --darcy halfspace, the default, or fem on caps refined with the film)")
    _solver_args(s)
    s.add_argument("--precond", choices=("auto", "near", "cycle"), default="auto",
                   help="Newton's preconditioner on refined films (with --accuracy): near (the near-field incomplete LU), "
                        "cycle (Cr = 0: multilevel on the film's coarser quadtrees; GMRES iterations independent "
                        "of the depth away from contact, ~3x the work per iteration), or auto (cycle with "
                        "--darcy fem, else near)")
    _pore_args(s)
    _out_args(s, "result.json, fields.npz", required=False,
              vtk="film.vtu (and pore.vtu for the FEM pore flow); needs --out")
    s.add_argument("--xdmf", action="store_true", help="also write film.xdmf (+ .h5) through dolfinx; needs --out")
    s.add_argument("--png", action="store_true", help="also render film_fields.png, surface.png (and pore.png) "
                   "off-screen with pyvista; needs --out")
    _si_args(s, "lam, kappa, Cr, Lr, R/h0 from eta, U, R, h0, E/nu or G_p, kappa, c_r, l_r; result.json gets si")
    _limit_args(s, max_time=600.0)
    _progress_args(s)

    c = _sub(sub, "compare-bem", "the same state with the FEM and BEM pore-flow engines, or FEM against a file",
             "fem-slip compare-bem --lam 0.1 --kappa 2.07e-4 --preset coarse --bem-file ref.vtu")
    _state_args(c, lam=True, kappa="required", kappa_range="0 < kappa <= 1")
    _grid_args(c)
    _solver_args(c, picard=False)
    c.add_argument("--bem-file", default=None,
                   help="compare against this reference instead of the built-in BEM: fields.npz, any meshio "
                        "format (VTU/VTK/XDMF, point data P and/or V at points with Z = 0) or CSV with header "
                        "X,Y,P[,V]; X, Y in r0, P in P_c, V in V_c; it must cover the film domain")
    _pore_args(c, "--geometry", "--degree", "--far-bc")
    _out_args(c, "fem/ and (built-in BEM) bem/: result.json, fields.npz of each engine; comparison.json",
              required=False)

    w = _sub(sub, "sweep", "walk λ from strong to weak flow (continuation), stop at sticking, fit",
             "fem-slip sweep --kappa 2.07e-3 --Cr 0 --lam-max 2 --lam-min 1e-2 --n 12 --preset coarse --out out/sw")
    _state_args(w, kappa=None, Cr=None, note=" (required, unless --batch: not with it)")
    w.add_argument("--batch", default=None,
                   help="file of 'kappa, Cr' lines: one sweep per pair (under MPI the pairs go over the ranks)")
    _lam_range_args(w, "the sweep", lam_min=1e-4, n=20)
    _grid_args(w)
    _pore_args(w, "--darcy")
    _out_args(w, "sweep.csv, sweep.json, state-<k>.npz", resumable=True, exit3="the sweep stops short of lam-min without sticking",
              vtk="vtk/film-<k>-lam=<λ>.vtu for every converged state and sweep.pvd (ParaView time "
              "series); serial or with --batch")
    w.add_argument("--figures", action="store_true", help="also write H_min(λ), F_D(λ) figures (PNG + CSV; "
                   "all pairs in one with --batch)")
    w.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    _jobs_arg(w, "with --batch: sweeps at once, each in its own process")
    _si_args(w, "kappa, Cr, Lr, R/h0 (U optional: its λ is printed); not with --batch")

    k = _sub(sub, "critical", "critical repulsion C_r*(κ̄): estimate by the published route, check by sweeps",
             "fem-slip critical --kappa 2.07e-3 --preset coarse --darcy bem --out out/crit")
    _state_args(k, kappa="required", Cr=False, kappa_range="0 < kappa <= 1")
    _lam_range_args(k, "every sweep", lam_min=1e-3, n=16)
    _grid_args(k, default="coarse", tol=False, permeable=True)
    _pore_args(k, "--darcy", "--degree", "--geometry",
               darcy="pore-flow engine of the sweeps and branch ends (kappa > 0): 3D FEM on a gmsh cap, the "
               "half-space BEM (presets only) or halfspace, the 1/r map. With --accuracy the refined branch ends "
               "take fem (caps refined with the film) or else the half-space map (for halfspace; for bem, whose "
               "formulation it is; without --darcy, when the sweeps run fem)")
    k.add_argument("--bisections", type=int, default=3, help="bisections of the C_r* brackets (>= 0)")
    _accuracy_args(k, "each branch end's λ_s", "the branch ends on refined films (stick-point --accuracy REL, "
                   "pore flow: see --darcy) instead of the preset: about bisections + 4 branch ends of ~45 s × "
                   "sqrt(0.02/REL) each (2–3 min at 0.02 on two cores), the estimate printed before the run")
    k.add_argument("--no-check-sweeps", action="store_true",
                   help="skip the (slow) check of C_r* by full sweeps: branch ends and the published route only")
    _jobs_arg(k, "C_r values at once, each in its own process: each round of a bracket evaluates N points of "
              "the serial bisection's next steps (the same critical.json for every N), the sweeps of step 1 go N "
              "at a time")
    _out_args(k, "critical.json and every sweep", resumable=True)
    _si_args(k, "kappa, Lr, R/h0 (c_r optional: whether it keeps the particle slipping; U not needed); "
             "critical.json gets si.c_r_star [Pa]")
    _limit_args(k)
    _progress_args(k)

    t = _sub(sub, "stick-point", "the sticking point λ_s as the end of the solution branch (pseudo-arclength: "
             "fold, contact or slips), on successive resolution levels",
             "fem-slip stick-point --kappa 2.07e-3 --accuracy 0.005 --out out/stick")
    _state_args(t, kappa="required", kappa_range="0 <= kappa <= 1 (0: slips, nothing computed)")
    _lam_range_args(t, "the branch", lam_min=1e-3, top="lam-start", top_default=1.0)
    t.add_argument("--levels", default=None,
                   help="resolution levels, coarsest first (film presets, each with its cap preset); the "
                        "error estimate of λ_s is the difference of the last two (default: coarse,default); "
                        "with --accuracy (then at least two levels): stop once two successive levels agree to it")
    _accuracy_args(t, "λ_s", "the films are refined until its estimated error is <= REL·λ_s — quadtrees "
                   "refined on the approach to sticking (pore flow by --darcy halfspace, the default, or fem), "
                   "or with --levels the presets given, until two successive levels agree to REL; stick.json "
                   "says whether it was reached")
    _pore_args(t, "--darcy", "--degree", "--geometry")
    _out_args(t, "stick.json, branch.csv, stick.png",
              exit3="the branch cannot be traced or --accuracy is not reached")
    _si_args(t, "kappa, Cr, Lr, R/h0 (U optional: whether it sticks at U); stick.json gets si.U_s [m/s]")
    _limit_args(t)
    _progress_args(t)

    f = _sub(sub, "phase-diagram", "the slip–stick phase boundary λ_s(C_r) from a neutral wall up to C_r*, "
             "where sticking ends, one curve per kappa", "fem-slip phase-diagram --kappa 2.07e-4,2.07e-3 --out out/phase")
    f.add_argument("--kappa", default=None, metavar="K[,K2,...]",
                   help="permeabilities κ̄ = κ/h0², comma-separated, each 0 < kappa <= 1 (required unless --si)")
    f.add_argument("--Lr", type=float, default=0.1, help="repulsion length L_r = l_r/h0; range 1e-3 <= Lr <= 10")
    f.add_argument("--R-over-h0", type=float, default=10.0, help="size ratio R/h0; range 1 < R/h0 <= 1e6")
    _accuracy_args(f, "each λ_s", "refined films (stick-point --accuracy REL, pore flow by --darcy halfspace or "
                   "fem); without it the default preset, its estimate the difference from coarse (biased high)")
    _pore_args(f, "--darcy", "--degree", "--geometry")
    f.add_argument("--bisections", type=int, default=3, help="bisections of the C_r* bracket (>= 0)")
    _out_args(f, "phase.csv (kappa, Cr, lambda_s, lambda_s_error, status), phase.json, phase.png")
    _si_args(f, "kappa, Lr, R/h0 (U and c_r not needed); phase.csv gets c_r [Pa] and U_s [m/s], phase.png SI axes")
    _limit_args(f)
    _progress_args(f)

    u = _sub(sub, "scales", "a physical case (CASE.toml, SI) as the dimensionless state and the units of the "
             "results", "fem-slip scales microgel.toml")
    u.add_argument("case", metavar="CASE.toml", help="top-level keys, SI: eta [Pa s], U [m/s], R [m], h0 [m], "
                   "E [Pa] and nu (default 0.5) or G_p [Pa], kappa [m²], c_r [Pa], l_r [m]; U and c_r optional "
                   "here")

    h = _sub(sub, "cache", "show or empty the on-disk cache (gmsh cap meshes, pore-flow maps)",
             "fem-slip cache info")
    h.add_argument("action", choices=["info", "clear"],
                   help="info: where it is, what it holds and its bound (FEM_SLIP_CACHE_MAX_GB, default 10 GB: "
                   "the least recently used entries go first); clear: empty it")
    return p


# --si CASE.toml: which keys of the case a command can do without (it computes
# them), and which dimensionless options the case sets (given beside it: refused)
SI_COMMANDS = {"solve": ((), ("lam", "kappa", "Cr", "Lr", "R_over_h0")),
               "sweep": (("U",), ("kappa", "Cr", "Lr", "R_over_h0", "batch")),
               "stick-point": (("U",), ("kappa", "Cr", "Lr", "R_over_h0")),
               "critical": (("U", "c_r"), ("kappa", "Lr", "R_over_h0")),
               "phase-diagram": (("U", "c_r"), ("kappa", "Lr", "R_over_h0"))}


def _si_args(p, sets):
    """--si CASE.toml; the options it replaces become optional (`_apply_si`: one of the two is needed)."""
    p.add_argument("--si", metavar="CASE.toml", default=None,
                   help="the state in physical units: a TOML file, top-level keys in SI: eta [Pa s], U [m/s], "
                        "R [m], h0 [m], E [Pa] and nu (default 0.5) or G_p [Pa], kappa [m²], c_r [Pa], l_r [m] "
                        f"(when c_r > 0); sets {sets}; outputs in SI beside the dimensionless ones "
                        "(fem-slip scales CASE.toml shows the conversion)")
    for a in p._actions:
        if a.dest in ("lam", "kappa") and a.required:
            a.required = False
            a.help += " (required unless --si)"


def _apply_si(args):
    """Set the dimensionless options from --si CASE.toml (refused before any work: missing/unknown
    key, a value out of range, a dimensionless option beside it); without --si, check that the
    options _si_args made optional are there."""
    path = getattr(args, "si", None)
    optional, sets = SI_COMMANDS[args.command]
    if path is None:
        args._case = None
        # the options _si_args made optional (sweep's --kappa/--Cr have their own rule: or --batch)
        for name in {"solve": ("lam",), "stick-point": ("kappa",), "critical": ("kappa",),
                     "phase-diagram": ("kappa",)}.get(args.command, ()):
            if getattr(args, name) is None:
                _refuse(_option(name), "is required; valid: " + ("0 < lam <= 100" if name == "lam" else
                        "0 <= kappa <= 1") + ", or --si CASE.toml")
        return
    from .params import read_case
    case = read_case(path, optional=optional, name=path, repulsion=args.command in ("critical", "phase-diagram"))
    groups = case.groups()
    for name in sets:                                # a refusal ends the run: nothing set is used
        if name in _given(args):
            what = (f"sets {name} = {groups[name]:.6g}" if name in groups else "gives one state")
            _refuse(_option(name), f"conflicts with --si {path}, which {what}; give one or the other")
        if name in groups:
            setattr(args, name, groups[name])
    if args.command == "sweep" and args.Cr is None:
        args.Cr = 0.0
    if case.U is not None and args.command == "sweep":
        print(f"case     U = {case.U:g} m/s is lam = {groups['lam']:.6g} (the sweep covers "
              f"{args.lam_max:g} … {args.lam_min:g}, U = {case.U_of(args.lam_max):.4g} … "
              f"{case.U_of(args.lam_min):.4g} m/s)")
    elif case.U is not None and args.command == "critical":
        print(f"note     U of {path} does not enter C_r* (the repulsion that keeps every speed slipping)",
              file=sys.stderr)
    args._case = case


def _si_line(si: dict) -> str:
    return (f"si       H_min={si['H_min']:.4g} m  F_D={si['F_D']:.4g} N  F_L={si['F_L']:.4g} N  "
            f"Q={si['Q']:.4g} m³/s")


def _add_si(args, doc, name, si_of):
    """--si: the answer in SI (``si_of(case, doc)``: si block, summary line) into DIR/`name`."""
    if args._case is None:
        return
    from .storage import atomic_write, json_text
    doc["si"], line = si_of(args._case, doc)
    atomic_write(Path(args.out) / name, json_text(doc))
    print(f"si       {line}")


def _si_stick(case, doc):
    """stick-point --si: the sticking speed U_s [m/s]."""
    lam, err = doc["lambda_s"], doc["lambda_s_error"]
    si = {"U_s": None if lam is None else case.U_of(lam), "U_s_error": None if err is None else case.U_of(err),
          "inputs": case.as_dict()}
    line = "it slips at every speed down to the branch's end" if lam is None else (
        f"U_s = {si['U_s']:.4g} m/s" + ("" if err is None else f" ± {si['U_s_error']:.2g}")
        + ": it sticks below this speed")
    if case.U is not None and lam is not None:
        si["sticks_at_U"] = bool(case.U < si["U_s"])
        line += f"; at U = {case.U:.4g} m/s it {'sticks' if si['sticks_at_U'] else 'slips'}"
    return si, line


def _si_critical(case, r):
    """critical --si: the critical repulsion c_r* [Pa]."""
    b = r["branches"]
    si = {"c_r_star": case.c_r_of(b["Cr_star"]), "c_r_star_error": case.c_r_of(b["Cr_star_error"]),
          "inputs": case.as_dict()}
    line = (f"c_r* = {si['c_r_star']:.4g} ± {si['c_r_star_error']:.2g} Pa (at l_r = {case.Lr * case.h0:.3g} m): "
            "a weaker repulsion lets the particle stick at low speed")
    if case.c_r is not None:
        si["keeps_slipping"] = bool(case.c_r > si["c_r_star"])
        line += f"; c_r = {case.c_r:.4g} Pa {'keeps it slipping' if si['keeps_slipping'] else 'does not'}"
    return si, line


def _scales(args) -> int:
    """fem-slip scales CASE.toml: the dimensionless state and the units."""
    from .params import SCALE_UNITS, read_case
    case = read_case(args.case, optional=("U", "c_r"), name=args.case)
    g = case.groups()
    names = {"lam": "λ = 6ηUR/(G_p h0²)", "kappa": "κ̄ = κ/h0²", "Cr": "C_r = c_r R^1/2/(G_p h0^1/2)",
             "Lr": "L_r = l_r/h0", "R_over_h0": "R/h0"}
    print(f"case     {args.case}: G_p = π E/(1 − ν²) = {case.Gp:.6g} Pa")
    for k in ("lam", "kappa", "Cr", "Lr", "R_over_h0"):
        v = g.get(k)
        print(f"state    {names[k]:<28} " + (f"{v:.6g}" if v is not None else
              {"lam": "– (no U: solve needs it; stick-point gives U_s)",
               "Cr": "– (no c_r: critical gives c_r*)", "Lr": "– (no repulsion)"}[k]))
    s = case.scales()
    what = {"r0": "in-plane length √(R h0)", "h0": "gap, deflection", "elastic_pressure":
            "P_r, C_r, film load λP: G_p (h0/R)^1/2", "P_c": "film pressure 6ηU R^1/2/h0^3/2",
            "V_c": "pore inflow U h0^1/2/(2 R^1/2)", "F": "drag, lift 6ηRU", "Q": "net inflow V_c r0²"}
    for k in ("r0", "h0", "elastic_pressure", "P_c", "V_c", "F", "Q"):
        val = f"{s[k]:.6g} {SCALE_UNITS[k]}" if k in s else "– (needs U)"
        print(f"scale    {k:<17} {val:<18} {what[k]}")
    if case.U is None:
        print(f"speed    λ = 1 is U = {case.U_of(1.0):.6g} m/s (U = λ · G_p h0²/(6ηR))")
    return EXIT_OK


def _configure_run(args):
    """Limits and progress of solve / stick-point / critical, before any work."""
    from . import limits, progress
    mem = getattr(args, "max_memory", None)
    if mem is not None and not (mem > 0 and mem < 1e5):
        _refuse("--max-memory", f"{mem!r} is out of range; valid range: 0 < GB < 1e5")
    budget = getattr(args, "max_time", None) if args.command != "solve" else None
    if budget is not None and not budget > 0:
        _refuse("--max-time", f"{budget!r} is out of range; valid range: > 0 s")
    limits.configure(mem if mem is not None else limits.default_limit_gb(), budget)
    progress.activate(getattr(args, "out", None), quiet=args.quiet)


PICARD_ITERATIONS = 20000      # the fixed point's iteration limit unless --max-iterations is given


def _solver_options(args, picard=True):
    """SolverOptions from the flags (validated there: a bad value → exit 2).
    --max-iterations bounds whichever solver runs: Newton's iterations per
    step, or the fixed point's iterations (PICARD_ITERATIONS unless given)."""
    from .options import SolverOptions
    extra = _fields(args, "solver", "picard_omega", "picard_rule") if picard else {}
    if picard and args.solver == "picard":
        extra["picard_max_iterations"] = (args.max_iterations if "max_iterations" in _given(args)
                                          else PICARD_ITERATIONS)
    if getattr(args, "precond", "auto") != "auto":
        extra["precond"] = args.precond
    return SolverOptions(tol=args.tol, max_iterations=args.max_iterations,
                         max_time=getattr(args, "max_time", None), **extra)


def _nonempty_out(out):
    if out is not None and not str(out).strip():
        _refuse("--out", f"{out!r} is empty; give a directory (created if missing)")


def _writable(out):
    """Refuse an unwritable output directory before any work (creating it: after every other check)."""
    _nonempty_out(out)
    if out is None:
        return
    out = Path(out)
    if out.exists() and not out.is_dir():
        _refuse("--out", f"{str(out)!r} is a file, not a directory; give a directory (created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
        import tempfile
        with tempfile.NamedTemporaryFile(dir=out):
            pass
    except OSError as e:
        _refuse("--out", f"{str(out)!r} cannot be written ({e.strerror or e})")


def _summary(res) -> str:
    s, r = res.state, res.report
    lam = s.lam if res.sticking is None else res.sticking["lam_requested"]
    lines = [
        f"state    lam={lam:g} kappa={s.kappa:g} Cr={s.Cr:g} Lr={s.Lr:g} R/h0={s.R_over_h0:g}",
        (f"grid     quadtree over default: {res.mesh['nodes']} nodes, h={res.mesh['h_min']:g}…"
         f"{res.mesh['h_max']:g}, {res.mesh['levels']} levels, unknowns={res.n_unknowns}" if res.refined else
         f"grid     preset={res.grid.name} L={res.grid.L:g} h={res.grid.h:g} unknowns={res.n_unknowns}"),
        (f"solver   {r.status}: residual={r.residual:.2e} iterations={r.iterations} "
         f"({r.solver}) continuation steps={r.continuation_steps} LU factorisations={r.factorizations} "
         f"time={res.wall_time_s:.2f}s" if res.sticking is None else
         f"solver   sticks: the branch end's residual={r.residual:.2e}; the stick workflow "
         f"{'read from the stick store' if res.sticking['from_store'] else 'computed'}, time={res.wall_time_s:.2f}s"),
    ]
    if res.sticking is not None:
        st, o = res.sticking, res.observables
        levels = ("" if res.refined else f" (presets {', '.join(st['spec']['levels'])}: the last one's, biased high; "
                  "--accuracy gives the refined value)")
        lines.append(f"sticks   lambda_s = {_pm(st['lambda_s'], st['lambda_s_error'])}{levels} ({st['branch_end']}"
                     f"{', from the stick store' if st['from_store'] else ''}; {st['levels']} levels"
                     + ("" if st["accuracy_requested"] is None else
                        f", accuracy {st['accuracy_requested']:g} {'reached' if st['accuracy_reached'] else 'NOT reached'}")
                     + ")")
        lines.append(f"branch   end at lam={res.state.lam:.6g}: H_min={o.H_min:.6g} at (X, Y)=({o.X_min:g}, {o.Y_min:g})"
                     f"  F_D={o.F_D:.6g}  F_L={o.F_L:.6g}  Q={o.Q:.6g}")
        lines += [f"warning  {w}" for w in res.warnings]
    shown = res if res.converged else res.last_converged
    if shown is not None and res.sticking is None:
        o = shown.observables
        label = "result  " if shown is res else f"kept     (last converged, lam={shown.state.lam:g}) "
        lines.append(f"{label} H_min={o.H_min:.6g} at (X, Y)=({o.X_min:g}, {o.Y_min:g})  "
                     f"F_D={o.F_D:.6g}  F_L={o.F_L:.6g}  Q={o.Q:.6g}")
        res = shown
        if res.error_estimate is not None:
            e = res.error_estimate
            lines.append(f"accuracy requested {res.accuracy['requested']:g}, reached={res.accuracy['reached']}: "
                         f"estimated relative error H_min {e['H_min']:.2g}, F_D {e['F_D']:.2g}, "
                         f"F_L {e['F_L']:.2g}, Q {e['Q']:.2g} ({len(res.accuracy['levels'])} levels)")
            pcs = [L.get("precond") or "none" for L in res.accuracy["levels"]]
            fb = sum(L.get("fallback_steps", 0) for L in res.accuracy["levels"])
            lines.append("precond  " + " → ".join(f"{p} ×{len(list(g))}" for p, g in itertools.groupby(pcs))
                         + " (levels, coarsest first; none: no Newton step)"
                         + (f"; {fb} Newton steps by the fallback" if fb else ""))
        lines += [f"warning  {w}" for w in res.warnings]
    return "\n".join(lines)


def _fields(args, *names) -> dict:
    """The options `names` (a spec's fields, named as the options' dests) as keyword arguments."""
    return {name: getattr(args, name) for name in names}


def _state(args):
    from .params import State
    return State(**_fields(args, "lam", "kappa", "Cr", "Lr", "R_over_h0"))


# Every file `solve --out DIR` can write: an earlier run's copies move to
# DIR/previous/ before this run writes (or fails to), so DIR never mixes two runs.
SOLVE_FILES = ("result.json", "fields.npz", "film.vtu", "film.units.json", "film.xdmf", "film.h5",
               "pore.vtu", "pore.units.json", "pore.xdmf", "pore.h5", "film_fields.png", "surface.png",
               "pore.png", "last_converged")
# What the other commands write at the top of their --out (their resumable runs included).
OTHER_FILES = {
    "sweep": ("sweep.csv", "sweep.json", "state-*.npz", "segment*", "vtk", "sweep.pvd", "batch.csv",
              "kappa=*_Cr=*", "sweep_*.png", "sweep_*.csv", "regime_map*"),
    "stick-point": ("stick.json", "branch.csv", "stick.png"),
    "critical": ("critical.json", "plateau_Cr=*", "neutral_Cr=*", "check_Cr=*", "branch_Cr=*"),
}


def _outputs_of_others(command) -> tuple:
    """Every file another command writes into --out: never mixed with this one's (sweep and
    critical resume from their own files; stick-point rewrites its own)."""
    own = {"solve": SOLVE_FILES, "compare-bem": COMPARE_FILES}
    return tuple(f for name, files in {**own, **OTHER_FILES}.items() if name != command for f in files)


def _set_aside(out, names):
    """Move an earlier run's `names` in --out to --out/previous/, saying so."""
    from .storage import set_aside
    moved = set_aside(out, names) if out else None
    if moved:
        print(f"moved    {moved.removeprefix('moved ')}")


def _refuse(option, why):
    raise ParameterError(f"{option} {why}")


def _check_state_options(args, given):
    """Options of the state and its pore flow that would not act, refused by name."""
    if "Lr" in given and getattr(args, "Cr", None) == 0:
        _refuse("--Lr", "sets the repulsion length and has no effect at a neutral wall; valid: with --Cr > 0")
    for name in PORE_OPTIONS:
        if name in given and args.kappa == 0:
            _refuse(_option(name), "sets the pore flow of a permeable particle; valid: with --kappa > 0")
        if name in given and name != "darcy" and _engine(args) != "fem":
            default = ("" if "darcy" in given else " (critical --accuracy without --darcy: its refined branch ends "
                       "use the half-space map)" if args.command == "critical" else " (the default with --accuracy)")
            _refuse(_option(name), f"sets the 3D FEM pore flow; valid: with --darcy fem, not --darcy {_engine(args)}"
                    + default)
    if getattr(args, "geometry", None) == "sphere" and "far_bc" in given and args.far_bc != "dirichlet":
        _refuse("--far-bc", f"{args.far_bc} conflicts with --geometry sphere, whose far boundary (the upper "
                "hemisphere, facing the bulk fluid) is p = 0; valid: --far-bc dirichlet or --geometry halfspace")


def _engine(args) -> str:
    """The pore-flow engine a command uses: --darcy as typed, else halfspace on refined films
    (--accuracy without --levels), else the parser's default."""
    refined = getattr(args, "accuracy", None) is not None and getattr(args, "levels", None) is None
    if "darcy" not in _given(args) and refined:
        return "halfspace"
    return getattr(args, "darcy", "fem")


def _check_solve_options(args):
    """Every option of `solve` acts or is refused here, before any work."""
    given = _given(args)
    _check_state_options(args, given)
    if args.accuracy is not None:
        if "preset" in given:
            _refuse("--accuracy", "refines its own grids from the default preset; give --preset or --accuracy, "
                    "not both")
        if args.solver != "newton":
            _refuse("--accuracy", "needs --solver newton (it sequences its own grids)")
        if _engine(args) == "bem":
            _refuse("--darcy", "bem works on the uniform presets only; valid with --accuracy: --darcy fem (a cap "
                    "refined with the film) or --darcy halfspace (the 1/r map, the default)")
    if args.solver == "newton":
        for name in ("picard_omega", "picard_rule"):
            if name in given:
                _refuse(_option(name), "acts on the fixed point only; valid: with --solver picard")
    elif args.picard_rule == "published" and "tol" in given:
        _refuse("--tol", "has no effect with --picard-rule published (it stops on the pressure change or steady "
                "forces); valid: with --picard-rule residual")
    for flag in ("vtk", "xdmf", "png"):
        if getattr(args, flag) and args.out is None:
            _refuse(f"--{flag}", "writes files into --out DIR; valid: with --out DIR")
    _writable(args.out)


def _notes(args, state, grid) -> list[str]:
    """What the run does that the command line does not say: a changed default, an unresolving grid."""
    from .model.grid import lam_res
    given, out = _given(args), []
    accuracy = getattr(args, "accuracy", None)
    if (state.permeable and _engine(args) == "fem" and args.geometry == "sphere"
            and "far_bc" not in given):
        out.append("--geometry sphere: far condition dirichlet (p = 0 on the upper hemisphere), not robin")
    if accuracy is None and "preset" not in given and args.preset == "auto" and grid.name != "default":
        out.append(f"--preset auto (the default) refines default to {grid.name}, h={grid.h:.3g}: default cannot "
                   "resolve this neutral-wall weak flow")
    if (accuracy is None and "preset" in given and args.preset != "auto" and not state.permeable
            and not state.repulsive and state.lam < lam_res(grid.h)):
        out.append(f"--lam {state.lam:g} is below what --preset {args.preset} resolves at a neutral wall "
                   f"(lam_res ~ {lam_res(grid.h):.2g} for h={grid.h:.3g}): expect under_resolved; "
                   "--preset auto resolves it")
    return out


def _stick_progress(line):
    from . import progress
    progress.report("stick-point " + " ".join(line.split()))


def _hint(status, args) -> str:
    """What to try for a run that ended in `status`, naming options that act with its command."""
    if getattr(args, "accuracy", None) is not None:
        refined = {"time_limit": " (the --max-time budget ran out; raise it, or ask a coarser --accuracy)",
                   "accuracy_not_reached": " (the levels stopped short of the request: raise --max-time, or ask a "
                                           "coarser --accuracy)"}
        if status in refined:
            return refined[status]
    return _STATUS_HINTS.get(status, "")


def _solve(args) -> int:
    from . import driver, progress
    from .workflows import state as answer

    state = _state(args)
    _check_solve_options(args)                      # the CLI's own words first, then the options' checks
    solver, pore = _solver_options(args), _pore_options(args, _engine(args))
    if args.accuracy is not None:
        grid = None
        driver.check_accurate_request(state, grid, solver, args.accuracy, pore=pore)
    else:
        grid = driver.resolve_grid(args.preset, state)
    for note in _notes(args, state, grid):
        print(f"note     {note}", file=sys.stderr)
    res = answer.solve(state, grid, solver, pore, accuracy=args.accuracy, log=_stick_progress)
    progress.deactivate()
    print(_summary(res))
    if args._case is not None and res.converged:
        res.si = args._case.si_observables(res.H_min, res.F_D, res.F_L, res.Q)
        print(_si_line(res.si))
    elif args._case is not None and res.sticking is not None:
        # the sticking speed U_s ± its estimate [m/s]; no forces: the branch end's are at its own speed
        st, case = res.sticking, args._case
        err = None if st["lambda_s_error"] is None else case.U_of(st["lambda_s_error"])
        res.si = {"U_s": case.U_of(st["lambda_s"]), "U_s_error": err, "U_fields": case.U_of(st["lam_fields"]),
                  "scales": case.scales(), "inputs": case.as_dict()}
        print(f"si       U_s = {res.si['U_s']:.4g} m/s" + ("" if err is None else f" ± {err:.2g}")
              + f": at U = {case.U:.4g} m/s the particle sticks (it slides above U_s)")
    _set_aside(args.out, SOLVE_FILES + _outputs_of_others("solve"))
    if not res.answered:
        r = res.report
        hint = ((f"; last converged lam={r.lam_reached:g}" if r.lam_reached else "")
                + ("" if r.lam_critical is None else f"; estimated lam_c={r.lam_critical:.6g}")
                + _hint(r.status, args) + (f"; {r.message}" if r.message else ""))
        written = ""
        if args.out and res.last_converged is not None:
            d = Path(args.out) / "last_converged"
            res.last_converged.save(d)
            written = f"; last converged state written to {d}"
        print(f"fem-slip: not answered ({r.status}{hint}); no result written{written}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    if res.sticking is not None:
        st = res.sticking
        print(f"fem-slip: the particle sticks at lam={state.lam:g}: lambda_s = "
              f"{_pm(st['lambda_s'], st['lambda_s_error'])}" + ("" if res.refined else " (preset: biased high)"),
              file=sys.stderr)
    if args.out:
        out = Path(args.out)
        written = res.save(out)
        pore_p = (res.pore_map.pore_pressure(res.P)
                  if res.pore_map is not None and (args.vtk or args.png or args.xdmf) else None)
        if args.vtk:
            from .io.vtk import write_pore_vtu
            written.append(res.write_vtk(out))
            if pore_p is not None:
                written.append(write_pore_vtu(out / "pore.vtu", pore_p))
        if args.xdmf:
            from .io.files import write_pore_xdmf
            written.append(res.write_xdmf(out))
            if pore_p is not None:
                written.append(write_pore_xdmf(out / "pore.xdmf", pore_p))
        if args.png:
            from .fem.backend import p1_point_data
            from .io.render import pore_picture
            written += res.render(out)
            if pore_p is not None:
                written.append(pore_picture(*p1_point_data(pore_p), res.full_fields(), out / "pore.png",
                                            title=f"lam={state.lam:g} kappa={state.kappa:g} Cr={state.Cr:g}"))
        print("wrote    " + ", ".join(str(w) for w in written))
    return EXIT_OK


_STATUS_HINTS = {
    "max_iterations": " (the iteration limit: raise --max-iterations)",
    "stick": " (the gap closes: the particle sticks)",
    "fold": " (a turning point of the solution branch: no slipping state nearby below it)",
    "under_resolved": (" (the gap closes at a neutral wall: the film grid cannot resolve the outlet"
                       " constriction; --preset auto picks one that can)"),
    "diverged": " (picard: lower --picard-omega)",
    "stagnated": " (picard: the iteration oscillates; lower --picard-omega)",
    "time_limit": " (the --max-time budget ran out; raise it, or use a coarser --preset)",
    "memory_limit": " (the next refinement level would exceed --max-memory; raise it, or ask a coarser --accuracy)",
    "linear_solver_failed": " (a linear solve inside Newton failed)",
}


def _pore_options(args, engine):
    from .options import PoreFlowOptions
    if engine != "fem":
        return PoreFlowOptions(engine=engine)
    return PoreFlowOptions(engine=engine, **_fields(args, "geometry", "degree", "far_bc"))


COMPARE_FILES = ("fem", "bem", "comparison.json")


def _engine_line(engine, args) -> str:
    if engine == "bem":
        return "engine   BEM: half-space boundary elements on the base plane (the built-in reference)"
    far = "dirichlet" if args.geometry == "sphere" else args.far_bc
    return f"engine   FEM: 3D Lagrange P{args.degree} on the gmsh cap ({args.geometry}, far condition {far})"


def _film_nodes(grid):
    """X, Y node coordinates of the whole film domain, as ``Result.full_fields``."""
    import numpy as np
    Y = np.concatenate([-grid.y[:0:-1], grid.y]) if grid.symmetric else grid.y
    return grid.x, Y


def _compare(args) -> int:

    from . import driver
    from .io.reference import Reference
    from .storage import atomic_write, json_text

    state = _state(args)
    if not state.permeable:
        _refuse("--kappa", f"{args.kappa!r} is out of range; valid range for compare-bem: 0 < kappa <= 1")
    _check_state_options(args, _given(args))
    grid = driver.resolve_grid(args.preset, state)
    solver = _solver_options(args, picard=False)
    ref_file = None
    if args.bem_file:                               # a bad or partial file: exit 2 before solving
        if args.out and any(Path(args.bem_file).resolve().is_relative_to(Path(args.out).resolve() / f)
                            for f in COMPARE_FILES):
            _refuse("--bem-file", f"{args.bem_file!r} lies in what --out {args.out!r} replaces "
                    f"({', '.join(COMPARE_FILES)}): copy it elsewhere or use another --out")
        ref_file = Reference.read(args.bem_file)
        ref_file.check_covers(*_film_nodes(grid))
    _writable(args.out)
    for note in _notes(args, state, grid):
        print(f"note     {note}", file=sys.stderr)
    solve = lambda engine: driver.solve(state, grid, solver, _pore_options(args, engine))
    print(_engine_line("fem", args))
    fem_res = solve("fem")
    print(_summary(fem_res))
    bem_res = None
    if ref_file is not None:
        ref, label = ref_file, args.bem_file
        print(f"engine   reference: {args.bem_file}")
    else:
        print(_engine_line("bem", args))
        bem_res = solve("bem")
        print(_summary(bem_res))
        ref = (Reference.from_fields({**bem_res.full_fields(), **bem_res.observable_dict()}, "built-in BEM")
               if bem_res.converged else None)
        label = "built-in BEM"
    _set_aside(args.out, COMPARE_FILES + _outputs_of_others("compare-bem"))
    if not fem_res.converged or ref is None:
        print("fem-slip: a state did not converge; no comparison written", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    from .io.compare import differences, markdown
    mine = {**fem_res.full_fields(), **fem_res.observable_dict()}
    rows = differences(mine, ref)
    print(f"\nFEM vs {label} (relative differences)")
    print(markdown(rows, label="reference" if ref_file is not None else "BEM"))
    if args.out:
        out = Path(args.out)
        written = fem_res.save(out / "fem") + ([] if bem_res is None else bem_res.save(out / "bem"))
        doc = {"params": state.as_dict(), "preset": grid.name, "tol": solver.tol,
               "fem": {"dir": "fem", "engine": "fem", "geometry": args.geometry, "degree": args.degree,
                       "far_bc": "dirichlet" if args.geometry == "sphere" else args.far_bc},
               "reference": ({"dir": "bem", "engine": "bem"} if bem_res is not None else
                             {"file": str(Path(args.bem_file).resolve())}),
               "rows": [{"quantity": k, "fem": a, "reference": b, "relative_difference": d}
                        for k, a, b, d in rows]}
        written.append(atomic_write(out / "comparison.json", json_text(doc, indent=2)))
        print("wrote    " + ", ".join(str(w) for w in written))
    return EXIT_OK


def _sweep(args) -> int:
    from . import farm
    from .workflows import sweep as sw
    if args.batch is not None and (args.kappa is not None or args.Cr is not None):
        given = " and ".join(o for o, v in (("--kappa", args.kappa), ("--Cr", args.Cr)) if v is not None)
        _refuse(given, "cannot be combined with --batch: the (kappa, Cr) pairs come from the batch file")
    if args.batch is None and (args.kappa is None or args.Cr is None):
        raise ParameterError("sweep needs --kappa and --Cr (or --batch FILE)")
    _nonempty_out(args.out)
    if args.jobs is not None and args.batch is None:
        _refuse("--jobs", "runs the sweeps of a batch at once; valid: with --batch (one sweep runs in order)")
    farm.workers(args.jobs)                 # a bad --jobs: refused before any work
    comm = sw._comm()
    if args.vtk and args.batch is None and comm is not None and comm.size > 1:
        _refuse("--vtk", "writes the states of one sweep in order, on one rank: not under mpirun with "
                f"{comm.size} ranks (run it serially, or with --batch)")
    _check_state_options(args, _given(args))
    spec = sw.SweepSpec(kappa=0.0 if args.kappa is None else args.kappa, Cr=0.0 if args.Cr is None else args.Cr,
                        **_fields(args, "Lr", "R_over_h0", "lam_max", "lam_min", "n", "preset", "darcy", "tol"))
    pairs = sw.read_pairs(args.batch) if args.batch else None
    _writable(args.out)
    out = Path(args.out)
    done = sw.stored(out)
    if args.vtk and done.get("finished") and not done.get("vtk"):
        _refuse("--vtk:", f"the sweep in --out {str(out)!r} is finished and keeps only its last state; "
                "write the VTK series into a new --out directory")
    if comm is None or comm.rank == 0:
        _set_aside(args.out, _outputs_of_others("sweep"))
    progress = not args.no_progress
    if pairs is not None:
        docs = sw.run_batch(pairs, spec, out, progress=progress, vtk=args.vtk, jobs=args.jobs)
        dirs = [out / sw.pair_dir(k, c) for k, c in pairs]
    else:
        doc = (sw.run_sweep(spec, out, progress=progress, vtk=True) if args.vtk else
               sw.run_distributed(spec, out, progress=progress))
        docs, dirs = (None if doc is None else [doc]), [out]
    if docs is None:                    # an MPI rank other than 0
        return EXIT_OK
    for d, doc in zip(dirs, docs):
        print(_sweep_summary(doc, d if pairs else None))
    written = ([out / "batch.csv"] if pairs else []) + [f for d, doc in zip(dirs, docs) for f in _sweep_files(d, doc)]
    if args.figures:
        from .workflows.figures import sweep_figures
        written += sweep_figures(docs, out)
    if pairs:
        print(f"batch    {len(docs)} sweeps → {out / 'batch.csv'}")
    print("wrote    " + ", ".join(str(w) for w in written))
    failed = [(pair, doc) for pair, doc in zip(pairs or [None], docs) if not _sweep_answered(doc)]
    if failed:
        print("fem-slip: " + "; ".join(("" if p is None else f"kappa={p[0]:g} Cr={p[1]:g}: ") + _sweep_failure(doc)
                                       for p, doc in failed), file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


# how a sweep may end with an answer: down to lam-min, or at the sticking point
_SWEEP_ANSWERS = ("complete", "stick", "fold")


def _sweep_answered(doc) -> bool:
    """Down to lam-min, or to a sticking point below a converged state."""
    return doc["status"] in _SWEEP_ANSWERS and doc.get("lam_last_converged") is not None


def _sweep_failure(doc) -> str:
    """One line: why a sweep stopped short of lam-min without sticking, and what to do."""
    if doc["status"] in _SWEEP_ANSWERS:
        return (f"sweep has no answer: no state converged from --lam-max {doc['args']['lam_max']:g} down "
                f"(status {doc['status']}); the particle sticks above --lam-max: raise it")
    failed = next((r for r in reversed(doc["rows"]) if r["status"] != "converged"), None)
    at = "" if failed is None else f" at lam={_num(failed['lam'])}"
    last = doc.get("lam_last_converged")
    return (f"sweep not completed: {doc['status']}{at}"
            + ("" if last is None else f", last converged lam={_num(last)}")
            + _STATUS_HINTS.get(doc["status"], "") + "; the rows so far are in sweep.csv")


def _sweep_files(out, doc) -> list:
    """What the sweep wrote into `out`."""
    files = [out / "sweep.csv", out / "sweep.json"]
    if doc.get("start"):
        files.append(out / doc["start"])
    files += [out / f"segment{i}" for i in range(doc.get("segments") or 0)]
    if doc.get("vtk"):
        v = doc["vtk"]
        files += [out / v[0][2]] if len(v) == 1 else [out / "vtk" / f"film-*.vtu ({len(v)} files)"]
        files += [out / "vtk" / "units.json", out / "sweep.pvd"]
    return files


def _sweep_summary(doc, where=None) -> str:
    a = doc["args"]
    conv = [r for r in doc["rows"] if r["status"] == "converged"]
    last = doc["lam_last_converged"]
    lines = [f"sweep    kappa={a['kappa']:g} Cr={a['Cr']:g} λ {a['lam_max']:g} → {a['lam_min']:g} "
             f"({a['n']} values, preset {a['preset']}): {doc['status']}, {len(conv)} converged states"
             + ("" if where is None else f" ({where})"),
             f"         last converged λ={'none' if last is None else _num(last)}"]
    end = doc.get("branch_end")
    if end is not None:
        lines.append("sticking " + _branch_end_line(end))
    if doc.get("sticks_below") is not None:
        n = sum(r["status"] == "sticks" for r in doc["rows"])
        lines.append(f"sticks   {n} swept λ below lambda_s = {_num(doc['sticks_below'])} (status sticks in sweep.csv)")
    for name, fit in doc["fits"].items():
        label = {"sticking": "sticking (square-root fit)"}.get(name, name)
        if fit.get("undetermined"):
            lines.append(f"fit      {label}: undetermined ({fit['undetermined']})")
            continue
        ps = ", ".join(f"{k}={_pm(v, fit['errors'][k])}" for k, v in fit["params"].items())
        lo, hi = fit["lam_range"]
        lines.append(f"fit      {label}: {ps}  ({fit['n_points']} points, λ {_num(lo, 4)} … {_num(hi, 4)})")
    return "\n".join(lines)


def _branch_end_line(end) -> str:
    """The sweep's sticking point: how its branch ends, in one line."""
    if end["lambda_s"] is None:
        why = (f"the branch from λ={_num(end['traced_from'])} reaches lam-min with an open gap"
               if end["status"] == "slips" else end.get("message") or "the branch could not be traced")
        head = "" if end["status"] == "undetermined" else f"{end['status']}: "
        return f"{head}lambda_s undetermined ({why})"
    where = "contact (the gap closes)" if end["status"] == "contact" else \
        f"fold (turning point) at H_min={_num(end['H_at_lambda_s'], 4)}"
    beta = ("beta n/a (fewer than 3 states within 10 % of lambda_s)" if end.get("beta") is None else
            f"beta = {_pm(end['beta'], end['beta_error'])} ({end['beta_points']} states)")
    return (f"{where}: lambda_s = {_num(end['lambda_s'])} (branch end, pseudo-arclength from "
            f"λ={_num(end['traced_from'])}), {beta}")


def _num(v, digits=6) -> str:
    """A float for people: `digits` significant digits."""
    return f"{v:.{digits}g}"


def _pm(v, e) -> str:
    """value ± error: the error to two significant digits, the value to its decimal place (six
    significant digits without an error)."""
    import math
    if v is None:
        return "n/a"
    if e is None or not math.isfinite(e) or e <= 0 or not math.isfinite(v):
        return _num(v)
    if e < 1e-6 * abs(v):                               # below print precision
        return f"{v:.7g} ± {e:.1e}"
    place = math.floor(math.log10(e)) - 1               # the error's second digit
    mag = math.floor(math.log10(abs(v))) if v != 0 else place
    if -4 <= mag < 6 and place < 6:
        dec = max(0, -place)
        return f"{round(v, -place):.{dec}f} ± {round(e, -place):.{dec}f}"
    sig = max(mag - place + 1, 1)
    return f"{v:.{sig - 1}e} ± {e:.1e}"


def _critical(args) -> int:
    from . import farm
    from .workflows.critical import CriticalSpec, critical_repulsion
    _nonempty_out(args.out)
    jobs = farm.workers(args.jobs)          # a bad --jobs: refused before any work
    if not args.kappa > 0:                  # before the pore options, which would otherwise name --darcy
        if getattr(args, "_case", None) is not None:    # κ̄ came from the case file, not from --kappa
            _refuse(f"--si {args.si}:", "kappa = 0 m² (an impermeable particle) has no critical repulsion; "
                    "valid for critical: 0 < kappa <= 1e-4 m²")
        _refuse("--kappa", f"{args.kappa!r} is out of range; valid range for critical: 0 < kappa <= 1")
    _check_state_options(args, _given(args))
    refined = {}
    if args.accuracy is not None and "darcy" in _given(args):
        # the BEM is the half-space formulation on the presets; on refined films that is the 1/r map
        refined = {"refined_darcy": "halfspace" if args.darcy == "bem" else args.darcy}
        if args.darcy == "bem" and farm.is_root():
            print("note     --darcy bem: the sweeps use the BEM, the refined branch ends its formulation on "
                  "refined films, the half-space map", file=sys.stderr)
    spec = CriticalSpec.of(args.kappa, check_sweeps=not args.no_check_sweeps, **refined, **_fields(
        args, "bisections", "accuracy", "Lr", "R_over_h0", "lam_max", "lam_min", "n", "preset", "darcy",
        "degree", "geometry"))
    _writable(args.out)
    if farm.is_root():
        _set_aside(args.out, _outputs_of_others("critical"))
    if args.accuracy is not None and farm.is_root():
        print(f"note     {_critical_cost(args.accuracy, args.bisections, jobs, spec.refined_darcy)}",
              file=sys.stderr)
    r = critical_repulsion(spec, args.out, jobs=args.jobs)
    if not farm.is_root():                  # an MPI rank other than 0: rank 0 reports
        return EXIT_OK
    b, w = r["branches"], r["sweeps"]
    sw = "" if w is None else f", sweeps [{w['Cr_stick']:.4g}, {w['Cr_slip']:.4g}]"
    lam0 = "" if b.get("Cr_star_lambda0") is None else f", contact curve at λ → 0: {b['Cr_star_lambda0']:.4g}"
    print(f"critical C_r* = {_pm(b['Cr_star'], b['Cr_star_error'])} (branch ends{lam0}){sw}, "
          f"published route {r['estimate']['Cr_star']:.4g}")
    _add_si(args, r, "critical.json", _si_critical)
    out = Path(args.out)
    subdirs = sorted(p.name for p in out.iterdir() if p.is_dir() and p.name.split("_Cr=")[0] in
                     ("plateau", "neutral", "check", "branch"))
    print(f"wrote    {out / 'critical.json'}" + (f" and the runs behind it in {out}/: {', '.join(subdirs)}"
                                                  if subdirs else ""))
    return EXIT_OK


# one refined branch end at --accuracy 0.02 on two cores, by its pore flow, on average over the
# ends a bisection visits; its time grows roughly as 1/sqrt(REL). halfspace: at κ̄ = 2.07e-4 an end
# in contact took ~70 s and a slipping one ~10 s with the exact near-field LU (the whole run 2.3 min;
# with its incomplete LU 1.8 min, κ̄ = 2.07e-3: 3.2 min; benchmarks/results/interactive.md), so the
# estimate is an upper bound within ~2–3×. fem (P2, benchmarks/results/pore_refined.md):
# stick-points of 7–40 min at 0.01–0.02, the longest at the smallest κ̄
_BRANCH_END_S = {"halfspace": 45.0, "fem": 900.0}


def _critical_cost(accuracy, bisections, jobs=1, engine="halfspace") -> str:
    """The up-front estimate of `critical --accuracy REL`'s run time with `jobs` branch ends at
    once, each traced with the pore flow `engine`."""
    per_end = _BRANCH_END_S[engine] * (0.02 / accuracy) ** 0.5
    each = (f"about {per_end / 60:.0f} min each ({engine} pore flow: {_BRANCH_END_S[engine] / 60:.0f} min × "
            "sqrt(0.02/REL))")
    if jobs > 1:        # the serial run's bisections + 4 ends, floor(log2(J + 1)) of them per round
        from .workflows.critical import bracket_rounds
        rounds = bracket_rounds(bisections + 4, jobs)
        return (f"--accuracy {accuracy:g}: about {rounds} rounds of up to {jobs} refined branch ends at once "
                f"(stick-point --accuracy {accuracy:g} each), estimated {rounds * per_end / 60:.0f} min if each "
                f"takes as long as alone, {each} on two cores; rerun with the same --out to resume")
    ends = bisections + 4
    return (f"--accuracy {accuracy:g}: about {ends} refined branch ends (stick-point --accuracy {accuracy:g} "
            f"each), estimated {ends * per_end / 60:.0f} min on two cores, {each}; rerun with the same --out "
            "to resume")


def _stick_point(args) -> int:
    from .workflows.sticking import StickSpec, stick_point
    adaptive = args.accuracy is not None and args.levels is None
    levels = tuple(x for x in (args.levels or "coarse,default").split(",") if x)
    _stick_point_refusals(args, adaptive, levels)
    _check_state_options(args, _given(args))
    _nonempty_out(args.out)
    spec = StickSpec(levels=levels, mesh="adaptive" if adaptive else "presets", darcy=_engine(args), **_fields(
        args, "kappa", "Cr", "Lr", "R_over_h0", "lam_start", "lam_min", "degree", "geometry", "accuracy"))
    _writable(args.out)
    _set_aside(args.out, _outputs_of_others("stick-point"))
    doc = stick_point(spec, args.out)
    print("stick    " + _stick_line(doc))
    not_reached = doc.get("accuracy_requested") is not None and doc.get("accuracy_reached") is False
    if doc.get("accuracy_requested") is not None:
        print(f"accuracy {doc['accuracy_requested']:g} {'NOT reached' if not_reached else 'reached'} "
              f"after {len(doc['levels'])} levels")
    _add_si(args, doc, "stick.json", _si_stick)
    # no figure without a traced branch (stick.json's levels omit their branch: branch.csv has it)
    figure = len((Path(args.out) / "branch.csv").read_text().splitlines()) > 1 if args.out else False
    files = ("stick.json", "branch.csv") + (("stick.png",) if figure else ())
    if not figure:
        _set_aside(args.out, ("stick.png",))      # an earlier run's figure is not this run's
    print("wrote    " + ", ".join(str(Path(args.out) / f) for f in files))
    if doc["status"] == "solver_failed":
        print(f"fem-slip: the branch could not be traced ({doc.get('message') or 'solver_failed'}); "
              "stick.json records the levels", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    if not_reached:
        err = doc.get("lambda_s_error")
        est = "" if err is None or not doc.get("lambda_s") else f" (estimated error {err / doc['lambda_s']:.2g})"
        print(f"fem-slip: --accuracy {doc['accuracy_requested']:g} not reached after {len(doc['levels'])} "
              f"levels{est}; stick.json holds the last level's answer", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def _phase_diagram(args) -> int:
    from .options import PoreFlowOptions
    from .workflows.phase import PhaseSpec, phase_diagram, write
    _nonempty_out(args.out)
    kappas = (args.kappa,) if isinstance(args.kappa, float) else _kappa_list(args.kappa)
    if len(set(kappas)) != len(kappas):
        _refuse("--kappa", f"{args.kappa} repeats a value; valid: distinct values, e.g. 2.07e-4,2.07e-3")
    _check_state_options(args, _given(args))
    engine = _engine(args)
    pore = PoreFlowOptions(engine=engine, **(_fields(args, "degree", "geometry") if engine == "fem" else {}))
    spec = PhaseSpec(kappas=kappas, pore=pore, **_fields(args, "Lr", "R_over_h0", "accuracy", "bisections"))
    _writable(args.out)
    _set_aside(args.out, ("phase.csv", "phase.json", "phase.png"))
    doc = phase_diagram(spec)
    for c in doc["curves"]:
        star = ("" if c["Cr_star"] is None else f": C_r* = {_pm(c['Cr_star'], c['Cr_star_error'])}"
                + ("" if args._case is None else f" ({args._case.c_r_of(c['Cr_star']):.4g} Pa)"))
        print(f"phase    kappa={c['kappa']:g} {c['status']}{star} ({len(c['rows'])} branch ends traced)")
    written = write(doc, args.out, args._case)
    print("wrote    " + ", ".join(str(w) for w in written))
    if any(c["status"] == "undetermined" for c in doc["curves"]):
        print("fem-slip: a branch could not be traced; phase.csv marks it solver_failed", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def _kappa_list(text) -> tuple:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        _refuse("--kappa", f"{text!r} is not a comma-separated list of numbers; valid: e.g. 2.07e-4,2.07e-3")


def _stick_point_refusals(args, adaptive, levels):
    """Options stick-point would not use: refused before any work."""
    from .model.grid import load_presets
    given = _given(args)
    typed = [_option(name) for name in ("levels", "accuracy", *PORE_OPTIONS) if name in given]
    if args.kappa == 0 and typed:
        _refuse(", ".join(typed) + ":", "nothing is computed at --kappa 0 (an impermeable particle slips); "
                "valid: --kappa > 0 with them, or --kappa 0 without")
    presets = load_presets()
    unknown = [x for x in levels if x not in presets]
    if unknown:
        _refuse("--levels", f"{args.levels}: {', '.join(unknown)} is not a film preset; valid levels: "
                f"{', '.join(presets)} (comma-separated, coarsest first)")
    if args.accuracy is not None and not adaptive and len(levels) < 2:
        _refuse("--accuracy", f"needs two or more --levels (it stops once two successive levels agree to REL); "
                f"got --levels {args.levels}")
    if adaptive and _engine(args) == "bem":
        _refuse("--darcy", "bem works on the film presets (--levels) only; valid with --accuracy alone: --darcy "
                "fem (caps refined with the film) or --darcy halfspace (the 1/r map, the default)")


def _stick_line(doc) -> str:
    """How the branch ends, in one line, without a None."""
    if doc["lambda_s"] is None:
        if doc["status"] == "slips":
            why = doc.get("message") or "the branch reaches lam-min with an open gap"
            return f"slips: no sticking point ({why})"
        return f"{doc['status']}: lambda_s undetermined ({doc.get('message') or 'no branch end found'})"
    lam_s = _pm(doc["lambda_s"], doc["lambda_s_error"])
    h = "0 (contact)" if doc["status"] == "contact" else _num(doc["H_at_lambda_s"], 4)
    beta = ("n/a (fewer than 3 branch points within 10 % of lambda_s)" if doc["beta"] is None else
            _pm(doc["beta"], doc["beta_error"]))
    msg = f" ({doc['message']})" if doc.get("message") else ""
    return f"{doc['status']}: lambda_s = {lam_s}, H_min there = {h}, beta = {beta}{msg}"


def _cache(args) -> int:
    import os

    from .storage import cache_dir, cache_entries, cache_limit_bytes
    d = cache_dir()                                  # FEM_SLIP_CACHE naming a file: refused by name
    files = cache_entries(d)                         # fem_slip's entries only: nothing else is touched
    if args.action == "clear":
        for p in files:
            p.unlink(missing_ok=True)
        print(f"cache    {d}: removed {len(files)} files")
        return EXIT_OK
    kinds = {"gmsh cap meshes (*.msh)": [p for p in files if p.name.endswith(".msh") and ".tmp" not in p.name],
             "pore-flow maps (dtn-*.npz)": [p for p in files if p.name.startswith("dtn-")]}
    kinds["unfinished temporaries"] = [p for p in files if not any(p in v for v in kinds.values())]
    foreign = [p for p in d.glob("*") if p.is_file() and p not in files] if d.is_dir() else []
    where = "FEM_SLIP_CACHE" if os.environ.get("FEM_SLIP_CACHE") else "the default; set FEM_SLIP_CACHE to move it"
    state = "" if d.exists() else ", not created yet: nothing cached"
    print(f"cache    {d} ({where}{state})")
    for name, ps in kinds.items():
        print(f"         {name}: {len(ps)} files, {sum(p.stat().st_size for p in ps) / 1e6:.1f} MB")
    bound = "FEM_SLIP_CACHE_MAX_GB" if os.environ.get("FEM_SLIP_CACHE_MAX_GB", "").strip() else "the default"
    try:
        print(f"         bound: {cache_limit_bytes() / 1e9:g} GB ({bound}; the least recently used entries go first)")
    except ValueError as e:
        print(f"         bound: none ({e}: runs refuse it)")
    if foreign:
        print(f"         not fem_slip's (left alone by cache clear): {len(foreign)} files")
    return EXIT_OK


def _actions(p) -> list:
    """Every action of parser `p` and of its subcommands."""
    return [a for sp in [p, *p._subparsers._group_actions[0].choices.values()] for a in sp._actions]


def _given_dests(argv) -> set:
    """The dests of the options typed on the command line: a second parse with every default
    suppressed (so help texts keep showing the effective defaults)."""
    p = _parser()
    for a in _actions(p):
        a.default = argparse.SUPPRESS
    return set(vars(p.parse_args(argv)))


def _given(args) -> set:
    return getattr(args, "_given", set())


@functools.cache
def _options() -> dict:
    """Python names in library messages → the options as typed (the CLI translates, here only):
    every option's dest and the library's names of two options; a sweep's `n` is left out
    (``grid auto(n=40)`` is no option)."""
    names = {a.dest: a.option_strings[0] for a in _actions(_parser())
             if a.option_strings and a.dest not in ("help", "version", "n")}
    return {**names, "engine": "--darcy", "grid": "--preset", "bem-file": "--bem-file"}


def _option(name: str) -> str:
    return _options().get(name, "--" + name.replace("_", "-"))


def _cli_terms(message: str) -> str:
    """A library message in the command line's terms: `name=value` → `--name value`, identifiers
    with underscores (R_over_h0, max_time, …) → their options, Python's None dropped."""
    import re
    options = _options()
    names = "|".join(sorted(map(re.escape, options), key=len, reverse=True))
    message = re.sub(rf"(^|(?<=[\s(]))({names})=\s*", lambda m: options[m.group(2)] + " ", message)
    message = re.sub(r"(?<![\w-])(" + "|".join(k for k in options if "_" in k) + r")\b",
                     lambda m: options[m.group(1)], message)
    message = re.sub(r"^n=\s*", "--n ", message)   # a sweep's n leads its message ("grid auto(n=40)" is no option)
    return message.replace(" (or None)", "").strip()


def _os_error(e: OSError) -> str:
    """A file problem in one line: the file and what is wrong, without errno."""
    if e.filename and e.strerror:
        return f"{e.filename}: {e.strerror}"
    return str(e)


def main(argv=None) -> int:
    from . import progress
    from .limits import TimeLimit, memory_error_text
    args = _parser().parse_args(argv)
    args._given = _given_dests(argv)
    logging.getLogger().setLevel(logging.WARNING)    # ffcx's compiler chatter
    commands = {"solve": _solve, "compare-bem": _compare, "sweep": _sweep, "critical": _critical,
                "cache": _cache, "stick-point": _stick_point, "scales": _scales, "phase-diagram": _phase_diagram}
    try:
        from .storage import cache_dir, cache_limit_bytes, usable_cache_dir
        # a FEM_SLIP_CACHE that cannot be used, or a bound that is no size: refused before any work
        cache_dir() if args.command in ("cache", "scales") else usable_cache_dir()
        try:
            if args.command != "cache":              # (cache clear needs no bound; info names a bad one)
                cache_limit_bytes()
        except ValueError as e:
            raise ParameterError(str(e)) from None
        if args.command in SI_COMMANDS:
            _apply_si(args)
        if hasattr(args, "max_memory"):
            _configure_run(args)
        return commands[args.command](args)
    except ParameterError as e:                      # bad input, said in the command line's terms
        code, why = EXIT_INPUT, f"error: {_cli_terms(str(e))}"
    except OSError as e:                             # a file that cannot be read or written
        code, why = EXIT_INPUT, f"error: {_os_error(e)}"
    except RuntimeError as e:                        # a workflow that found no answer
        code, why = EXIT_NOT_CONVERGED, str(e)
    except MemoryError as e:                         # projected over --max-memory, or an allocation failed
        code, why = EXIT_NOT_CONVERGED, (f"memory_limit: {memory_error_text(e)}; raise --max-memory or ask for less (a coarser "
                                         "--accuracy, --preset or fewer --levels)")
    except TimeLimit as e:                           # a workflow's --max-time
        code, why = EXIT_NOT_CONVERGED, f"{e}; raise --max-time"
    finally:
        progress.deactivate()
    print(f"fem-slip: {why}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
