"""Elastic half-space deflection (E) by quadrature with exact influence coefficients.

    U_Z(X, Y) = ∬ q(Ξ, Θ) / sqrt((X−Ξ)² + (Y−Θ)²) dΞ dΘ,   q = λ P + P_r,

lengths in units of r0, U_Z in units of h0, q in elastic units G_p h0^{1/2} / R^{1/2}
(docs/formulation.md §3). The load q is represented by its **bilinear** (Q1) interpolant
on the uniform film grid – exactly the film's finite-element pressure – so the
influence coefficient of node j on node i is the exact integral of the Q1 hat
function of node j against 1/r. With the closed-form rectangle integrals below
the only error of (E) is the interpolation error of q.

The coefficients depend only on the node offset (i − j), so U_Z = K q is a
discrete 2D convolution, applied by a zero-padded (non-periodic) FFT in
O(N log N). A dense matrix (for Jacobians and for the direct-summation check) is
available on the half grid Y ≥ 0 with the mirror image added (Y → −Y symmetry).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import functools
import os

from scipy.fft import irfft2, next_fast_len, rfft2
from .quadtree import MAX_DEPTH

# FFT threads: the 2D transforms split their 1D transforms over threads with
# the same arithmetic per transform (results do not depend on it)
FFT_WORKERS = max(1, min(4, os.cpu_count() or 1))
# below this many points a 2D transform runs on one thread: starting the others costs more than
# they save (a 90 × 120 tile's pair: 0.14 ms on one thread, 0.27 ms on two)
SMALL_FFT = 40_000


def spectrum(hats: dict, single: bool) -> np.ndarray:
    """A kernel's transform in the precision of the product: `hats` holds the double one under
    False; the complex64 copy is made on first use under True (and kept)."""
    if single not in hats:
        hats[single] = hats[False].astype(np.complex64)
    return hats[single]


def as_load(q: np.ndarray, single: bool) -> np.ndarray:
    """The load in the product's precision (float32: the FFTs and the kernel product 2–3× faster,
    relative error ~4e-7 of max |U_Z| on the nested boxes; for Jacobian products inside GMRES,
    whose forcing floor is 1e-5)."""
    return np.asarray(q, np.float32) if single else q


def fft_workers(shape) -> int:
    """Threads for a real 2D transform of `shape` (the result does not depend on them)."""
    return FFT_WORKERS if shape[0] * shape[1] >= SMALL_FFT else 1


def _xlog(a, b):
    """a * ln(b + sqrt(a² + b²)) with the a-only part dropped (cancels in the
    corner double difference); a * asinh(b/|a|) and 0 at a = 0."""
    a, b = np.broadcast_arrays(a, b)
    out = np.zeros(a.shape)
    nz = a != 0
    out[nz] = a[nz] * np.arcsinh(b[nz] / np.abs(a[nz]))
    return out


def _monomial_antiderivatives(x, y):
    """Antiderivatives F with ∂²F/∂x∂y = m/r for the monomials m = 1, x, y, xy.

    r = sqrt(x² + y²). Love (1929) for m = 1; the others follow by direct
    integration. Terms depending on one variable only are dropped: they cancel
    in the rectangle's corner double difference."""
    r = np.hypot(x, y)
    f1 = _xlog(x, y) + _xlog(y, x)
    fx = 0.5 * y * r + 0.5 * x * _xlog(x, y)
    fy = 0.5 * x * r + 0.5 * y * _xlog(y, x)
    fxy = r**3 / 3.0
    return f1, fx, fy, fxy


def _rect_integrals(x1, x2, y1, y2):
    """∬ m / r over [x1, x2] × [y1, y2] for m = 1, x, y, xy (field point at 0)."""
    c22 = _monomial_antiderivatives(x2, y2)
    c12 = _monomial_antiderivatives(x1, y2)
    c21 = _monomial_antiderivatives(x2, y1)
    c11 = _monomial_antiderivatives(x1, y1)
    return [a - b - c + d for a, b, c, d in zip(c22, c12, c21, c11)]


# beyond this offset radius (in grid steps) the kernel is its multipole series: the closed
# form's corner differences lose digits as ~ρ⁴ (relative error 6e-8 at ρ = 64, 4e-4 at 512,
# 4e-3 at 1000), the series' truncation error is O(ρ⁻⁶) (1e-9 at ρ = 16)
SERIES_RADIUS = 24.0


def unit_kernel(m, n) -> np.ndarray:
    """Q1 influence coefficient of unit grid spacing at integer node offsets
    (m, n): ∬ φ(Ξ, Θ) / |(m, n) − (Ξ, Θ)|, φ the bilinear hat of the origin.

    On a grid of spacing h the coefficient is h · unit_kernel (scaling). Closed
    form (``_rect_integrals``) for ρ = |(m, n)| < SERIES_RADIUS, else the
    multipole series of the hat, whose moments are ∫φ = 1, ∫Ξ²φ = 1/6,
    ∫Ξ⁴φ = 1/15, ∫Ξ²Θ²φ = 1/36 (odd ones vanish):

        1/ρ + 1/(12 ρ³) + 1/(120 ρ⁵) + 7 m² n² / (48 ρ⁹) + O(ρ⁻⁷),

    from Σ_k (−1)^k/k! ∫(ξ·∇)^k φ (1/r) with (∂x² + ∂y²)(1/r) = 1/r³ in the
    plane (1/r is harmonic in 3D)."""
    m = np.abs(np.asarray(m, float)); n = np.abs(np.asarray(n, float))
    m, n = np.broadcast_arrays(m, n)
    rho = np.hypot(m, n)
    out = np.empty(m.shape)
    far = rho >= SERIES_RADIUS
    r = rho[far]
    out[far] = 1 / r + 1 / (12 * r**3) + 1 / (120 * r**5) + 7 * (m[far] * n[far]) ** 2 / (48 * r**9)
    near = ~far
    if near.any():
        mm, nn = m[near], n[near]
        k = np.zeros(mm.shape)
        # the four cells around the source node; on each, φ = (α0 + α1 s)(β0 + β1 t) in source
        # coordinates (s, t); field point offset (m, n) → local coordinates x = s − m, y = t − n
        for sx in (-1.0, 1.0):
            for sy in (-1.0, 1.0):
                # cell [0, sx] × [0, sy]; φ = (1 − sx s)(1 − sy t)
                xa, xb = sorted((0.0, sx))
                ya, yb = sorted((0.0, sy))
                i1, ix, iy, ixy = _rect_integrals(xa - mm, xb - mm, ya - nn, yb - nn)
                a1, b1 = -sx, -sy
                a0 = 1.0 + a1 * mm   # (1 + a1 s) = a0 + a1 x
                b0 = 1.0 + b1 * nn
                k += a0 * b0 * i1 + a1 * b0 * ix + a0 * b1 * iy + a1 * b1 * ixy
        out[near] = k
    return out


def influence_kernel(nx: int, ny: int, h: float) -> np.ndarray:
    """Q1 influence coefficients k[m + nx−1, n + ny−1] = h · unit_kernel(m, n) for node offsets
    (m, n) ∈ (−(nx−1)…nx−1) × (−(ny−1)…ny−1) on a uniform grid of spacing h. Units: r0 (times a
    load in elastic units: U_Z in h0). Even in m and n: computed on the quadrant and mirrored."""
    k = h * unit_kernel(np.arange(nx)[:, None], np.arange(ny)[None, :])
    k = np.concatenate([k[:0:-1], k], axis=0)
    return np.concatenate([k[:, :0:-1], k], axis=1)


class ElasticOperator:
    """U_Z = K q on the nodes of a uniform nx × ny grid (full, both signs of Y); `apply` by a
    zero-padded FFT (linear convolution, no periodic images)."""

    def __init__(self, nx: int, ny: int, h: float):
        self.nx, self.ny, self.h = nx, ny, h
        self.kernel = influence_kernel(nx, ny, h)
        # padded size ≥ (2nx−1) × (2ny−1), rounded up to a 5-smooth FFT length (2·97 = 194
        # has the prime factor 97: four times slower); kernel centred by a circular shift
        self._shape = (next_fast_len(2 * nx - 1, real=True), next_fast_len(2 * ny - 1, real=True))
        kpad = np.zeros(self._shape)
        kpad[: 2 * nx - 1, : 2 * ny - 1] = self.kernel
        kpad = np.roll(kpad, (-(nx - 1), -(ny - 1)), axis=(0, 1))
        self._khat = {False: rfft2(kpad)}

    def apply(self, q: np.ndarray, single: bool = False) -> np.ndarray:
        """Deflection at all nodes for nodal loads q of shape (nx, ny); single: in float32
        (``as_load``)."""
        w = fft_workers(self._shape)
        qhat = rfft2(as_load(q, single), s=self._shape, workers=w)
        qhat *= spectrum(self._khat, single)
        return irfft2(qhat, s=self._shape, workers=w)[: self.nx, : self.ny]

    def direct(self, q: np.ndarray) -> np.ndarray:
        """Direct O(N²) summation of the same convolution (reference)."""
        nx, ny = self.nx, self.ny
        ii = np.arange(nx)
        jj = np.arange(ny)
        out = np.empty((nx, ny))
        for i in range(nx):
            for j in range(ny):
                out[i, j] = np.sum(self.kernel[np.ix_(nx - 1 + i - ii, ny - 1 + j - jj)] * q)
        return out

    def near(self, w: int) -> sp.csr_matrix:
        """The dense matrix's entries between nodes at most w grid steps apart in X and Y, sparse:
        the part of (E) a local (smoothing) preconditioner must see."""
        return _near(self.nx, self.ny, w, lambda a, b, j, j2: self.kernel[self.nx - 1 - a, self.ny - 1 - b])

    def dense(self) -> np.ndarray:
        """The full N × N matrix (row-major node order i * ny + j)."""
        i, j = np.divmod(np.arange(self.nx * self.ny), self.ny)
        return self.kernel[(self.nx - 1) + i[:, None] - i[None, :],
                           (self.ny - 1) + j[:, None] - j[None, :]]


class SymmetricElasticOperator:
    """(E) for loads symmetric in Y, on the half grid Y = 0, h, …, (ny−1) h: the mirror image
    is folded into the coefficients, so nothing of the lower half is stored."""

    def __init__(self, nx: int, ny: int, h: float):
        self.nx, self.ny, self.h = nx, ny, h
        self.full = ElasticOperator(nx, 2 * ny - 1, h)

    def mirror(self, f_half: np.ndarray) -> np.ndarray:
        """Half-grid field (nx, ny) → full grid (nx, 2ny−1), Y ascending."""
        return np.concatenate([f_half[:, :0:-1], f_half], axis=1)

    def apply(self, q_half: np.ndarray, single: bool = False) -> np.ndarray:
        return self.full.apply(self.mirror(q_half), single)[:, self.ny - 1:]

    def near(self, w: int) -> sp.csr_matrix:
        """Sparse window |Δi|, |Δj| ≤ w of the dense half-grid matrix (exact
        entries, mirror image included)."""
        k, cx, cy = self.full.kernel, self.nx - 1, 2 * self.ny - 2

        def value(a, b, j, j2):
            return k[cx - a, cy - b] + np.where(j2 > 0, k[cx - a, cy + j + j2], 0.0)
        return _near(self.nx, self.ny, w, value)

    def dense(self) -> np.ndarray:
        """N_half × N_half matrix (node order i * ny + j, j ≥ 0)."""
        nx, ny = self.nx, self.ny
        k = self.full.kernel
        cx, cy = nx - 1, 2 * ny - 2   # kernel centre
        i, j = np.divmod(np.arange(nx * ny), ny)
        di = cx + i[:, None] - i[None, :]
        mat = k[di, cy + j[:, None] - j[None, :]]
        mirror = k[di, cy + j[:, None] + j[None, :]]
        mirror[:, j == 0] = 0.0        # the Y = 0 row is its own image
        mat += mirror
        return mat


def _near(nx, ny, w, value):
    """Sparse N × N matrix with entry value(a, b, j, j2) between node (i, j) and
    source node (i + a, j + b) for |a|, |b| ≤ w."""
    i, j = np.divmod(np.arange(nx * ny), ny)
    rows, cols, vals = [], [], []
    wx, wy = min(w, nx - 1), min(w, ny - 1)
    for a in range(-wx, wx + 1):
        for b in range(-wy, wy + 1):
            i2, j2 = i + a, j + b
            ok = (i2 >= 0) & (i2 < nx) & (j2 >= 0) & (j2 < ny)
            rows.append(np.flatnonzero(ok))
            cols.append(i2[ok] * ny + j2[ok])
            vals.append(np.broadcast_to(value(a, b, j[ok], j2[ok]), rows[-1].shape))
    n = nx * ny
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


# -- the refined (quadtree) film grid ---------------------------------------------
def cell_vertex_integrals(xt, yt, x0, x1, y0, y1) -> np.ndarray:
    """(n, 4) ∬_cell N_v / |(xt, yt) − (Ξ, Θ)| in closed form for the four bilinear shape
    functions N_v of the rectangles [x0, x1] × [y0, y1] (vertex order (x0,y0), (x1,y0), (x0,y1), (x1,y1))."""
    I1, Ix, Iy, Ixy = _rect_integrals(x0 - xt, x1 - xt, y0 - yt, y1 - yt)
    a, b, c, d = x1 - xt, x0 - xt, y1 - yt, y0 - yt       # N ∝ (a − x or x − b)(c − y or y − d)
    area = (x1 - x0) * (y1 - y0)
    return np.stack([a * c * I1 - c * Ix - a * Iy + Ixy,
                     c * Ix - Ixy - b * c * I1 + b * Iy,
                     a * Iy - a * d * I1 - Ixy + d * Ix,
                     Ixy - d * Ix - b * Iy + b * d * I1], axis=1) / area[:, None]


def _unit_cell_integrals(dx, dy) -> np.ndarray:
    """``cell_vertex_integrals`` of the unit cell [0, 1]² at the targets
    (dx, dy) / 2^MAX_DEPTH (integer arrays), once per distinct target."""
    off = np.int64(1) << 30                        # |dx|, |dy| < 2^30 (offsets ≤ 2^(2 MAX_DEPTH + 6))
    key, inv = np.unique((dx + off) * (off << 1) + (dy + off), return_inverse=True)
    t = np.stack([key // (off << 1) - off, key % (off << 1) - off], axis=1) / float(2**MAX_DEPTH)
    z, o = np.zeros(len(key)), np.ones(len(key))
    return cell_vertex_integrals(t[:, 0], t[:, 1], z, o, z, o)[np.ravel(inv)]


def _rect_vertex_integrals(xt, yt, R) -> np.ndarray:
    """``cell_vertex_integrals`` at targets (xt, yt) over rectangles R = (x0, x1, y0, y1) rows.
    Squares of one side s whose offsets to the targets are whole multiples of s / 2^MAX_DEPTH
    (the root grid's strip at the root nodes) are s times the unit cell's at offset / s,
    evaluated once per distinct offset: ~100× fewer closed forms (0.4 s per process at n0 = 64)."""
    s = R[0, 1] - R[0, 0]
    if np.all(np.abs(R[:, 1] - R[:, 0] - s) <= 1e-12 * s) and np.all(np.abs(R[:, 3] - R[:, 2] - s) <= 1e-12 * s):
        scale = 2.0**MAX_DEPTH / s
        dx, dy = (xt - R[:, 0]) * scale, (yt - R[:, 2]) * scale
        ix, iy = np.rint(dx), np.rint(dy)
        if np.all(np.abs(dx - ix) < 1e-6) and np.all(np.abs(dy - iy) < 1e-6):
            return s * _unit_cell_integrals(ix.astype(np.int64), iy.astype(np.int64))
    return cell_vertex_integrals(xt, yt, *R.T)


STRIP_EXACT = 4     # root cells from ∂Ω₂ within which the strip correction is exact


def lagrange6(grid, x, y) -> sp.csr_matrix:
    """(points × nodes) 6 × 6-point Lagrange interpolation of a smooth field, even in Y, from the
    nodes of a uniform half grid (symmetric FilmGrid) at points ≥ 3 cells inside its boundary."""
    rows, cols, vals = [], [], []
    stencils = []
    for coord, lo in ((x, -grid.L), (y, 0.0)):
        t = (np.asarray(coord) - lo) / grid.h
        i = np.floor(t).astype(int)
        t -= i
        k = np.arange(-2, 4)
        w = np.ones((t.size, 6))
        for a in range(6):
            for b in range(6):
                if a != b:
                    w[:, a] *= (t - k[b]) / (k[a] - k[b])
        stencils.append((i[:, None] + k[None, :], w))
    (ix, wx), (iy, wy) = stencils
    iy = np.abs(iy)                                   # the mirror image below Y = 0
    n = x.size
    for a in range(6):
        for b in range(6):
            rows.append(np.arange(n))
            cols.append(ix[:, a] * grid.ny + iy[:, b])
            vals.append(wx[:, a] * wy[:, b])
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n, grid.size))


@functools.lru_cache(maxsize=2)
def lattice_operator(nx: int, ny: int, h: float, symmetric: bool):
    """The uniform operator of a quadtree's lattice, kept for the next grid of the same depth
    (refinements and continuation steps share it: its kernel costs seconds at 10⁶ lattice nodes)."""
    return (SymmetricElasticOperator if symmetric else ElasticOperator)(nx, ny, h)


class LatticeElastic:
    """(E) on a quadtree film grid (``quadtree.QuadGrid``), exact and by FFT.

    U_Z = S K_lattice Π q: Π the exact prolongation to the finest lattice
    (``grid.to_lattice``; a Q1 load on the quadtree is bilinear on every lattice
    cell), K_lattice the uniform operator (FFT), S the sampling at the nodes —
    no error beyond the Q1 load, at one FFT pair on the whole finest lattice
    (docs/refinement.md, The deflection on the quadtree).

    The boundary nodes' lattice hats reach h_f beyond ∂Ω₂ (an O(h) error: 2e-4
    of H_min at λ = 0.1 on `default`); that outside strip (rectangles h_f wide
    along the edges, plus the corner squares) is subtracted in closed form by a
    dense N × (boundary nodes) matrix (a few hundred columns: the boundary stays
    at the root spacing). `near` gives exact entries between nearby nodes from
    ``cell_vertex_integrals``, `dense` the whole matrix that way (small grids)."""

    def __init__(self, grid):
        self.grid = grid
        lat = grid.lattice
        self.op = lattice_operator(lat.nx, lat.ny, lat.h, grid.symmetric)
        self._Pi = grid.to_lattice
        self._S = grid.lattice_index
        self._shape = lat.shape
        self._bnodes, self._strip = self._strip_field()

    def apply(self, q, strip: bool = True, at: str = "nodes", single: bool = False) -> np.ndarray:
        """Deflection at the nodes for nodal loads q (flat, node order); strip=False keeps the
        boundary hats' outside strip (the lattice hats' integral, as on the uniform presets);
        at="vertices" (with strip=False): at every vertex, hanging ones included; at="both": the
        pair (nodes with the strip, vertices without) of one FFT pair; single: the convolution
        in float32 (``as_load``)."""
        q = np.ravel(q)
        ql = (self._Pi @ q).reshape(self._shape)
        if at == "vertices":
            if strip:
                raise ValueError("at='vertices' is available with strip=False only")
            return self.op.apply(ql, single).ravel()[self.grid.vertex_lattice_index]
        u = self.op.apply(ql, single).ravel()
        out = u[self._S]
        if at == "both":          # (nodes with the strip, vertices without): NestedElastic.apply
            if not strip:
                raise ValueError("at='both' subtracts the strip at the nodes; strip=False has no meaning there")
            return out - self._strip(q[self._bnodes]), u[self.grid.vertex_lattice_index]
        return out - self._strip(q[self._bnodes]) if strip else out

    def _strip_field(self, width=None):
        """(boundary nodes, map q_b → the outside strip's deflection at all nodes). Exact (closed
        form) within STRIP_EXACT root cells of the outer boundary and at the root nodes; elsewhere
        the field is smooth (its sources ≥ STRIP_EXACT h0 away), 6-point Lagrange interpolated from
        the root nodes (error ~ (1/4)⁶ of a correction itself ~1e-3 of U_Z): a dense N × nb
        matrix costs 30 s at 76 k nodes."""
        g = self.grid
        X, Y = g.XY
        if not g.symmetric:
            bnodes, C = self._strip_correction(width)
            return bnodes, C.__matmul__
        root = g.root
        d = np.minimum(g.L - np.abs(X), g.L - Y)
        near = np.flatnonzero(d < STRIP_EXACT * root.h)
        far = np.flatnonzero(d >= STRIP_EXACT * root.h)
        bnodes, C_near = self._strip_correction(width, targets=(X[near], Y[near]))
        _, C_root = self._strip_correction(width, targets=tuple(a.ravel() for a in root.XY))
        Interp = lagrange6(root, X[far], Y[far])
        n = g.size

        def field(qb):
            out = np.empty(n)
            out[near] = C_near @ qb
            out[far] = Interp @ (C_root @ qb)
            return out
        return bnodes, field

    def _strip_correction(self, width=None, targets=None):
        """(boundary node indices, n × nb matrix): deflection at the nodes (or at `targets` =
        (X, Y)) of the boundary hats' load `width` (default: the lattice spacing) beyond ∂Ω₂."""
        g = self.grid
        hf, L = (g.h if width is None else width), g.L
        vxy = g.vertex_xy
        tol = 1e-9 * L
        # (x0, x1, y0, y1) and vertex ids in (x0,y0),(x1,y0),(x0,y1),(x1,y1) order (−1: zero)
        cv = g.cell_vertices
        (xa, ya), (xb, yb) = vxy[cv[:, 0]].T, vxy[cv[:, 3]].T
        none = -np.ones(g.n_cells, int)
        sides = [  # leaves on a side, the strip outside it, which of their vertices carry the load
            (np.abs(xa + L) < tol, (xa - hf, xa, ya, yb), (none, cv[:, 0], none, cv[:, 2])),
            (np.abs(xb - L) < tol, (xb, xb + hf, ya, yb), (cv[:, 1], none, cv[:, 3], none)),
            (np.abs(yb - L) < tol, (xa, xb, yb, yb + hf), (cv[:, 2], cv[:, 3], none, none)),
        ]
        if not g.symmetric:
            sides.append((np.abs(ya + L) < tol, (xa, xb, ya - hf, ya), (none, none, cv[:, 0], cv[:, 1])))
        rects = [tuple(float(c[k]) for c in box) + (tuple(int(v[k]) for v in ids),)
                 for on, box, ids in sides for k in np.flatnonzero(on)]
        # corner squares outside both edges; the corner node sits at the slot marked 0
        corners = [(-L, L, (-1, 0, -1, -1), -1, 1), (L, L, (0, -1, -1, -1), 1, 1)]
        if not g.symmetric:
            corners += [(-L, -L, (-1, -1, -1, 0), -1, -1), (L, -L, (-1, -1, 0, -1), 1, -1)]
        for cx, cy, slot, sx, sy in corners:
            k = int(np.argmin(np.hypot(vxy[:, 0] - cx, vxy[:, 1] - cy)))
            xr = sorted((cx, cx + sx * hf)); yr = sorted((cy, cy + sy * hf))
            rects.append((xr[0], xr[1], yr[0], yr[1], tuple(k if s == 0 else -1 for s in slot)))
        r = np.array([t[:4] for t in rects])
        vid = np.array([t[4] for t in rects])
        # vertex → node weights through T (a boundary vertex may hang)
        T = g.T.tocsr()
        used = np.unique(vid[vid >= 0])
        Tu = T[used]
        bnodes = np.unique(Tu.indices)
        Tu = Tu[:, bnodes].toarray()                    # used vertices × boundary nodes
        pos = -np.ones(vxy.shape[0], int)
        pos[used] = np.arange(used.size)
        X, Y = g.XY if targets is None else targets
        C = np.zeros((X.size, bnodes.size))
        for start in range(0, X.size, 2048):
            rows = slice(start, min(start + 2048, X.size))
            xt = np.repeat(X[rows], len(r)); yt = np.repeat(Y[rows], len(r))
            R = np.tile(r, (X[rows].size, 1))
            I = _rect_vertex_integrals(xt, yt, R)
            if g.symmetric:
                I += _rect_vertex_integrals(xt, -yt, R)
            I = I.reshape(X[rows].size, len(r), 4)
            for slot in range(4):
                ok = vid[:, slot] >= 0
                C[rows] += I[:, ok, slot] @ Tu[pos[vid[ok, slot]]]
        return bnodes, C

    def _integrals(self, rows, cells):
        """(len(rows), 4) cell-vertex integrals at node `rows` over leaf `cells`, mirror image
        included. A cell of side s gives s times the unit cell's at offset / s, an exact integer
        (unit h0 / 2^MAX_DEPTH): evaluated once per distinct offset (a few thousand for the ~10⁵
        node–cell pairs of a near field: 4× faster at 24 k nodes)."""
        g = self.grid
        vi = g._vertices[0][g._constraints[2]][rows]           # node integer coordinates
        lev = g.depths[cells]
        si = 2 ** (MAX_DEPTH - lev)
        dx = (vi[:, 0] - g.ii[cells] * si) << lev               # offset / s, in units 2^−MAX_DEPTH
        dy = (vi[:, 1] - g.jj[cells] * si) << lev
        out = _unit_cell_integrals(dx, dy)
        if g.symmetric:
            out += _unit_cell_integrals(dx, -((vi[:, 1] + g.jj[cells] * si) << lev))
        return out * g.cell_size[cells][:, None]

    def _matrix(self, rows, cells, shape_rows):
        """Σ over the given (node, cell) pairs of the cell-vertex integrals,
        mapped to nodes through T: a sparse (shape_rows × N) matrix."""
        g = self.grid
        vals = self._integrals(rows, cells)
        cols_v = g.cell_vertices[cells]
        G = sp.csr_matrix((vals.ravel(), (np.repeat(rows, 4), cols_v.ravel())),
                          shape=(shape_rows, g.vertex_xy.shape[0]))
        return (G @ g.T).tocsr()

    def dense(self) -> np.ndarray:
        """The full N × N matrix by the closed-form cell integrals (O(N · cells))."""
        g = self.grid
        out = np.empty((g.size, g.size))
        cells = np.arange(g.n_cells)
        for start in range(0, g.size, 256):
            rows = np.arange(start, min(start + 256, g.size))
            r = np.repeat(rows, cells.size)
            c = np.tile(cells, rows.size)
            out[rows] = self._matrix(r, c, g.size)[rows].toarray()
        return out

    def near(self, w: int = 1) -> sp.csr_matrix:
        """Exact entries K_ij for the nodes i, j whose basis functions share a
        leaf (w = 0: the diagonal only); other entries are dropped. Kept per w: the problem's
        preconditioner and the half-space pore map on this operator both ask for it."""
        cache = self.__dict__.setdefault("_near_cache", {})
        if w not in cache:
            cache[w] = self._near(w)
        return cache[w]

    def _near(self, w: int) -> sp.csr_matrix:
        g = self.grid
        C = g.cell_node_incidence                       # cells × nodes
        pattern = sp.identity(g.size, format="csr") if w == 0 else (C.T @ C).tocsr()
        # the exact entry needs every cell of supp φ_j for each j in the pattern
        need = (pattern @ C.T).tocoo()                  # nodes × cells
        K = self._matrix(need.row, need.col, g.size)
        return K.multiply(pattern != 0).tocsr()
