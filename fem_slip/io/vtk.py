"""VTK output through meshio: one ``film.vtu`` per state (the whole Ω₂ as one
quadrilateral mesh with point data P, H, U_Z, P_r, V), ``pore.vtu`` (the 3D
pore pressure p on the cap's tetrahedra, interpolated to P1) and ``.pvd``
collections that step through a sweep in ParaView or pyvista.

Units of the point data (docs/formulation.md §1) are written beside each
file as ``<name>.units.json``; the geometry is in r0 (Z = 0 for the film)."""
from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..storage import atomic_write, json_text

FILM_FIELDS = ("P", "H", "U_Z", "P_r", "V")
UNITS = {"P": "P_c", "H": "h0", "U_Z": "h0", "P_r": "G_p (h0/R)^1/2", "V": "V_c", "p": "P_c",
         "X, Y, Z": "r0"}


def film_mesh(X, Y):
    """(points (nx·ny, 3), quads) of the rectilinear grid X × Y, node (i, j) at
    index i·ny + j (the order of the (nx, ny) field arrays)."""
    XX, YY = np.meshgrid(X, Y, indexing="ij")
    points = np.column_stack([XX.ravel(), YY.ravel(), np.zeros(XX.size)])
    ny = Y.size
    i, j = np.meshgrid(np.arange(X.size - 1), np.arange(ny - 1), indexing="ij")
    n0 = (i * ny + j).ravel()
    quads = np.column_stack([n0, n0 + ny, n0 + ny + 1, n0 + 1])     # counter-clockwise
    return points, quads


def _write(path: Path, points, cells, point_data: dict, units: dict | None) -> Path:
    # meshio on first use: a solve that writes no VTK does not import it (~0.05 s)
    import meshio
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)        # meshio picks the format by suffix
    meshio.write(tmp, meshio.Mesh(points, cells, point_data=point_data))
    tmp.replace(path)
    if units is not None:
        write_units(path.with_suffix(".units.json"), units)
    return path


def write_units(path, units: dict) -> Path:
    return atomic_write(Path(path), json_text(units))


FILM_UNITS = {k: UNITS[k] for k in (*FILM_FIELDS, "X, Y, Z")}


def write_film_vtu(path, fields: dict, units: bool = True) -> Path:
    """`fields`: X (nx,), Y (ny,) and (nx, ny) arrays P, H, U_Z, P_r, V on the whole Ω₂
    (``Result.full_fields``); `units`: also write <name>.units.json (one for a time series)."""
    points, quads = film_mesh(fields["X"], fields["Y"])
    data = {k: np.ravel(fields[k]).astype(float) for k in FILM_FIELDS}
    return _write(path, points, [("quad", quads)], data,
                  FILM_UNITS if units else None)


def write_pore_vtu(path, p) -> Path:
    """The 3D pore pressure p (a P1 or P2 Function on the cap) as P1 point data."""
    from ..fem import backend as fx       # here, not above: the renderer imports this module without dolfinx
    points, cells, values = fx.p1_point_data(p)
    return _write(path, points, [("tetra", cells)], {"p": values},
                  {"p": UNITS["p"], "X, Y, Z": "r0"})


def write_pvd(path, entries) -> Path:
    """A ParaView collection: entries (timestep, file relative to `path`'s
    folder). A sweep uses the step index as timestep and names λ in the file."""
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">', "  <Collection>"]
    for t, f in entries:
        lines.append(f'    <DataSet timestep="{t}" group="" part="0" file={quoteattr(str(f))}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    return atomic_write(Path(path), "\n".join(lines))


def write_quadtree_vtu(path, grid, node_fields: dict, units: bool = True) -> Path:
    """film.vtu of a quadtree film grid: its leaves as quadrilaterals (hanging vertices carry
    the interpolated value, so ParaView's bilinear cells show the Q1 field exactly), mirrored
    to the whole Ω₂ for the symmetric half. `node_fields`: flat nodal arrays P, H, U_Z, P_r, V."""
    xy = grid.vertex_xy
    cv = grid.cell_vertices[:, [0, 1, 3, 2]]                       # counter-clockwise
    vals = {k: grid.T @ np.ravel(node_fields[k]).astype(float) for k in FILM_FIELDS}
    pts = np.column_stack([xy, np.zeros(len(xy))])
    quads = cv
    if grid.symmetric:
        mirror = pts * np.array([1.0, -1.0, 1.0])
        pts = np.vstack([pts, mirror])
        quads = np.vstack([cv, cv[:, ::-1] + len(xy)])             # mirrored cells keep their orientation
        vals = {k: np.concatenate([v, v]) for k, v in vals.items()}
    return _write(path, pts, [("quad", quads)], vals, FILM_UNITS if units else None)
