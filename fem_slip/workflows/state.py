"""Every state answered: ``solve`` is the driver's solve, and where that finds no slipping state
of a permeable particle, the particle's sticking point decides what the state is.

A permeable particle sticks below its sticking speed λ_s: there the λ path of the solve ends in
contact or at a fold above the requested λ (docs/workflows.md, Sticking points), and no slipping
state exists to converge to. So when the solve of a permeable state does not converge (its path
stopped, its Newton failed, or it could not even start), the sticking point is computed
(``sticking.compute``) with the solve's own pore flow and resolution — the same quadtree
refinement at the same accuracy with ``accuracy=``, else the solve's preset and its neighbour —
and

* λ ≤ λ_s + its error estimate: status ``sticks``. The Result holds the branch end (the slipping
  state nearest to sticking, at its own λ just above λ_s) and ``sticking`` (λ_s, its estimate,
  how the branch ends, the requested λ);
* λ above that: the state slides, and the solve is retried from the branch point just above λ on
  the stick workflow's finest grid (``accuracy=``); a state that still fails keeps its status.

Answers are kept in a ``StickStore`` (on disk beside the pore-flow maps) per particle, pore flow
and resolution, so the next state of the same particle is answered without a computation.
An impermeable particle (κ̄ = 0) never sticks (docs/formulation.md §7): nothing is computed.
"""
from __future__ import annotations

__all__ = ["solve", "answer", "answer_stick", "StickStore", "stick_spec", "STICK_STORE"]

import functools
import hashlib
import json
import time
from dataclasses import asdict, fields, replace
from pathlib import Path

import numpy as np

from .. import driver
from ..io.result import Result
from ..model.grid import FilmGrid, load_presets
from ..model.observables import Observables
from ..model.porous.base import DarcyInfo
from ..model.quadtree import QuadGrid
from ..options import PoreFlowOptions, SolverOptions
from ..params import State
from ..solvers.report import SolverReport, residual_norm
from ..storage import DiskStore
from .branch_end import StickSpec
from .sticking import compute

# statuses of a solve that say nothing about sticking: the state converged on its levels (short
# of the request), or a limit the user set stopped it
KEPT_LEVELS = ("accuracy_not_reached", "memory_limit", "time_limit")   # converged levels, not the answer
NOT_A_STICKING_QUESTION = ("converged",) + KEPT_LEVELS
STICK_LAM_MIN = 1e-3     # the branch is traced down to this λ (lower for a state below it)
STICK_VERSION = 1        # bumped when what a stored answer means changes
FIELDS = ("P", "H", "U_Z", "P_r", "V")


def stick_spec(state: State, grid, pore: PoreFlowOptions, accuracy: float | None) -> StickSpec:
    """The sticking-point computation at the resolution of a solve of `state`: refined quadtrees
    at `accuracy`, else the solve's preset `grid` with its neighbour (the coarser one; for
    `coarse` the finer) as the second level, whose difference is the error estimate."""
    lam_min = min(STICK_LAM_MIN, 0.5 * state.lam)
    fem = {k: getattr(pore, k) for k in ("degree", "geometry", "far_bc")} if pore.engine == "fem" else {}
    particle = {k: getattr(state, k) for k in ("kappa", "Cr", "Lr", "R_over_h0")}
    if accuracy is not None:
        return StickSpec(**particle, lam_min=lam_min, darcy=pore.engine, mesh="adaptive", accuracy=accuracy, **fem)
    names = [n for n in load_presets() if n in ("coarse", "default", "fine")]
    name = grid.name if grid.name in names else "default"
    i = names.index(name)
    levels = (name, names[1]) if i == 0 else (names[i - 1], name)
    return StickSpec(**particle, lam_min=lam_min, darcy=pore.engine, levels=levels, **fem)


class StickStore:
    """Sticking answers on disk (``storage.DiskStore``, prefix ``stick``): per particle (κ̄, C_r,
    L_r, R/h0), pore flow (engine, degree, geometry) and resolution (presets or refined, the
    accuracy), the stick.json content and the branch end's fields and grid. A stored `slips`
    answer stands for states down to its lam_min only."""

    def __init__(self, directory=None, enabled=True):
        self.disk = DiskStore(directory, prefix="stick", enabled=enabled)

    @staticmethod
    def key(spec: StickSpec) -> str:
        d = asdict(spec)
        for k in ("lam_min", "lam_start"):      # a stored answer says which λ range it traced
            d.pop(k)
        return f"stick v{STICK_VERSION} fem_slip {_version()} " + json.dumps(d, sort_keys=True)

    def get(self, spec: StickSpec, lam: float):
        """(stick.json content, branch-end Result or None) stored for `spec`, valid at `lam`, or None."""
        got = self.disk.get(self.key(spec))
        if got is None:
            return None
        doc = json.loads(str(got["doc"]))
        if doc["status"] == "slips" and doc["spec"]["lam_min"] > lam:
            return None                        # traced to a λ above the one asked about
        return doc, (_load_end(got) if "end" in got else None)

    def put(self, spec: StickSpec, doc: dict, end: Result | None):
        arrays = {"doc": np.array(json.dumps(doc))}
        if end is not None:
            arrays.update(_end_arrays(end))
        self.disk.put(self.key(spec), **arrays)


STICK_STORE = StickStore()


@functools.cache
def _version() -> str:
    """The code a stored answer depends on: the installed version and a digest of the package's
    sources (a change to any module, released or not, is a different key)."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        v = version("fem_slip")
    except PackageNotFoundError:
        v = "unknown"
    root = Path(__file__).resolve().parents[1]
    digest = hashlib.sha1()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + path.read_bytes())
    return f"{v}+{digest.hexdigest()[:12]}"


def solve(state: State, grid=None, solver: SolverOptions | None = None, pore: PoreFlowOptions | None = None, *,
          start=None, cache=None, accuracy: float | None = None, store: StickStore | None = None,
          log=lambda line: None) -> Result:
    """``driver.solve`` (same arguments), answering a state below the particle's sticking point with
    status ``sticks`` (module docstring). `store`: where sticking answers are kept (default
    ``STICK_STORE``); `log` receives the stick workflow's level lines."""
    solver = SolverOptions() if solver is None else solver
    t0 = time.monotonic()
    store = STICK_STORE if store is None else store
    if pore is None:
        pore = PoreFlowOptions(engine="halfspace" if accuracy is not None else "fem")
    spec = _stick_spec_of(state, grid, pore, accuracy) if state.permeable and start is None else None
    if spec is not None:
        # a stored sticking point at or above λ answers at once (the solve would only fail)
        got = store.get(spec, state.lam)
        if got is not None and got[1] is not None and _below(state.lam, got[0]):
            return replace(_sticks(state, got[0], got[1], True, accuracy), wall_time_s=time.monotonic() - t0)
    res = driver.solve(state, grid, solver, pore, start=start, cache=cache, accuracy=accuracy)
    if res.converged or spec is None or res.report.status in NOT_A_STICKING_QUESTION:
        return res
    deadline = None if solver.max_time is None else t0 + solver.max_time
    doc, end, cached = answer_stick(spec, store, state.lam, log, deadline, cache)
    lam_s, err = doc.get("lambda_s"), doc.get("lambda_s_error")
    if lam_s is None or end is None or not _trusted(doc):
        res.report.message = "; ".join(m for m in (res.report.message, _no_stick_text(doc)) if m)
        if deadline is not None and time.monotonic() > deadline:
            res.report.status = "time_limit"
        return res
    if _below(state.lam, doc):
        return replace(_sticks(state, doc, end, cached, accuracy), wall_time_s=time.monotonic() - t0)
    # the state slides, below what the solve's own path reaches: again from the branch end, on
    # the stick workflow's finest grid (its λ_s is the estimate's, where the root grid's is higher)
    if accuracy is not None or end.grid.name == res.grid.name:
        left = None if deadline is None else max(deadline - time.monotonic(), 1.0)
        again = driver.solve(state, None if accuracy is not None else res.grid, solver.with_(max_time=left), pore,
                             start=end, cache=cache, accuracy=accuracy)
        if again.converged or again.report.status in KEPT_LEVELS:
            again.report.message = "; ".join(m for m in (
                f"solved from the sticking-point trace's branch end at lam={end.state.lam:.6g} (lambda_s = "
                f"{lam_s:.6g} ± {err or 0:.2g}): the root grid's path could not reach this state",
                again.report.message) if m)
            return replace(again, wall_time_s=time.monotonic() - t0)
    res.report.message = "; ".join(m for m in (res.report.message, (
        f"the stick workflow puts lambda_s = {lam_s:.6g} ± {err or 0:.2g} below lam={state.lam:g}: "
        "the state slides, but its solve did not converge")) if m)
    return res


answer = solve          # fem_slip.answer


def _stick_spec_of(state, grid, pore: PoreFlowOptions, accuracy) -> StickSpec | None:
    """``stick_spec`` at the resolution of this solve, or None where the stick workflow cannot run
    there: refined films, or a film preset (coarse, default, fine; "auto" as it resolves) with its
    own cap — not a custom grid or cap."""
    if pore.cap is not None:
        return None
    if accuracy is not None:
        return stick_spec(state, None, pore, accuracy)
    g = driver.resolve_grid("default" if grid is None else grid, state)
    if g.name not in ("coarse", "default", "fine"):
        return None
    preset = FilmGrid.preset(g.name)
    same = (preset.L, preset.n, preset.symmetric) == (g.L, g.n, g.symmetric)
    return stick_spec(state, g, pore, accuracy) if same else None


def _trusted(doc) -> bool:
    """A sticking point to answer by: an estimate, and (refined films) the accuracy reached."""
    return doc.get("lambda_s_error") is not None and doc.get("accuracy_reached") is not False


def _below(lam, doc) -> bool:
    """Whether λ is at or below the sticking point of stick.json content `doc`, within its estimate."""
    lam_s = doc.get("lambda_s")
    return (lam_s is not None and doc["status"] in ("contact", "fold")
            and lam <= lam_s + (doc.get("lambda_s_error") or 0.0))


def answer_stick(spec: StickSpec, store: StickStore | None = None, lam: float | None = None, log=lambda line: None,
                 deadline=None, cache=None):
    """(stick.json content, branch-end Result or None, whether it came from the store) of `spec`:
    from `store` (default ``STICK_STORE``) when it holds an answer valid at `lam` (default: spec's
    lam_min), else computed (``sticking.compute``) and stored unless the trace failed."""
    store = STICK_STORE if store is None else store
    got = store.get(spec, spec.lam_min if lam is None else lam)
    if got is not None:
        return (*got, True)
    doc, _, end = compute(spec, log=log, cache=cache, deadline=deadline)
    end_res = None
    if end is not None:
        pb, q = end
        pb.set_state(spec.state(float(np.exp(q.p))))
        rep = SolverReport(converged=True, status="converged", residual=residual_norm(pb.residual(q.z)))
        end_res = driver.result_at(pb, q.z, rep)
    # kept when it can answer: not a failed trace, not cut short of the request (a later run with
    # more time computes a better one), a sticking point with its estimate and its branch end
    sticks = doc["status"] in ("contact", "fold")
    if (doc["status"] != "solver_failed" and doc.get("accuracy_reached") is not False
            and (not sticks or (_trusted(doc) and end_res is not None))):
        store.put(spec, doc, end_res)
    return doc, end_res, False


def _sticks(state, doc, end: Result, cached, accuracy) -> Result:
    """The answer `sticks`: the branch end's fields, λ_s and its estimate."""
    lam_s, err = doc["lambda_s"], doc.get("lambda_s_error")
    within = state.lam > lam_s
    how = "reaches contact" if doc["status"] == "contact" else "turns at a fold"
    msg = (f"the particle sticks: lam={state.lam:g} is {'within the estimate of' if within else 'below'} its "
           f"sticking point lambda_s = {lam_s:.6g}" + ("" if err is None else f" ± {err:.2g}")
           + f" (the branch {how}); the fields are the branch end at lam={end.state.lam:.6g}")
    sticking = {"lambda_s": lam_s, "lambda_s_error": err,
                "relative_error": None if err is None else err / lam_s,
                "branch_end": doc["status"], "H_at_lambda_s": doc.get("H_at_lambda_s"),
                "beta": doc.get("beta"), "beta_error": doc.get("beta_error"),
                "lam_requested": state.lam, "lam_fields": end.state.lam, "within_estimate": within,
                "accuracy_requested": doc.get("accuracy_requested") if accuracy is not None else None,
                "accuracy_reached": doc.get("accuracy_reached"), "levels": len(doc.get("levels", [])),
                "from_store": cached, "spec": doc.get("spec")}
    rep = replace(end.report, converged=False, status="sticks", lam_critical=lam_s,
                  lam_reached=end.state.lam, message=msg)
    return replace(end, report=rep, sticking=sticking, last_converged=None)


def _no_stick_text(doc) -> str:
    if doc["status"] in ("contact", "fold") and doc.get("lambda_s") is not None:
        err = doc.get("lambda_s_error")
        return (f"the stick workflow's lambda_s = {doc['lambda_s']:.6g}" + ("" if err is None else f" ± {err:.2g}")
                + " is no answer: " + ("no error estimate" if err is None else "its accuracy was not reached")
                + (f" ({doc['message']})" if doc.get("message") else ""))
    if doc["status"] == "slips":
        return (f"the stick workflow finds no sticking point down to lam={doc['spec']['lam_min']:g} "
                "(the branch slips): the state slides, but its solve did not converge")
    return f"the stick workflow could not trace the branch ({doc.get('message') or doc['status']})"


# -- a branch end in the store ---------------------------------------------------------------
def _end_arrays(end: Result) -> dict:
    g = end.grid
    out = {"end": np.array(json.dumps({
        "state": asdict(end.state), "observables": asdict(end.observables), "report": {
            "residual": end.report.residual, "iterations": end.report.iterations},
        "darcy": None if end.darcy is None else asdict(end.darcy), "n_unknowns": end.n_unknowns,
        "grid": ({"kind": "quadtree", "L": g.L, "n0": g.n0, "symmetric": g.symmetric, "name": g.name}
                 if end.refined else {"kind": "preset", "name": g.name})}))}
    if end.refined:
        out.update(depths=g.depths, ii=g.ii, jj=g.jj)
    out.update({f"field_{f}": np.ravel(getattr(end, f)) for f in FIELDS})
    return out


def _load_end(got) -> Result:
    meta = json.loads(str(got["end"]))
    gm = meta["grid"]
    if gm["kind"] == "quadtree":
        grid = QuadGrid(gm["L"], gm["n0"], got["depths"], got["ii"], got["jj"], gm["symmetric"], gm["name"])
    else:
        grid = FilmGrid.preset(gm["name"])
    shape = grid.shape
    darcy = meta["darcy"]
    known = {f.name for f in fields(DarcyInfo)}
    rep = SolverReport(converged=True, status="converged", **meta["report"])
    return Result(state=State(**meta["state"]), grid=grid, report=rep, observables=Observables(**meta["observables"]),
                  **{f: got[f"field_{f}"].reshape(shape) for f in FIELDS}, wall_time_s=0.0,
                  n_unknowns=meta["n_unknowns"],
                  darcy=None if darcy is None else DarcyInfo(**{k: v for k, v in darcy.items() if k in known}))
