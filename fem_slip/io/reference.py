"""Reference solutions from elsewhere (a BEM code, another solver) for
``compare-bem --bem-file`` — read from

* ``.npz`` in the ``fields.npz`` format (``files.load_fields``: X, Y and
  fields on the rectilinear points X × Y);
* any mesh format meshio reads (``.vtu``, ``.vtk``, ``.xdmf``/``.xmf``, …)
  with point data ``P`` and/or ``V`` on points in the film plane Z = 0 (any
  point set: scattered points, the nodes of any mesh);
* ``.csv`` with a header ``X,Y,P[,V]`` (any column order, extra columns
  ignored), one point per row.

Units: X, Y in r0, P in P_c, V in V_c (docs/formulation.md §1). The points lie
inside Ω₂ (a reference on the half Y ≥ 0 is mirrored) and cover every film
node; values are interpolated piecewise-linearly (Delaunay; bilinearly for a
rectilinear ``.npz``) onto the film nodes.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..params import ParameterError
from .files import load_fields

FIELDS = ("P", "V")
SCALARS = ("H_min", "F_D", "F_L", "Q")


class Reference:
    """Reference fields at points (x, y) of the film plane."""

    def __init__(self, x, y, fields: dict, scalars: dict | None = None, source: str = "reference",
                 rectilinear: dict | None = None):
        self.x, self.y = np.asarray(x, float), np.asarray(y, float)
        self.fields = {k: np.asarray(v, float) for k, v in fields.items()}
        self.scalars = dict(scalars or {})
        self.source = source
        self._rect = rectilinear            # {"X": …, "Y": …, name: (nx, ny)} for an .npz grid
        if not self.fields:
            raise ParameterError(f"{source}: has none of the fields {', '.join(FIELDS)} (point data P and/or V)")

    @classmethod
    def read(cls, path) -> "Reference":
        path = Path(path)
        if not path.exists():
            raise ParameterError(f"bem-file={str(path)!r} does not exist")
        suffix = path.suffix.lower()
        if suffix == ".npz":
            try:
                return cls.from_fields(load_fields(path), str(path))
            except (OSError, ValueError, KeyError) as e:
                msg = str(e) if str(path) in str(e) else f"{path}: not a fields.npz file ({e})"
                raise ParameterError(msg.splitlines()[0]) from None
        if suffix == ".csv":
            return cls._read_csv(path)
        return cls._read_mesh(path)

    @classmethod
    def from_fields(cls, d: dict, source: str = "reference") -> "Reference":
        """From the ``fields.npz`` layout: X (nx,), Y (ny,), (nx, ny) fields and
        optional scalars — e.g. ``{**res.full_fields(), **res.observable_dict()}``."""
        XX, YY = np.meshgrid(d["X"], d["Y"], indexing="ij")
        fields = {k: np.asarray(d[k]).ravel() for k in FIELDS if k in d}
        return cls(XX.ravel(), YY.ravel(), fields, {k: float(d[k]) for k in SCALARS if k in d}, source,
                   rectilinear=d)

    @classmethod
    def _read_csv(cls, path):
        try:
            data = np.genfromtxt(path, delimiter=",", names=True, dtype=float, encoding="utf-8")
        except ValueError as e:          # numpy's message spans lines: its first one says where
            lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
            first = next((ln for ln in lines if ln.startswith("Line #")), lines[0] if lines else "")
            raise ParameterError(f"{path}: not a CSV table with a header X,Y,P[,V] ({first})") from None
        names = data.dtype.names or ()
        if "X" not in names or "Y" not in names:
            raise ParameterError(f"{path}: the CSV header must name columns X and Y (found: {', '.join(names)})")
        data = np.atleast_1d(data)
        return cls(data["X"], data["Y"], {k: data[k] for k in FIELDS if k in names}, {}, str(path))

    @classmethod
    def _read_mesh(cls, path):
        import contextlib
        import io

        import meshio
        try:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                m = meshio.read(path)          # (its own complaints would come before ours)
        except (Exception, SystemExit) as e:   # meshio raises several types, and its VTU reader sys.exit(1)s
            why = f"{type(e).__name__}: {e}" if not isinstance(e, SystemExit) else "not a readable mesh file"
            raise ParameterError(f"{path}: meshio cannot read it ({why})") from None
        pts = np.asarray(m.points, float)
        z = pts[:, 2] if pts.shape[1] > 2 else np.zeros(len(pts))
        scale = max(1.0, np.abs(pts[:, :2]).max())
        if np.abs(z).max() > 1e-8 * scale:
            raise ParameterError(f"{path}: points must lie in the film plane Z = 0 "
                                 f"(max |Z| = {np.abs(z).max():.3g})")
        fields = {k: np.asarray(m.point_data[k], float).ravel() for k in FIELDS if k in m.point_data}
        if not fields:
            raise ParameterError(f"{path}: has none of the point data {', '.join(FIELDS)} "
                                 f"(found: {', '.join(m.point_data) or 'none'})")
        return cls(pts[:, 0], pts[:, 1], fields, {}, str(path))

    # -- interpolation onto the film nodes ---------------------------------------------
    def check_domain(self, L: float):
        """Raise ParameterError if reference points lie outside Ω₂ = [−L, L]²."""
        tol = 1e-9 * L
        out = (np.abs(self.x) > L + tol) | (np.abs(self.y) > L + tol)
        if out.any():
            raise ParameterError(f"{self.source}: {out.sum()} of {out.size} reference points lie outside the "
                                 f"film domain [-{L:g}, {L:g}]^2 (e.g. X={self.x[out][0]:g}, Y={self.y[out][0]:g})")

    def check_covers(self, X, Y):
        """Raise ParameterError (one line) unless every field can be interpolated
        onto the film nodes X × Y — checked before a solve, from the grid alone."""
        self.check_domain(max(abs(X[0]), abs(X[-1])))
        for name in self.fields:
            self.on(name, X, Y)

    def on(self, name: str, X, Y) -> np.ndarray:
        """Field `name` at the film nodes X × Y (1D node coordinates), (nx, ny)."""
        if name not in self.fields:
            raise ParameterError(f"{self.source}: has no field {name!r}")
        XX, YY = np.meshgrid(X, Y, indexing="ij")
        if self._rect is not None:
            from scipy.interpolate import RegularGridInterpolator
            r = self._rect
            f = RegularGridInterpolator((r["X"], r["Y"]), r[name], bounds_error=False, fill_value=None)
            return f(np.column_stack([XX.ravel(), YY.ravel()])).reshape(XX.shape)
        from scipy.interpolate import LinearNDInterpolator
        from scipy.spatial import QhullError, cKDTree
        x, y, v = self.x, self.y, self.fields[name]
        if y.min() >= -1e-12 * max(1.0, np.abs(y).max()):       # a half-domain reference: mirror it
            x, y, v = np.concatenate([x, x]), np.concatenate([y, -y]), np.concatenate([v, v])
        pts = np.column_stack([x, y])
        q = np.column_stack([XX.ravel(), YY.ravel()])
        try:
            out = LinearNDInterpolator(pts, v)(q)
        except QhullError as e:          # too few or collinear points: Qhull's multi-line report, in one line
            raise ParameterError(f"{self.source}: its {len(self.x)} point(s) cannot be triangulated "
                                 f"(Qhull: {str(e).strip().splitlines()[0]}); the reference must cover the "
                                 "film domain with points spread in X and Y") from None
        miss = ~np.isfinite(out)
        if miss.any():                     # nodes on the hull up to round-off: the coincident point
            dist, idx = cKDTree(pts).query(q[miss])
            ok = dist <= 1e-9 * max(1.0, np.abs(pts).max())
            vals = out[miss]
            vals[ok] = v[idx[ok]]
            out[miss] = vals
            if not ok.all():
                raise ParameterError(f"{self.source}: {int((~ok).sum())} film nodes lie outside the "
                                     f"reference's point set (e.g. X={q[miss][~ok][0, 0]:g}, "
                                     f"Y={q[miss][~ok][0, 1]:g}); the reference must cover the film domain")
        return out.reshape(XX.shape)
