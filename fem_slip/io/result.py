"""The outcome of a solve: fields on the film grid, observables and the solver
report, with JSON / NPZ / VTK output.

Units (docs/formulation.md §1): X, Y in r0; H, U_Z in h0; P in P_c; P_r in elastic
units G_p h0^{1/2}/R^{1/2} (λ P is the film load in the same units); V in V_c;
F_D, F_L in 6 η R U; Q in V_c r0²."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..model.grid import FilmGrid, lam_res
from ..model.observables import Observables
from ..params import State
from ..solvers.report import SolverReport
from ..storage import atomic_write, json_text
from .files import write_film_xdmf
from .vtk import FILM_FIELDS as FIELDS, write_film_vtu, write_quadtree_vtu

# λ / λ_res(h) above which a neutral-wall H_min is within ~10–20 % of the grid-converged value
# (bench_weak_flow.py, bench_presets.py: 17 % at λ = 7 λ_res on `default`, 3 % at 70, 50 % at 2)
H_MIN_RESOLVED = 10.0
# H_min farther out than this fraction of the half-width L: the film domain truncates the state
# (L = 3: the minimum sits at X = −1.65 for λ = 1, −1.8 … −1.9 for λ = 2, −2.4 for λ = 10, on the edge for λ = 100)
EDGE = 0.75
RESAMPLE_N = 512     # quadtree fields in fields.npz/XDMF/PNG: at most 2·512 + 1 points per side


@dataclass
class Result:
    state: State
    grid: FilmGrid
    report: SolverReport
    observables: Observables
    P: np.ndarray          # (nx, ny) on the grid (Y ≥ 0 half if grid.symmetric)
    H: np.ndarray
    U_Z: np.ndarray
    P_r: np.ndarray
    V: np.ndarray
    wall_time_s: float     # solver time: excludes start-up and form compilation
    n_unknowns: int
    darcy: object = None   # DarcyInfo of the pore-flow map (None for κ̄ = 0)
    last_converged: "Result | None" = None   # non-converged path: its last converged state
    error_estimate: dict | None = None       # accuracy= runs: estimated relative errors
    accuracy: dict | None = None             # accuracy= runs: request, reached, levels
    si: dict | None = None                   # a physical case: observables in SI and the scales
    # status `sticks` (``workflows.state``): λ_s, its estimate and how the branch ends; the fields
    # are then the branch end, the slipping state nearest to sticking, at its own λ
    sticking: dict | None = None
    pore_map: object = field(default=None, repr=False, compare=False)   # the FEM map (pore.vtu/png), not saved

    @property
    def refined(self) -> bool:
        """True on a quadtree (adaptive) grid: fields are flat node arrays."""
        return not isinstance(self.grid, FilmGrid)

    @property
    def mesh(self) -> dict:
        """nodes, h_min, h_max, levels of the film grid."""
        g = self.grid
        if self.refined:
            m = g.mesh_info
            return {k: m[k] for k in ("nodes", "cells", "h_min", "h_max", "levels")}
        return {"nodes": int(g.size), "cells": int((g.nx - 1) * (g.ny - 1)), "h_min": float(g.h),
                "h_max": float(g.h), "levels": 1}

    @property
    def converged(self) -> bool:
        return self.report.converged

    @property
    def status(self) -> str:
        return self.report.status

    @property
    def answered(self) -> bool:
        """True when this is the state's answer: converged to the request, or `sticks`."""
        return self.report.status == "sticks" or (self.converged and self.report.status == "converged")

    def __getattr__(self, name):
        # H_min, F_D, F_L, Q … straight from the observables
        obs = self.__dict__.get("observables")
        if obs is not None and hasattr(obs, name):
            return getattr(obs, name)
        raise AttributeError(name)

    def full_fields(self) -> dict[str, np.ndarray]:
        """X, Y (1D) and every field on the whole Ω₂ (mirrored if symmetric); on a quadtree
        resampled exactly (Q1 evaluation) on a rectilinear grid of spacing max(h_min, L/RESAMPLE_N)."""
        g = self.grid
        if self.refined:
            return self._resampled()
        whole = (lambda a: np.concatenate([a[:, :0:-1], a], axis=1)) if g.symmetric else (lambda a: a.copy())
        Y = np.concatenate([-g.y[:0:-1], g.y]) if g.symmetric else g.y.copy()
        return {"X": g.x.copy(), "Y": Y, **{f: whole(getattr(self, f)) for f in FIELDS}}

    def _resampled(self) -> dict[str, np.ndarray]:
        g = self.grid
        n = min(g.n0 * 2**g.depth, RESAMPLE_N)
        X = np.linspace(-g.L, g.L, 2 * n + 1)
        Y = X.copy()                       # the whole Ω₂
        # symmetric: evaluated on Y ≥ 0 and mirrored (half the point location)
        Ye = Y[n:] if g.symmetric else Y
        XX, YY = np.meshgrid(X, Ye, indexing="ij")
        values = g.evaluate(XX.ravel(), YY.ravel(), [getattr(self, f) for f in FIELDS])
        whole = (lambda a: np.concatenate([a[:, :0:-1], a], axis=1)) if g.symmetric else (lambda a: a)
        return {"X": X, "Y": Y, **{f: whole(v.reshape(XX.shape)) for f, v in zip(FIELDS, values)}}

    def node_fields(self) -> dict[str, np.ndarray]:
        """The native nodal values (flat, node order) with node coordinates
        nodes_X, nodes_Y (the Y ≥ 0 half if symmetric)."""
        X, Y = self.grid.XY
        return {"nodes_X": np.ravel(X).copy(), "nodes_Y": np.ravel(Y).copy(),
                **{f"nodes_{f}": np.ravel(getattr(self, f)).copy() for f in FIELDS}}

    @property
    def warnings(self) -> list[str]:
        """Accuracy caveats of this state on its grid (empty when none apply)."""
        s, h, g = self.state, self.grid.h, self.grid
        out = []
        o = self.observables
        if max(abs(o.X_min), abs(o.Y_min)) >= EDGE * g.L:
            out.append(f"H_min lies at the edge of the film domain (X, Y) = ({o.X_min:g}, {o.Y_min:g}), "
                       f"L = {g.L:g}: the domain truncates this strong-flow state")
        if self.sticking is not None and not self.refined:
            out.append("lambda_s on film presets is biased high (the closing outlet constriction is a few grid steps "
                       "wide: refined values are 15-35 % lower); --accuracy (accuracy=) gives the refined value")
        if self.refined:
            if self.accuracy is not None and not self.accuracy["reached"]:
                out.append(f"the requested accuracy {self.accuracy['requested']:g} was not reached: "
                           f"see error_estimate ({self.report.message or 'level limit'})")
            return out
        lam_ok = H_MIN_RESOLVED * lam_res(h)
        if s.permeable or s.repulsive or s.lam >= lam_ok:
            return out
        return out + [f"H_min is under-resolved on this grid (h = {h:.3g}): the outlet constriction "
                f"at a neutral wall needs lam >= {lam_ok:.2g} for H_min within ~10-20 %; "
                f"H(0,0) and the forces converge much faster (README: weak flow)"]

    def observable_dict(self) -> dict:
        o = self.observables
        return {"H_min": o.H_min, "F_D": o.F_D, "F_L": o.F_L, "Q": o.Q}

    def to_dict(self) -> dict:
        s, r, o = self.state, self.report, self.observables
        return {
            "params": {"lam": s.lam, "kappa": s.kappa, "Cr": s.Cr, "Lr": s.Lr,
                       "R_over_h0": s.R_over_h0},
            "converged": r.converged, "status": r.status, "residual": r.residual,
            "iterations": r.iterations, "continuation_steps": r.continuation_steps,
            "factorizations": r.factorizations, "linear_iterations": r.linear_iterations,
            "lam_reached": r.lam_reached, "lam_critical": r.lam_critical, "solver": r.solver,
            "message": r.message,
            # sticks: `params` and the fields are the branch end's (at its own λ), lam_requested the state's
            **({} if self.sticking is None else {"lam_requested": self.sticking["lam_requested"],
                                                 "sticking": self.sticking}),
            "wall_time_s": self.wall_time_s,
            **asdict(o),
            "preset": self.grid.name,
            "grid": ({"kind": "quadtree", "L": self.grid.L, "n0": self.grid.n0, "h": self.grid.h,
                      "symmetric": self.grid.symmetric} if self.refined else
                     {"L": self.grid.L, "n": self.grid.n, "h": self.grid.h, "symmetric": self.grid.symmetric}),
            "mesh": self.mesh, "error_estimate": self.error_estimate, "accuracy": self.accuracy,
            "n_unknowns": self.n_unknowns, "warnings": self.warnings,
            "darcy": None if self.darcy is None else asdict(self.darcy),
            "units": {"lengths X,Y": "r0", "H, U_Z": "h0", "P": "P_c", "P_r": "G_p (h0/R)^1/2",
                      "V": "V_c", "F_D, F_L": "6 eta R U", "Q": "V_c r0^2"},
            # only for a physical case (--si): H_min [m], F_D, F_L [N], Q [m³/s], scales [SI]
            **({} if self.si is None else {"si": self.si}),
        }

    def to_json(self) -> str:
        return json_text(self.to_dict(), indent=2)

    def save(self, out_dir) -> list[Path]:
        """Write result.json and fields.npz (atomically) for a converged result."""
        out = self._out(out_dir, "save")
        native = self.node_fields() if self.refined else {}
        # uncompressed, as the sweeps' states: deflating float64 fields halves the file (a refined
        # state's 43 MB) at 0.9 s, a tenth of a 10 s solve; writing it takes 0.1 s
        atomic_write(out / "fields.npz", lambda f: np.savez(
            f, **self.full_fields(), **native, **{k: np.float64(v) for k, v in self.observable_dict().items()}))
        atomic_write(out / "result.json", self.to_json())
        return [out / "result.json", out / "fields.npz"]

    def _out(self, out_dir, verb="write") -> Path:
        """`out_dir`, created, for a converged result's files (RuntimeError for a non-converged one;
        `sticks`: the branch end's converged fields)."""
        if not (self.converged or self.report.status == "sticks"):
            raise RuntimeError(f"refusing to {verb} a non-converged state as a result")
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        return out

    def write_vtk(self, out_dir) -> Path:
        """film.vtu: the whole Ω₂ as one quadrilateral mesh with point data
        P, H, U_Z, P_r, V (units in film.units.json), for ParaView/pyvista."""
        if self.refined:
            return write_quadtree_vtu(self._out(out_dir) / "film.vtu", self.grid,
                                      {f: np.ravel(getattr(self, f)) for f in FIELDS})
        return write_film_vtu(self._out(out_dir) / "film.vtu", self.full_fields())

    def write_xdmf(self, out_dir) -> Path:
        """film.xdmf (+ .h5), written by dolfinx: the mesh and one function per field."""
        return write_film_xdmf(self._out(out_dir) / "film.xdmf", self.full_fields())

    def render(self, out_dir) -> list[Path]:
        """Off-screen PNGs (pyvista): film_fields.png (coloured maps) and
        surface.png (the particle surface coloured by P)."""
        from .render import film_pictures
        s = self.state
        return film_pictures(self.full_fields(), self._out(out_dir), f"lam={s.lam:g} kappa={s.kappa:g} Cr={s.Cr:g}")
