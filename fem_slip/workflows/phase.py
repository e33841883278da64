"""The slip–stick phase boundary λ_s(C_r) of a permeable particle, from a neutral wall up to the
critical repulsion C_r*, where sticking ends (``fem-slip phase-diagram``).

For each κ̄ the sticking point is computed (``state.stick_spec``: the same computation, resolution
and stick store as ``answer``) at C_r = 0, then up a ladder of C_r until the branch slips; the
bracket [last C_r that sticks, first that slips] is bisected `bisections` times, and
C_r* = its midpoint ± half its width. Each point is a row: C_r, λ_s ± its estimate, how the branch
ends (contact | fold | slips | solver_failed). Below the curve (λ < λ_s at C_r < C_r*) the particle
sticks; above it, and at every λ beyond C_r*, it slips.
"""
from __future__ import annotations

__all__ = ["PhaseSpec", "phase_diagram"]

from dataclasses import dataclass, field

import numpy as np

from .. import progress
from ..options import PoreFlowOptions
from ..params import ParameterError, State, _check, check_accuracy, check_integer
from .state import STICK_STORE, StickStore, answer_stick, stick_spec

LADDER = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0, 10.0)   # C_r values tried above 0, in order
STICKS = ("contact", "fold")


@dataclass(frozen=True)
class PhaseSpec:
    """What ``phase_diagram`` computes.

    Parameters
    ----------
    kappas : tuple of float
        Permeabilities κ̄, each 0 < κ̄ <= 1 (one curve each)
    Lr, R_over_h0 : float
        Repulsion length L_r [h0] and R/h0 (ranges of ``State``)
    accuracy : float or None
        Each λ_s on refined films to this relative accuracy, 0 < accuracy < 1 (None: the `default`
        preset, its estimate the difference from `coarse`)
    pore : PoreFlowOptions
        The pore flow (refined films: halfspace or fem; presets: fem, bem or halfspace)
    ladder : tuple of float
        C_r values above 0 tried in order until the branch slips (increasing, each > 0)
    bisections : int
        Bisections of the bracket of C_r*, >= 0
    """
    kappas: tuple
    Lr: float = 0.1
    R_over_h0: float = 10.0
    accuracy: float | None = 0.02
    pore: PoreFlowOptions = field(default_factory=lambda: PoreFlowOptions(engine="halfspace"))
    ladder: tuple = LADDER
    bisections: int = 3

    def __post_init__(self):
        if not self.kappas:
            raise ParameterError("kappa: none given; valid: one or more values 0 < kappa <= 1")
        object.__setattr__(self, "kappas", tuple(_check("kappa", k, lambda v: 0 < v <= 1, "0 < kappa <= 1")
                                                 for k in self.kappas))
        State(lam=1.0, kappa=self.kappas[0], Lr=self.Lr, R_over_h0=self.R_over_h0)    # their ranges
        if self.accuracy is not None:
            check_accuracy(self.accuracy)
        lad = tuple(float(c) for c in self.ladder)
        if not lad or any(c <= 0 for c in lad) or any(b <= a for a, b in zip(lad, lad[1:])):
            raise ParameterError(f"ladder={self.ladder!r} is out of range; valid: increasing values > 0")
        object.__setattr__(self, "ladder", lad)
        object.__setattr__(self, "bisections", check_integer("bisections", self.bisections, 0))
        if self.accuracy is not None and self.pore.engine == "bem":
            raise ParameterError("engine='bem' works on the film presets only; valid with an accuracy: "
                                 "engine='halfspace' or 'fem'")

    def spec(self, kappa, Cr):
        """The stick workflow's spec at (κ̄, C_r): that of ``answer`` for a state at λ = 2e-3."""
        state = State(lam=2e-3, kappa=kappa, Cr=Cr, Lr=self.Lr, R_over_h0=self.R_over_h0)
        grid = None
        if self.accuracy is None:
            from ..model.grid import FilmGrid
            grid = FilmGrid.preset("default")
        return stick_spec(state, grid, self.pore, self.accuracy)


def phase_diagram(spec: PhaseSpec, store: StickStore | None = None, log=print) -> dict:
    """The phase boundary of every κ̄ of `spec`: {"curves": [{kappa, rows, Cr_star, Cr_star_error,
    bracket, status}], "spec": …}; rows {Cr, lambda_s, lambda_s_error, status, from_store}.
    A curve's status: `bracketed` (C_r* between two computed points), `no_sticking` (the branch
    slips at C_r = 0), `beyond_ladder` (still sticking at the ladder's top) or `undetermined`
    (a branch that could not be traced decided the bracket)."""
    store = STICK_STORE if store is None else store
    curves = []
    for i, kappa in enumerate(spec.kappas):
        def point(Cr):
            progress.report(f"phase κ̄ = {kappa:g} ({i + 1}/{len(spec.kappas)}): C_r = {Cr:.4g}")
            doc, _, cached = answer_stick(spec.spec(kappa, Cr), store, log=lambda line: None)
            row = {"Cr": float(Cr), "lambda_s": doc.get("lambda_s"), "lambda_s_error": doc.get("lambda_s_error"),
                   "status": doc["status"], "from_store": cached}
            log(f"phase    kappa={kappa:g} Cr={Cr:<8.4g} {row['status']:<13s} lambda_s={_fmt(row)}")
            return row
        curves.append(_curve(kappa, spec, point))
    return {"curves": curves, "spec": {"kappas": list(spec.kappas), "Lr": spec.Lr, "R_over_h0": spec.R_over_h0,
                                       "accuracy": spec.accuracy, "pore": {k: getattr(spec.pore, k) for k in
                                                                          ("engine", "geometry", "degree")},
                                       "ladder": list(spec.ladder), "bisections": spec.bisections}}


def _curve(kappa, spec: PhaseSpec, point) -> dict:
    rows = [point(0.0)]
    out = {"kappa": kappa, "rows": rows, "Cr_star": None, "Cr_star_error": None, "bracket": None}
    if rows[0]["status"] not in STICKS:
        out["status"] = "no_sticking" if rows[0]["status"] == "slips" else "undetermined"
        return out
    lo, hi = 0.0, None
    for Cr in spec.ladder:
        r = point(Cr)
        rows.append(r)
        if r["status"] == "solver_failed":
            out["status"] = "undetermined"
            return _sorted(out)
        if r["status"] not in STICKS:
            hi = Cr
            break
        lo = Cr
    if hi is None:
        out["status"] = "beyond_ladder"
        return _sorted(out)
    for _ in range(spec.bisections):
        mid = 0.5 * (lo + hi)
        r = point(mid)
        rows.append(r)
        if r["status"] == "solver_failed":
            break
        lo, hi = (mid, hi) if r["status"] in STICKS else (lo, mid)
    out.update(status="bracketed", bracket=[lo, hi], Cr_star=0.5 * (lo + hi), Cr_star_error=0.5 * (hi - lo))
    return _sorted(out)


def _sorted(curve):
    curve["rows"].sort(key=lambda r: r["Cr"])
    return curve


def _fmt(row) -> str:
    if row["lambda_s"] is None:
        return "–"
    e = row["lambda_s_error"]
    return f"{row['lambda_s']:.5g}" + ("" if e is None else f" ± {e:.2g}")


def write(doc: dict, out_dir, si=None) -> list:
    """phase.csv, phase.json and phase.png into `out_dir`; `si` (a ``params.Case``): the SI columns
    (c_r [Pa], U_s [m/s]) and SI axes."""
    from pathlib import Path
    from ..storage import atomic_write, json_text
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    head = ["kappa", "Cr", "lambda_s", "lambda_s_error", "status"] + (["c_r_Pa", "U_s_m_per_s", "U_s_error"]
                                                                       if si is not None else [])
    lines = [",".join(head)]
    for c in doc["curves"]:
        for r in c["rows"]:
            cells = [f"{c['kappa']:g}", f"{r['Cr']:.6g}", _num(r["lambda_s"]), _num(r["lambda_s_error"]), r["status"]]
            if si is not None:
                cells += [f"{si.c_r_of(r['Cr']):.6g}", _num(None if r["lambda_s"] is None else si.U_of(r["lambda_s"])),
                          _num(None if r["lambda_s_error"] is None else si.U_of(r["lambda_s_error"]))]
            lines.append(",".join(cells))
    atomic_write(out / "phase.csv", "\n".join(lines) + "\n")
    atomic_write(out / "phase.json", json_text(doc))
    from .figures import phase_figure
    phase_figure(doc, out / "phase.png", si)
    return [out / "phase.csv", out / "phase.json", out / "phase.png"]


def _num(v) -> str:
    return "" if v is None or not np.isfinite(v) else f"{v:.6g}"
