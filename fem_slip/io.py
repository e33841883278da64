"""Output: the film fields on a full-domain Q1 mesh as XDMF (ParaView), the 3D
pore pressure, and the atomic file writer every result file goes through."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from dolfinx import fem

from . import _dolfinx as dfx
from .film import grid_node_of_dof


def atomic_write(path: Path, data):
    """Write `data` (str, bytes, or a function writing to a binary file) to
    `path` through a temporary file in the same directory and a rename, so a
    killed run leaves the old file or the new one, never half of one."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


def write_film_xdmf(path: Path, fields: dict) -> Path:
    """Write point fields (arrays of shape (len(X), len(Y))) on the uniform
    rectangle spanned by fields['X'], fields['Y']."""
    X, Y = fields["X"], fields["Y"]
    msh = dfx.rectangle_quads(X[0], X[-1], Y[0], Y[-1], X.size - 1, Y.size - 1)
    space = dfx.lagrange_space(msh, 1)
    node = grid_node_of_dof(space, X[0], Y[0], X[1] - X[0], Y.size)
    functions = []
    for name in ("P", "H", "U_Z", "P_r", "V"):
        f = fem.Function(space, name=name)
        f.x.array[:] = np.ravel(fields[name])[node]
        functions.append(f)
    dfx.write_xdmf(path, msh, functions)
    return Path(path)


def write_pore_xdmf(path: Path, p) -> Path:
    """Write the 3D pore pressure p (P1 or P2 Function) as a P1 point field."""
    space = dfx.lagrange_space(p.function_space.mesh, 1)
    q = fem.Function(space, name="p")
    q.interpolate(p)
    dfx.write_xdmf(path, space.mesh, [q])
    return Path(path)
