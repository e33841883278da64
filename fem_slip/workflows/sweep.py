"""λ sweeps: walk the flow strength from strong to weak with continuation,
stop cleanly at sticking, fit, and resume or distribute the work.

A sweep solves λ_k = geomspace(lam_max, lam_min, n) in order, each state
continued from the previous converged one (``solve(..., start=...)``), all on
one film grid: the preset's, or with ``auto`` the grid resolving lam_min (and
so every state). At the first state that does not converge the sweep stops,
its row carrying the status (``stick``, ``fold``, …); if the continuation got
closer, rows for its last converged λ (within ~0.1 % of where it stopped) and
REFINE states between that and the last swept λ are added, so the sticking fit
has converged states up to the sticking point. A sweep stopped at sticking
then traces the branch on from its last converged state
(``branch_end.branch_record``, as ``stick-point``): where it ends — contact or
fold, never above a converged λ — is ``branch_end`` in sweep.json, and every
swept λ below its λ_s is a row with status ``sticks`` (``mark_sticking``). Only
λ ≤ lam_max is ever a row (not a start state reached from above it).

Files in the output directory, all written atomically after every state:

* ``sweep.csv``  — lam, H_min, F_D, F_L, Q, status, iterations, residual, wall_time_s
* ``sweep.json`` — the arguments, the rows, the fits (``fits.py``; an
  undetermined fit is kept with its reason), the branch end, the progress
* ``state-<k>.npz`` — fields of the last converged state (the resume point)

Resumable: rerun with the same arguments and the sweep continues from the last
converged state at the next λ, with the rows an uninterrupted run writes.

Concurrent: ``run_batch`` runs whole sweeps of a list of (κ̄, C_r) pairs as
``fem_slip.farm`` tasks (over local processes, or the ranks under MPI); a
single sweep under K > 1 ranks is split into K contiguous λ segments (each
starting with a direct solve) and merged by rank 0. Every process solves
serially on MPI.COMM_SELF.
"""
from __future__ import annotations

__all__ = ["SweepSpec", "run_sweep", "run_distributed", "run_batch", "read_pairs", "pair_dir",
           "last_converged", "converged_rows", "COLUMNS"]

import csv
import io
import json
import sys
import zipfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import driver, farm
from ..model.grid import FilmGrid, load_presets
from ..options import PoreFlowOptions, SolverOptions
from ..params import ParameterError, ParticleSpec, State, check_integer
from ..storage import atomic_write, json_text
from . import fits
from .branch_end import StickSpec, approach_exponent, branch_record, stable_part

REFINE = 3          # extra states between the last swept λ and the sticking point

COLUMNS = ("lam", "H_min", "F_D", "F_L", "Q", "status", "iterations", "residual", "wall_time_s")

LATER = {"geometry": "halfspace"}       # SweepSpec fields added after sweeps were stored: their defaults


@dataclass(frozen=True)
class SweepSpec(ParticleSpec):
    """One λ sweep (``run_sweep``): λ_k = geomspace(lam_max, lam_min, n) on one film grid.

    Parameters
    ----------
    kappa, Cr, Lr, R_over_h0 : float
        The particle and wall: κ̄, C_r, L_r [h0], R/h0 (ranges of ``State``)
    lam_max, lam_min : float
        Strongest and weakest flow, 0 < lam_min < lam_max <= the preset's λ limit
    n : int
        λ values, >= 2
    preset : str
        Film grid preset, or ``auto`` (the grid that resolves lam_min)
    darcy : {"fem", "bem", "halfspace"}
        Pore-flow engine (κ̄ > 0)
    tol : float
        Residual of a converged state (``SolverOptions.tol``)
    segment : (int, int) or None
        Only λ_k for i0 <= k < i1 (a rank's part of a distributed sweep)
    degree : {1, 2}
        fem: Lagrange degree of the pore pressure
    cap : str or None
        fem: cap preset (None: the film preset's)
    geometry : {"halfspace", "sphere"}
        fem: the cap, a half ball or the particle itself (``PoreFlowOptions``)
    """
    Cr: float = field()               # required here (the base gives it a default)
    lam_max: float = 2.0
    lam_min: float = 1e-4
    n: int = 20
    preset: str = "default"
    darcy: str = "fem"
    tol: float = 1e-8
    segment: tuple | None = None      # (i0, i1): only λ_k for i0 ≤ k < i1 (MPI split)
    degree: int = 1                   # fem pore flow: Lagrange degree
    cap: str | None = None            # fem pore flow: cap preset (None: the film preset's)
    geometry: str = "halfspace"       # fem pore flow: half ball | sphere

    def __post_init__(self):
        self.check_lams("lam_max")
        check_integer("n", self.n, 2)
        if self.preset != "auto" and self.preset not in load_presets():
            raise ParameterError(f"preset={self.preset!r} is unknown; valid presets: "
                                 f"{', '.join([*load_presets(), 'auto'])}")
        grid = self.grid()
        if self.kappa > 0:
            driver.check_permeable_grid(grid)          # before the first state
        if self.lam_max > grid.lam_max:
            raise ParameterError(f"lam_max={self.lam_max!r} is out of range for preset {self.preset!r}; "
                                 f"valid range: lam_max <= {grid.lam_max:g}")
        self.solver()
        self.pore()

    def grid(self) -> FilmGrid:
        """The one film grid of the sweep (``auto``: the one resolving lam_min)."""
        if self.preset == "auto":
            return FilmGrid.auto(self.state(self.lam_min))
        return FilmGrid.preset(self.preset)

    def solver(self) -> SolverOptions:
        return SolverOptions(tol=self.tol)

    def pore(self) -> PoreFlowOptions:
        return PoreFlowOptions(engine=self.darcy, degree=self.degree, cap=self.cap, geometry=self.geometry)

    def lams(self) -> np.ndarray:
        lam = np.geomspace(self.lam_max, self.lam_min, int(self.n))
        return lam if self.segment is None else lam[self.segment[0]:self.segment[1]]

    def signature(self) -> dict:
        """The arguments a stored sweep.json must match to resume; a field added since (`LATER`)
        is left out at its default, so sweeps stored before it still resume."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()
                if not (k in LATER and v == LATER[k])}


def run_sweep(spec: SweepSpec, out_dir, progress: bool = True, vtk: bool = False, trace_end: bool = True) -> dict:
    """Run (or resume) one sweep into `out_dir` (module docstring: files, resume).

    Parameters
    ----------
    spec : SweepSpec
        What to sweep
    out_dir : str or Path
        Its directory: sweep.csv, sweep.json, the resume point state-<k>.npz
    progress : bool
        Print a progress bar
    vtk : bool
        Also write each converged state as vtk/film-<k>-lam=<λ>.vtu, and sweep.pvd (timestep = k)
    trace_end : bool
        A sweep that sticks traces its branch to its end (``critical`` traces its own)

    Returns
    -------
    dict
        The sweep.json content: ``args``, ``rows`` (the COLUMNS per state),
        ``status`` (``complete`` or the status that stopped it), ``fits``,
        ``lam_last_converged``, ``lam_critical`` and, after sticking,
        ``branch_end`` (status, lambda_s, …).
    """
    out = Path(out_dir)
    grid, solver, pore = spec.grid(), spec.solver(), spec.pore()

    def solve(lam, start):
        return driver.solve(spec.state(lam), grid, solver, pore, start=start)

    def add(res, failed=False):
        doc["rows"].append(_row(res, failed))
        if vtk and not failed:
            _add_vtk(out, doc, res)

    out.mkdir(parents=True, exist_ok=True)
    doc = _load(out, spec)
    lams = spec.lams()
    start = _load_start(out, spec, doc) if doc.get("start") else None
    while not doc["finished"] and doc["next"] < lams.size:
        k = doc["next"]
        lam = lams[k]
        _progress(progress, k, lams.size, lam, doc)
        res = solve(lam, start)
        if res.converged:
            add(res)
            start = res
            doc["start"] = _save_start(out, res, k)
        else:
            last = res.last_converged
            # a row only below the last one (or, for the first λ, not above it: a
            # continuation that started above lam_max is not part of the sweep)
            if last is not None and last.state.lam < (start.state.lam if start else lam * (1 + 1e-12)):
                # states right up to the sticking point: a few between the last
                # swept λ and the last converged one (for the square-root fit)
                if start is not None and res.report.status in ("stick", "fold"):
                    for lam_j in np.geomspace(start.state.lam, last.state.lam, REFINE + 2)[1:-1]:
                        rj = solve(lam_j, start)
                        if not rj.converged:
                            break
                        add(rj)
                        start = rj
                add(last)
                doc["start"] = _save_start(out, last, k)
            add(res, failed=True)
            doc.update(finished=True, status=res.report.status,
                       lam_critical=res.report.lam_critical)
        doc["next"] = k + 1
        doc["finished"] = doc["finished"] or doc["next"] == lams.size
        doc["fits"] = sweep_fits(doc, spec)
        _write(out, doc)              # the commit point of state k
        _remove_stale_starts(out, doc.get("start"))
    if doc["status"] is None and doc["finished"]:
        doc["status"] = "complete"
        _write(out, doc)
    if trace_end and doc["status"] in ("stick", "fold") and "branch_end" not in doc:
        last = _load_start(out, spec, doc) if doc.get("start") else None     # the last converged state
        doc["branch_end"] = sweep_branch_end(spec, doc, last, grid, pore)
        mark_sticking(doc, lams)
        _write(out, doc)
    if progress:
        _progress_end(lams.size, doc)
    return doc


def mark_sticking(doc: dict, lams):
    """Every swept λ below the branch end's λ_s (contact or fold) is answered `sticks`: the row
    the sweep stopped at, and a row without fields for each λ of the sweep it did not solve;
    ``sticks_below`` = λ_s in sweep.json (a λ above λ_s that did not converge keeps its status)."""
    end = doc.get("branch_end") or {}
    lam_s = end.get("lambda_s")
    if lam_s is None or end.get("status") not in ("contact", "fold") or doc.get("sticks_below") is not None:
        return
    for r in doc["rows"]:
        if r["status"] != "converged" and r["lam"] <= lam_s:
            r["status"] = "sticks"
    solved = np.array([r["lam"] for r in doc["rows"]])
    for lam in lams:
        if lam < lam_s and not np.any(np.isclose(solved, lam, rtol=1e-12, atol=0)):
            doc["rows"].append({"lam": float(lam), "status": "sticks", "iterations": 0, "residual": None,
                                "wall_time_s": 0.0, **{k: None for k in ("H_min", "F_D", "F_L", "Q")}})
    doc["rows"].sort(key=lambda r: -r["lam"])
    doc["sticks_below"] = lam_s


def sweep_branch_end(spec: SweepSpec, doc: dict, start, grid, pore) -> dict:
    """The branch through the sweep's last converged state (`start`) traced down to its end
    (``branch_end.branch_record``): status (contact | fold | slips | solver_failed), lambda_s,
    H_at_lambda_s, β of H_min − H_s ≈ A (λ − λ_s)^β from the converged rows and branch points
    within 10 % of λ_s (None with fewer than three), and how it was found."""
    if start is None:
        return {"status": "undetermined", "lambda_s": None, "H_at_lambda_s": None, "beta": None,
                "beta_error": None, "beta_points": 0,
                "message": "no converged state at or below lam-max to trace the branch from: the particle "
                           "sticks above lam-max" + ("" if doc.get("lam_critical") is None else
                                                     f" (estimated at λ={doc['lam_critical']:.4g})")}
    lam0 = float(start.state.lam)
    st = StickSpec(kappa=spec.kappa, Cr=spec.Cr, Lr=spec.Lr, R_over_h0=spec.R_over_h0, lam_start=lam0,
                   lam_min=spec.lam_min, darcy=spec.darcy, degree=spec.degree, geometry=spec.geometry)
    problem, precond = driver.branch_setup(grid, start.state, pore)
    z0 = problem.pack(np.asarray(start.P).ravel(), np.asarray(start.H).ravel())
    rec = branch_record(problem, precond, start.state, z0, st, ds=0.02, ds_max=0.1, window=False)
    out = {k: getattr(rec, k) for k in ("status", "lambda_s", "H_at_lambda_s", "lambda_fold2", "contact_beyond",
                                        "trace_status", "message")}
    beta = beta_err = None
    n_beta = 0
    if rec.lambda_s is not None:
        stable = rec.branch[1:len(stable_part(rec.points))]   # [0] is the start: the last converged row
        lam = [r["lam"] for r in converged_rows(doc)] + [b["lam"] for b in stable]
        gap = [r["H_min"] for r in converged_rows(doc)] + [b["H_min"] for b in stable]
        beta, beta_err, n_beta = approach_exponent(lam, gap, rec.lambda_s, rec.H_at_lambda_s or 0.0)
    out.update(beta=beta, beta_error=beta_err, beta_points=n_beta, branch_points=len(rec.branch),
               traced_from=lam0, method="pseudo-arclength from the last converged state (as stick-point)")
    return out


def _add_vtk(out: Path, doc: dict, res):
    """vtk/film-<k>-lam=<λ>.vtu of a converged state and the updated sweep.pvd (units of
    all frames in vtk/units.json)."""
    from ..io.vtk import FILM_UNITS, write_film_vtu, write_pvd, write_units
    entries = doc.setdefault("vtk", [])
    k = len(entries)
    name = f"vtk/film-{k:03d}-lam={res.state.lam:.6g}.vtu"
    (out / "vtk").mkdir(exist_ok=True)
    write_film_vtu(out / name, res.full_fields(), units=False)
    if not entries:
        write_units(out / "vtk" / "units.json", FILM_UNITS)
    entries.append([k, res.state.lam, name])
    write_pvd(out / "sweep.pvd", [(e[0], e[2]) for e in entries])


def _row(res, failed=False) -> dict:
    r = res.report
    return {"lam": res.state.lam, "status": r.status, "iterations": r.iterations + r.coarse_iterations,
            "residual": r.residual, "wall_time_s": res.wall_time_s,
            **{k: None if failed else float(getattr(res, k)) for k in ("H_min", "F_D", "F_L", "Q")}}


def converged_rows(doc):
    return [r for r in doc["rows"] if r["status"] == "converged"]


def sweep_fits(doc, spec: SweepSpec) -> dict:
    """The fits that apply to this sweep; one its data cannot support is kept
    as its ``fits.Undetermined`` record (values None, the reason)."""
    rows = converged_rows(doc)
    lam, h = (np.array([r[k] for r in rows]) for k in ("lam", "H_min"))
    out = {}
    for name, fn, when in (
            ("strong_flow", lambda: fits.strong_flow_exponent(lam, h), True),
            ("sticking", lambda: fits.sticking_point(lam, h),
             doc.get("status") in ("stick", "fold")),
            ("sticking_power", lambda: fits.sticking_power(lam, h),
             doc.get("status") in ("stick", "fold")),
            ("plateau", lambda: fits.plateau(lam, h), spec.Cr > 0 and doc.get("status") != "stick")):
        if when:
            try:
                out[name] = fn().to_dict()
            except fits.Undetermined as e:
                out[name] = e.record
    return out


# -- files -----------------------------------------------------------------------
def stored(out) -> dict:
    """The sweep.json in directory `out` ({} when there is none); ParameterError when it is unreadable."""
    path = Path(out) / "sweep.json"
    try:
        return json.loads(path.read_text()) if path.exists() else {}
    except ValueError as e:
        raise ParameterError(f"out={str(out)!r} holds an unreadable sweep.json ({e}); valid: a sweep's own "
                             "output directory, or a new --out directory") from None


def _load(out: Path, spec: SweepSpec) -> dict:
    doc = stored(out)
    if doc:
        if doc.get("args") != spec.signature():
            raise ParameterError(f"out={str(out)!r} holds a sweep with other arguments; "
                                 "use a new --out directory (or the same arguments to resume)")
        return doc
    return {"args": spec.signature(), "rows": [], "next": 0, "finished": False, "status": None,
            "lam_critical": None, "fits": {}, "start": None}


def _write(out: Path, doc: dict):
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in doc["rows"]:
        # no value (None, or a non-finite residual: sweep.json stores it as null) is an empty cell
        w.writerow({k: ("" if r[k] is None or (isinstance(r[k], float) and not np.isfinite(r[k])) else
                        (f"{r[k]:.10g}" if isinstance(r[k], float) else r[k])) for k in COLUMNS})
    conv = converged_rows(doc)
    doc["lam_last_converged"] = min((r["lam"] for r in conv), default=None)
    atomic_write(out / "sweep.csv", buf.getvalue())
    atomic_write(out / "sweep.json", json_text(doc))


def _save_start(out: Path, res, k: int) -> str:
    """Fields of the converged state of step k as state-<k>.npz; sweep.json, written after it,
    names the file (a run killed in between resumes from the previous step's, still there)."""
    name = f"state-{k}.npz"
    atomic_write(out / name, lambda f: np.savez(f, P=res.P, H=res.H, lam=res.state.lam))
    return name


def _remove_stale_starts(out: Path, keep):
    for p in out.glob("state-*.npz"):
        if p.name != keep:
            p.unlink()


class _Start:
    """A converged state read back from state.npz (what ``solve(start=…)`` needs)."""
    converged = True

    def __init__(self, state, P, H):
        self.state, self.P, self.H = state, P, H


def last_converged(out_dir):
    """The last converged state of the sweep in `out_dir` (state, P, H), usable as
    ``solve(state, start=…)``, e.g. for the full Result right before sticking."""
    out = Path(out_dir)
    doc = stored(out)
    if not doc.get("start"):
        raise ParameterError(f"out={str(out)!r} holds no sweep with a converged state (sweep.json and its "
                             "state-<k>.npz)")
    args = {k: v for k, v in doc["args"].items()}
    args["segment"] = tuple(args["segment"]) if args.get("segment") else None
    return _load_start(out, SweepSpec(**args), doc)


def _load_start(out: Path, spec: SweepSpec, doc):
    try:
        with np.load(out / doc["start"]) as f:
            return _Start(spec.state(float(f["lam"])), f["P"], f["H"])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise ParameterError(f"out={str(out)!r}: its resume state {doc['start']} is unreadable ({e}); valid: a "
                             "sweep's own output directory, or a new --out directory") from None


_WIDTH = 24


def _progress(on, k, n, lam, doc):
    if not on:
        return
    rows = converged_rows(doc)
    h = f"{rows[-1]['H_min']:.4g}" if rows else "–"
    done = int(_WIDTH * k / n)
    line = f"[{'#' * done}{'.' * (_WIDTH - done)}] {k}/{n}  λ={lam:.3e}  last H_min={h}"
    sys.stderr.write(("\r" + line) if sys.stderr.isatty() else line + "\n")
    sys.stderr.flush()


def _progress_end(n, doc):
    """The bar's last line: full, with why the sweep ended (a sweep that
    sticks leaves the λ values below its sticking point unsolved)."""
    done = doc["next"]
    if doc["status"] == "complete":
        why = f"{n}/{n} done"
    else:
        failed = next((r for r in reversed(doc["rows"]) if r["status"] != "converged"), None)
        last = doc.get("lam_last_converged")
        why = f"stopped after {done}/{n}: {doc['status']}" + (f" at λ={failed['lam']:.3e}" if failed else "")
        why += "" if last is None else f", last converged λ={last:.4g}"
        why += f"; the {n - done} weaker λ values are not reached" if done < n else ""
    line = f"[{'#' * _WIDTH}] {why}"
    sys.stderr.write(("\r\033[K" + line + "\n") if sys.stderr.isatty() else line + "\n")
    sys.stderr.flush()


# -- MPI and batches ---------------------------------------------------------------
_comm = farm.world


def run_distributed(spec: SweepSpec, out_dir, progress=True) -> dict | None:
    """One sweep on all ranks: K contiguous λ segments, merged by rank 0 into out_dir (rows
    after the first non-converged one dropped: a serial sweep never computes them)."""
    comm = _comm()
    if comm is None or comm.size == 1:
        return run_sweep(spec, out_dir, progress)
    out = Path(out_dir)
    bounds = np.linspace(0, spec.n, comm.size + 1).round().astype(int)
    seg = replace(spec, segment=(int(bounds[comm.rank]), int(bounds[comm.rank + 1])))
    part = run_sweep(seg, out / f"segment{comm.rank}", progress and comm.rank == 0)
    parts = comm.gather(part, root=0)
    if comm.rank != 0:
        return None
    doc = {"args": spec.signature(), "rows": [], "next": spec.n, "finished": True, "status": "complete",
           "lam_critical": None, "segments": comm.size}
    for p in parts:
        for r in p["rows"]:
            doc["rows"].append(r)
            if r["status"] != "converged":
                doc.update(status=r["status"], lam_critical=p["lam_critical"])
                if "branch_end" in p:
                    doc["branch_end"] = p["branch_end"]
                break
        if doc["status"] != "complete":
            break
    mark_sticking(doc, spec.lams())
    doc["fits"] = sweep_fits(doc, spec)
    _write(out, doc)
    return doc


def run_batch(pairs, base: SweepSpec, out_dir, progress=False, vtk=False, jobs: int | None = 1) -> list | None:
    """Whole sweeps of many (κ̄, C_r) pairs, concurrently (``fem_slip.farm``: `jobs` local
    processes, None the cores; under MPI pair i on rank i mod K), each into
    out_dir/kappa=<κ̄>_Cr=<C_r>/; rank 0 writes out_dir/batch.csv (per pair: status, last
    converged λ, branch-end λ_s, fitted H_r and strong-flow exponent; "undetermined" where the
    sweep sticks without a branch end or a fit that applies has too few points). Returns the
    sweep docs in pair order (None on the other ranks)."""
    out = Path(out_dir)
    n = farm.workers(jobs)
    # the progress bar of the pairs the first worker (rank 0) takes, as one bar at a time
    tasks = [(replace(base, kappa=float(kappa), Cr=float(Cr)), out / pair_dir(kappa, Cr), progress and i % n == 0, vtk)
             for i, (kappa, Cr) in enumerate(pairs)]
    docs = farm.map(_batch_sweep, tasks, jobs)
    if not farm.is_root():
        return None
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["kappa", "Cr", "status", "lam_last_converged", "lambda_s", "H_r", "a_strong_flow"])
    for (kappa, Cr), doc in zip(pairs, docs):
        f, end = doc["fits"], doc.get("branch_end")
        lam_s = "" if end is None else ("undetermined" if end["lambda_s"] is None else end["lambda_s"])
        w.writerow([f"{kappa:g}", f"{Cr:g}", doc["status"], doc.get("lam_last_converged"), lam_s,
                    _fit_cell(f.get("plateau"), "H_r"), _fit_cell(f.get("strong_flow"), "a")])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "batch.csv", buf.getvalue())
    return docs


def _batch_sweep(task) -> dict:
    """One sweep of a batch (a farm task: module level, picklable)."""
    spec, out, progress, vtk = task
    return run_sweep(spec, out, progress, vtk=vtk)


def _fit_cell(fit, key):
    """batch.csv cell of a fit parameter: empty where the fit does not apply."""
    if fit is None:
        return ""
    return "undetermined" if fit.get("undetermined") else fit["params"][key]


def pair_dir(kappa, Cr) -> str:
    return f"kappa={kappa:g}_Cr={Cr:g}"


def read_pairs(path) -> list[tuple[float, float]]:
    """(κ̄, C_r) pairs from a batch file: one 'kappa, Cr' per line (commas or
    spaces; '#' comments and a 'kappa,Cr' header allowed)."""
    pairs = []
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ParameterError(f"batch file {path} cannot be read ({getattr(e, 'strerror', None) or e})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#")[0].replace(",", " ").split()
        if not line or line[0].lower() == "kappa":
            continue
        try:
            if len(line) != 2:
                raise ValueError
            kappa, Cr = float(line[0]), float(line[1])
            State(lam=1.0, kappa=kappa, Cr=Cr)   # validated like any state
        except (ValueError, IndexError) as e:
            why = f": {e}" if str(e) else f" (got {' '.join(line)!r})"
            raise ParameterError(f"batch file {path}, line {lineno}: expected 'kappa, Cr'{why}") from None
        pairs.append((kappa, Cr))
    if not pairs:
        raise ParameterError(f"batch file {path} lists no (kappa, Cr) pairs")
    return pairs
