"""Off-screen pictures of a state with pyvista (VTK): the film fields as
coloured maps, the particle surface H (the gap, lifted off the wall plane)
coloured by the film pressure, and the pore pressure in a clipped 3D cap with
the base coloured by the pore inflow V.

Rendering is headless (``off_screen``; without a display VTK warns "bad X
server connection", harmless, and renders with EGL/Mesa) and runs in a child
process importing pyvista and numpy only: in a process that has loaded
dolfinx's C++ library VTK 9.7's Mesa rendering aborts with std::bad_alloc, so
``film_pictures`` and ``pore_picture`` hand their arrays to
``python -c "…render._worker(job)"`` through a temporary .npz file.
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from .vtk import FILM_FIELDS, UNITS, film_mesh


# -- the parent side: what fem_slip calls --------------------------------------------
def film_pictures(fields: dict, out_dir, title: str = "") -> list[Path]:
    """film_fields.png (P, H, U_Z, P_r, V maps) and surface.png (the particle
    surface coloured by P) in out_dir, from full-domain fields (X, Y, …)."""
    out = Path(out_dir)
    paths = [out / "film_fields.png", out / "surface.png"]
    _run("film", paths, title, **{k: np.asarray(fields[k]) for k in ("X", "Y", *FILM_FIELDS)})
    return paths


def pore_picture(points, cells, p_values, fields: dict | None, path, title: str = "") -> Path:
    """pore.png: the clipped cap coloured by p, the base by V (when `fields`)."""
    extra = {} if fields is None else {k: np.asarray(fields[k]) for k in ("X", "Y", *FILM_FIELDS)}
    _run("pore", [Path(path)], title, points=np.asarray(points), cells=np.asarray(cells),
         p=np.asarray(p_values), **extra)
    return Path(path)


def _run(kind, paths, title, **arrays):
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        job = Path(d) / "job.npz"
        np.savez(job, kind=kind, paths=np.array([str(p) for p in paths]), title=title, **arrays)
        code = "import sys; from fem_slip.io import render; render._worker(sys.argv[1])"
        proc = subprocess.run([sys.executable, "-c", code, str(job)], capture_output=True, text=True)
    if proc.returncode != 0 or not all(p.exists() for p in paths):
        tail = [ln for ln in proc.stderr.splitlines() if "WARN" not in ln][-3:]
        raise RuntimeError(f"rendering {kind} pictures failed (exit {proc.returncode}): " + " | ".join(tail))


def _worker(job_file):
    with np.load(job_file) as f:
        job = {k: f[k] for k in f.files}
    kind, paths, title = str(job.pop("kind")), [str(p) for p in job.pop("paths")], str(job.pop("title"))
    if kind == "film":
        film_maps(job, paths[0], title)
        surface(job, paths[1], title=title)
    else:
        base = job if "V" in job else None
        pore(job["points"], job["cells"], job["p"], base, paths[0], title=title)


# -- the child side: drawing ------------------------------------------------------------

WINDOW = (1200, 800)


def _pv():
    import pyvista as pv
    pv.OFF_SCREEN = True
    return pv


def _film_grid(pv, fields, z=None):
    points, quads = film_mesh(fields["X"], fields["Y"])
    if z is not None:
        points = points.copy()
        points[:, 2] = np.ravel(z)
    cells = np.hstack([np.full((quads.shape[0], 1), 4), quads]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(quads.shape[0], pv.CellType.QUAD, dtype=np.uint8), points)
    for k in FILM_FIELDS:
        grid.point_data[k] = np.ravel(fields[k]).astype(float)
    return grid


def film_maps(fields: dict, path, title: str = "") -> Path:
    """P, H, U_Z, P_r, V on the whole Ω₂, one coloured map each (top view); an identically zero
    field (P_r at a neutral wall, V of an impermeable particle) gets none, the last panel says
    so. Name and unit are a caption above each map; its colour bar has no title (VTK draws a
    horizontal bar's title over its tick labels)."""
    pv = _pv()
    grid = _film_grid(pv, fields)
    drawn = [k for k in FILM_FIELDS if np.any(grid.point_data[k] != 0.0)]
    p = pv.Plotter(off_screen=True, shape=(2, 3), window_size=WINDOW)
    for n, k in enumerate(drawn):
        p.subplot(n // 3, n % 3)
        # scalar bars are keyed by title: distinct blank titles keep one bar per map
        p.add_mesh(grid.copy(), scalars=k, cmap="coolwarm" if k in ("P", "V") else "viridis",
                   scalar_bar_args={"title": " " * (n + 1), "vertical": False, "n_labels": 4,
                                    "fmt": "%.3g", "position_x": 0.15, "position_y": 0.03,
                                    "width": 0.7, "height": 0.08})
        p.add_text(f"{k} [{UNITS[k]}]", position="upper_edge", font_size=10)
        p.view_xy()
        p.camera.zoom(1.05)
    p.subplot(1, 2)
    zero = [k for k in FILM_FIELDS if k not in drawn]
    note = f"\n{', '.join(zero)} identically zero: not drawn" if zero else ""
    p.add_text((title or "film fields") + note, font_size=10)
    return _save(p, path)


def surface(fields: dict, path, extent: float = 1.6, exaggeration: float = 1.0, title: str = "") -> Path:
    """The particle surface near the contact (|X|, |Y| ≤ `extent`) at Z = `exaggeration` · H
    above the wall plane (the gap stretched to be visible), coloured by the film pressure P."""
    pv = _pv()
    X, Y = np.asarray(fields["X"]), np.asarray(fields["Y"])
    ix, iy = np.abs(X) <= extent + 1e-12, np.abs(Y) <= extent + 1e-12
    sub = {k: np.asarray(fields[k])[np.ix_(ix, iy)] for k in FILM_FIELDS}
    sub.update(X=X[ix], Y=Y[iy])
    grid = _film_grid(pv, sub, z=exaggeration * sub["H"])
    p = pv.Plotter(off_screen=True, window_size=WINDOW)
    p.add_mesh(grid, scalars="P", cmap="coolwarm", smooth_shading=True,
               scalar_bar_args=_vertical_bar("P [P_c]", 0.88))
    p.add_mesh(pv.Plane(center=(0, 0, 0), i_size=2 * extent, j_size=2 * extent), color="lightgray", opacity=0.5)
    p.add_text(title + f"  particle surface Z = {exaggeration:g} H over the wall, coloured by P "
               "(sliding towards +X)", font_size=9)
    e = extent
    p.camera_position = [(-1.5 * e, -3.5 * e, 2.5 * e), (0.0, 0.0, 0.2 * e), (0.0, 0.0, 1.0)]
    return _save(p, path)


def pore(points, cells, p_values, base_V: dict | None, path, extent: float = 4.0, title: str = "") -> Path:
    """The pore pressure p in the cap near the contact (the meshed half
    Y ≥ 0 within `extent`: its face on the symmetry plane Y = 0 shows the
    inside), P1 points and cells as ``fem.backend.p1_point_data``; below it
    the base plane coloured by the pore inflow V (film fields) when given."""
    pv = _pv()
    cells = np.asarray(cells)
    cap = pv.UnstructuredGrid(np.hstack([np.full((cells.shape[0], 1), 4), cells]).ravel(),
                              np.full(cells.shape[0], pv.CellType.TETRA, dtype=np.uint8), np.asarray(points))
    cap.point_data["p"] = p_values
    near = cap.clip_box([-extent, extent, -1.0, extent, -1.0, extent], invert=False)
    p = pv.Plotter(off_screen=True, window_size=WINDOW)
    p.add_mesh(near, scalars="p", cmap="coolwarm", scalar_bar_args=_vertical_bar("p [P_c]", 0.88))
    if base_V is not None:
        X, Y = np.asarray(base_V["X"]), np.asarray(base_V["Y"])
        ix, iy = np.abs(X) <= extent, (Y <= 1e-12) & (Y >= -extent)
        sub = {k: np.asarray(base_V[k])[np.ix_(ix, iy)] for k in FILM_FIELDS}
        sub.update(X=X[ix], Y=Y[iy])
        base = _film_grid(pv, sub, z=np.full(sub["V"].size, -0.05))
        p.add_mesh(base, scalars="V", cmap="PiYG",
                   scalar_bar_args=_vertical_bar("V [V_c] (base, Y < 0)", 0.70))
    p.add_text(title + "  pore pressure p in the cap (symmetry plane Y = 0 in front), base inflow V",
               font_size=9)
    p.camera_position = [(2.0, -3.2 * extent, 0.8 * extent), (0.0, 0.0, 0.6 * extent), (0.0, 0.0, 1.0)]
    return _save(p, path)


def _vertical_bar(title, x) -> dict:
    """A vertical colour bar at `x` (fraction of the window): its title above the bar, the tick
    labels beside it, never meeting (a horizontal bar draws its title over its labels)."""
    return {"title": title, "vertical": True, "position_x": x, "position_y": 0.3, "height": 0.45,
            "width": 0.05, "fmt": "%.3g", "n_labels": 5}


def _save(p, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    p.screenshot(str(path))
    p.close()
    return path
