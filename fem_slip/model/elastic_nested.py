"""(E) on a quadtree film grid by nested lattices: O(N) work per product.

``elastic.LatticeElastic`` convolves on the lattice of the finest spacing over
the whole domain; at λ = 1e-3 that is 8192² FFT points for 35 k nodes (2 s
per product). Here every level l of the quadtree (lattice spacing h_l = h0/2^l)
convolves only over a box around the leaves of level ≥ l; the coupling
between levels is carried by two smooth-field approximations, in the spirit of
multilevel multi-integration (Brandt & Lubrecht, J. Comput. Phys. 90 (1990)
348) and of the precorrected FFT (Phillips & White, IEEE TCAD 16 (1997) 1059):

* **Loads, fine to coarse.** q = I_0 q + Σ_l d_l with I_l q the lattice-l
  interpolant and d_l = I_l q − I_{l−1} q, which vanishes outside the leaves
  of level ≥ l (it is exact: a Q1 field on the quadtree is bilinear on the
  cells of every lattice finer than its leaves). The level-l load g_l = d_l +
  c_{l+1} is replaced, for the far field, by a coarse load c_l = (I − Δ_h/8)
  R g_l (R full weighting, Δ_h the 5-point Laplacian): the residual
  r_l = g_l − c_l keeps zero monopole, dipole and mean isotropic quadrupole,
  so its field decays like (h_{l−1}/d)³ relative to g_l's — it is evaluated
  exactly inside the target box X_l (MARGIN coarse cells around the sources)
  and dropped beyond.
* **Fields, coarse to fine.** With Λ_l = I_l q + c_{l+1} (so Λ_depth = q), the
  field W_l = K Λ_l on the lattice-l points of X_l is
  W_l = interp₆(W_{l−1} − K Λ_{l−1}^near) + K (Λ_{l−1}^near + r_l): the load of
  Λ_{l−1} within NEAR coarse cells of X_l is convolved exactly on lattice l;
  the rest is ≥ NEAR h_{l−1} away, its field smooth there and interpolated
  from lattice l−1 (6-point, error O((h/d)⁶)).

Each node takes W of the finest level whose target box holds it: the
constriction's nodes (inside every box) see the exact integral, coarser nodes
miss only the residuals' far fields (≤ 1e-6 of max |U_Z| against the exact
lattice operator, tests/test_refinement.py). The outside-strip correction is
``LatticeElastic``'s at width h0, evaluated at the root nodes only and carried
to finer levels with the far field (a dense N × boundary matrix costs 30 s at
76 k nodes).

**Tiles.** Where the finest leaves are few and spread along the outlet
horseshoe, the finest level is split into tiles (squares of TILE nodes, each
with the margins above) when their FFT area is below TILE_GAIN of the one box;
the other tiles' near loads reach a tile through the interpolated coarser
field (finest nodes exact to ~1e-7 of max |U_Z|; docs/refinement.md, Tiles).

Needs the refinement away from ∂Ω₂ (NEAR cells); ``NestedElastic.applicable``
says whether a grid qualifies (else use ``LatticeElastic``).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from scipy.fft import fft, ifft, irfft, next_fast_len, rfft, rfft2
from scipy.ndimage import correlate1d

from .elastic import FFT_WORKERS, LatticeElastic, as_load, fft_workers, lattice_operator, spectrum, unit_kernel
from .quadtree import MAX_DEPTH, QuadGrid

MARGIN = 4          # target box beyond a level's sources, coarse cells
NEAR = 8            # exactly convolved load beyond a level's targets, coarse cells
CPAD = 2            # support growth of the coarse load: 1 (R) + 1 (Laplacian), coarse cells
TILE = 48           # tile side on the finest lattice, nodes
TILE_GAIN = 0.5     # tiles replace the finest box when their FFT area is below this fraction of it
NB_REACH = 2        # residual loads within NB_REACH · MARGIN fine cells of a tile's targets are convolved exactly
AXIS_GAP = 2        # a tile whose near load comes closer than AXIS_GAP coarse cells to Y = 0 starts at the axis
# 6-point midpoint interpolation weights (exact for quintics)
_W6 = np.array([3.0, -25.0, 150.0, 150.0, -25.0, 3.0]) / 256.0


@dataclass(frozen=True)
class Box:
    """Node index ranges i0…i1 × j0…j1 on one lattice of the half plane Y ≥ 0. A box with
    j0 = 0 starts at the symmetry line (fields mirrored there) and keeps j0 = 0 when grown or
    shrunk; a box away from it (a finest-level tile) stops at the line when grown that far."""
    i0: int
    i1: int
    j1: int
    j0: int = 0

    @property
    def axis(self) -> bool:
        return self.j0 == 0

    def grow(self, k: int) -> "Box":
        return Box(self.i0 - k, self.i1 + k, self.j1 + k, 0 if self.axis else max(0, self.j0 - k))

    def coarse(self) -> "Box":
        """The smallest box of the next coarser lattice containing this one."""
        return Box(self.i0 // 2, -(-self.i1 // 2), -(-self.j1 // 2), self.j0 // 2)

    def fine(self) -> "Box":
        return Box(2 * self.i0, 2 * self.i1, 2 * self.j1, 2 * self.j0)

    def even(self) -> "Box":
        """Grown to even bounds (aligned with the coarser lattice)."""
        return Box(self.i0 - self.i0 % 2, self.i1 + self.i1 % 2, self.j1 + self.j1 % 2, self.j0 - self.j0 % 2)

    def union(self, o: "Box") -> "Box":
        return Box(min(self.i0, o.i0), max(self.i1, o.i1), max(self.j1, o.j1), min(self.j0, o.j0))

    def intersect(self, o: "Box") -> "Box":
        return Box(max(self.i0, o.i0), min(self.i1, o.i1), min(self.j1, o.j1), max(self.j0, o.j0))

    def overlaps(self, o: "Box") -> bool:
        b = self.intersect(o)
        return b.i0 <= b.i1 and b.j0 <= b.j1

    def contains(self, o: "Box") -> bool:
        return self.i0 <= o.i0 and o.i1 <= self.i1 and self.j0 <= o.j0 and o.j1 <= self.j1

    @property
    def shape(self) -> tuple[int, int]:
        return (self.i1 - self.i0 + 1, self.j1 - self.j0 + 1)

    @property
    def size(self) -> int:
        return self.shape[0] * self.shape[1]

    def sub(self, a: np.ndarray, o: "Box") -> np.ndarray:
        """The part of array `a` (on this box) on the sub-box `o`."""
        return a[o.i0 - self.i0: o.i1 - self.i0 + 1, o.j0 - self.j0: o.j1 - self.j0 + 1]

    def embed(self, a: np.ndarray, o: "Box") -> np.ndarray:
        """Array on this box, zero but `a` (on the sub-box `o`)."""
        out = np.zeros(self.shape, a.dtype)
        self.sub(out, o)[...] = a
        return out


class _KernelTable:
    """``unit_kernel`` at the integer offsets |m| < rows, |n| < cols, kept for the process: every
    box of every level and grid reads its kernel from it (the kernels cost 0.4 s of building a
    24 k-node level at λ = 1e-3); an axis grows by half again when a box reaches beyond it. The values
    are unit_kernel's own (an elementwise function of |m|, |n|)."""

    MAX = 2048          # offsets beyond this are evaluated directly (the table ≤ 32 MiB)

    def __init__(self):
        self.T = np.zeros((0, 0))

    def __call__(self, m, n) -> np.ndarray:
        """unit_kernel(m[:, None], n[None, :]) for 1D integer arrays m, n."""
        m, n = np.abs(np.asarray(m)), np.abs(np.asarray(n))
        rows, cols = int(m.max()) + 1, int(n.max()) + 1
        if max(rows, cols) > self.MAX:
            return unit_kernel(m[:, None], n[None, :])
        if rows > self.T.shape[0] or cols > self.T.shape[1]:
            grow = (lambda need, have: have if need <= have else min(self.MAX, max(need, have + have // 2)))
            r, c = grow(rows, self.T.shape[0]), grow(cols, self.T.shape[1])
            self.T = unit_kernel(np.arange(r)[:, None], np.arange(c)[None, :])
        return self.T[m[:, None], n[None, :]]


_unit_kernel_table = _KernelTable()


class BoxConvolution:
    """u(t) = Σ_s k_h(t − s) f(s) over the source box and its mirror image in
    Y = 0, at the nodes of a target box of the same lattice (spacing h).

    The mirror is not built: with f' = f, its row j = 0 halved, u(t) = Σ_s f'(s) [k(t − s) +
    k(t − s̄)] (s̄ = (s_i, −s_j)). The first term is a zero-padded convolution; the second a
    correlation in j, the convolution of the j-reversed f', whose real 2D transform is
    conj(F(−k_x, k_y)). One FFT pair of (n_s + n_t) × (n_s + n_t) points instead of
    (n_s + n_t) × (2 n_s + n_t) for the explicit mirror (1.5× faster at the finest box of
    λ = 1e-3); the two kernel blocks are transformed once."""

    def __init__(self, src: Box, tgt: Box, h: float):
        nis, njs = src.shape
        nit, njt = tgt.shape
        self._buf = {}                      # per precision (False: double, True: single)
        self._plain = not src.axis
        if self._plain:
            # a tile away from Y = 0: its sources' mirror image is far (carried by the coarser
            # level's interpolated field), so a plain zero-padded convolution
            assert not tgt.axis, "sources away from the axis need targets away from it"
            a = np.arange(nis + nit - 1) - (nis - 1) + (tgt.i0 - src.i0)
            b = np.arange(njs + njt - 1) - (njs - 1) + (tgt.j0 - src.j0)
            self._shape = (next_fast_len(a.size, real=True), next_fast_len(b.size, real=True))
            self._khat = {False: rfft2(h * _unit_kernel_table(a, b), s=self._shape, workers=FFT_WORKERS)}
            self._cut = (slice(nis - 1, nis - 1 + nit), slice(njs - 1, njs - 1 + njt))
            return
        assert tgt.axis, "mirrored sources need targets from the axis"
        # x: offsets tgt − src, laid out linearly (output from index nis − 1)
        a = np.arange(nis + nit - 1) - (nis - 1) + (tgt.i0 - src.i0)
        mx = next_fast_len(a.size, real=True)
        my = next_fast_len(njs + njt - 1, real=True)
        self._shape = (mx, my)
        k = h * _unit_kernel_table(a, np.arange(njs + njt - 1))   # even in the j offset
        k1 = np.zeros((a.size, my))                 # offsets t_j − s_j ∈ [−(njs−1), njt−1], circular in j
        k1[:, :njt] = k[:, :njt]
        if njs > 1:
            k1[:, my - njs + 1:] = k[:, njs - 1:0:-1]
        self._k1 = {False: rfft2(k1, s=self._shape, workers=FFT_WORKERS)}
        self._k2 = {False: rfft2(k, s=self._shape, workers=FFT_WORKERS)}   # offsets t_j + s_j ∈ [0, njs+njt−2]
        self._cut = (slice(nis - 1, nis - 1 + nit), slice(0, njt))

    def _forward(self, f, w):
        # rfft2 of f zero-padded to the shape, the rows' transforms only for f's own rows (the
        # padding is half of them): 20-25 % faster, with the pruned inverse, at every box size
        mx, my = self._shape
        return fft(rfft(f, n=my, axis=1, workers=w), n=mx, axis=0, workers=w, overwrite_x=True)

    def _inverse(self, fh, w):
        # irfft2 at the target rows only
        rows, cols = self._cut
        return irfft(ifft(fh, axis=0, workers=w, overwrite_x=True)[rows], n=self._shape[1], axis=1,
                     workers=w)[:, cols]

    def __call__(self, f: np.ndarray, single: bool = False) -> np.ndarray:
        """u on the target box for f on the source box; single: in float32 (``elastic.as_load``)."""
        w = fft_workers(self._shape)
        if self._plain:
            fh = self._forward(as_load(f, single), w)
            fh *= spectrum(self._khat, single)
            return self._inverse(fh, w)
        f = np.array(f, np.float32 if single else float)
        f[:, 0] *= 0.5
        fh = self._forward(f, w)
        if single not in self._buf:
            self._buf[single] = np.empty_like(fh)
        b = self._buf[single]               # conj(F(−k_x, k_y)), in place: these arrays are large
        np.conjugate(fh[0], out=b[0])
        np.conjugate(fh[:0:-1], out=b[1:])
        b *= spectrum(self._k2, single)
        fh *= spectrum(self._k1, single)
        fh += b
        return self._inverse(fh, w)


def prolong(c: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a coarse box array to the fine box (2n − 1 points per axis)."""
    f = np.empty((2 * c.shape[0] - 1, 2 * c.shape[1] - 1), c.dtype)
    f[::2, ::2] = c
    np.add(c[:-1], c[1:], out=f[1::2, ::2])
    f[1::2, ::2] *= 0.5
    np.add(f[:, :-2:2], f[:, 2::2], out=f[:, 1::2])
    f[:, 1::2] *= 0.5
    return f


def restrict(g: np.ndarray, box: Box) -> np.ndarray:
    """Coarse load (I − Δ_h/8) R g on box.coarse().grow(CPAD) for a fine array g on the
    even-aligned box (R: full weighting ¼[½ 1 ½]⊗[½ 1 ½]; mirror rows at the symmetry line):
    every fine node's monopole and dipole and, by the Laplacian term, mean isotropic quadrupole."""
    cb = box.coarse().grow(CPAD)
    fb = cb.fine()
    e = np.zeros((fb.shape[0] + 2, fb.shape[1] + 2), g.dtype)      # fine nodes i0−1…i1+1, j0−1…j1+1
    fb.sub(e[1:-1, 1:-1], box)[...] = g
    if cb.axis:
        e[:, 0] = e[:, 2]                                 # mirror row j = −1
    t = 0.5 * e[0:-2:2] + e[1:-1:2] + 0.5 * e[2::2]
    c = 0.25 * (0.5 * t[:, 0:-2:2] + t[:, 1:-1:2] + 0.5 * t[:, 2::2])
    p = np.pad(c, 1)
    if cb.axis:
        p[:, 0] = p[:, 2]
    lap = p[2:, 1:-1] + p[:-2, 1:-1] + p[1:-1, 2:] + p[1:-1, :-2] - 4.0 * c
    return c - lap / 8.0


def _mid6(F: np.ndarray, m: int) -> np.ndarray:
    """Along axis 0: the m coarse points (from index 3) and their 6-point midpoints."""
    out = np.empty((2 * m - 1,) + F.shape[1:], F.dtype)
    out[::2] = F[3:3 + m]
    # midpoint i: Σ_k w_k F[1 + k + i], one pass in C (a sum of six scaled slices allocates
    # twelve temporaries: 6× slower on a 260 × 200 box)
    out[1::2] = correlate1d(F, _W6, axis=0, mode="constant")[4:3 + m]
    return out


def interp6(F: np.ndarray, n: tuple[int, int], axis: bool = True) -> np.ndarray:
    """A smooth coarse field on a box grown by 3 coarse cells → the fine points of the inner box
    (n coarse points per axis); mirrored at the symmetry line (axis=True: the inner box starts there)."""
    F = _mid6(F, n[0])
    if axis:
        F = np.concatenate([F[:, 3:0:-1], F], axis=1)    # rows j = −3, −2, −1
    return _mid6(F.T, n[1]).T


def _lattice_values(Pi, box: Box, q) -> np.ndarray:
    """The quadtree's Q1 field q on the lattice nodes of `box` (zero outside Ω₂), with Pi = (flat
    positions inside Ω₂, their interpolation matrix) from ``NestedElastic._interp``."""
    pos, P = Pi
    a = np.zeros(box.shape, q.dtype)
    a.flat[pos] = P @ q
    return a


def quadtree_elastic(grid):
    """The deflection operator of a quadtree: nested boxes where they apply (their boxes computed
    once), else the exact whole-lattice FFT (``LatticeElastic``)."""
    boxes = NestedElastic._boxes(grid, MARGIN, NEAR) if grid.symmetric and grid.depth > 0 else None
    return LatticeElastic(grid) if boxes is None else NestedElastic(grid, boxes=boxes)


@functools.lru_cache(maxsize=4)
def _root_strip(L: float, n0: int):
    """(boundary node coordinates, root nodes × boundary nodes): the outside strip's field at the
    root nodes, the same for every quadtree whose boundary leaves are root leaves (as ``NestedElastic`` requires)."""
    g0 = QuadGrid.uniform(L, n0)
    bn, C = LatticeElastic._strip_correction(SimpleNamespace(grid=g0), width=g0.h0,
                                             targets=tuple(a.ravel() for a in g0.root.XY))
    return g0.xy[bn], C


class NestedElastic(LatticeElastic):
    """(E) on a quadtree by nested lattice boxes (module docstring); the same
    interface as ``LatticeElastic`` (`apply`, `near`, `dense`)."""

    def __init__(self, grid, margin: int = MARGIN, near: int = NEAR, boxes=None, tile: int | None = TILE):
        """boxes: ``_boxes(grid, margin, near)`` if already computed; tile:
        the finest level's tile side (None: one box)."""
        if boxes is None and grid.symmetric and grid.depth > 0:
            boxes = self._boxes(grid, margin, near)
        if boxes is None:
            raise ValueError("NestedElastic needs a symmetric refined quadtree with its refinement away from ∂Ω₂")
        self.grid = grid
        D = grid.depth
        self.depth = D
        G, S, X, N = boxes
        self._G, self._S, self._X, self._N = G, S, X, N
        root = grid.root
        self.op0 = lattice_operator(root.nx, root.ny, root.h, True)
        self._root_box = Box(0, root.nx - 1, root.ny - 1)
        # data boxes of the interpolants I_l q: where d_l and Λ_l^near are
        # needed (the root's with a ring of zero nodes outside Ω₂)
        self._data = [self._root_box.grow(1)] + [G[l] if l == D else G[l].union(N[l + 1])
                                                 for l in range(1, D + 1)]
        self._tiles = self._make_tiles(grid, margin, near, tile) if D >= 2 and tile else None
        if self._tiles:
            self._data[D] = None            # the finest interpolant lives on the tiles
        self._Pi = [None if b is None else self._interp(l, b) for l, b in enumerate(self._data)]
        one_box = range(1, D if self._tiles else D + 1)
        self._A = [None] + [BoxConvolution(N[l], X[l].coarse().grow(3), self.h_level(l - 1)) for l in one_box]
        # the near load's hats reach one coarse cell beyond N: its prolongation lives on N.grow(1)
        self._B = [None] + [BoxConvolution(N[l].grow(1).fine(), X[l], self.h_level(l)) for l in one_box]
        self._out = self._assign(grid._vertices[0][grid._constraints[2]], grid.n0, X, self._tiles)
        self._out_vertices = None          # the same for all vertices, built on first need
        # the outside strip's field, exact at the root nodes; finer levels get
        # it with the far field (it lies ≥ 3 root cells from their targets)
        bxy, self._C0 = _root_strip(grid.L, grid.n0)
        self._bnodes = np.asarray(grid.interpolation(*bxy.T).argmax(axis=1)).ravel()

    # -- geometry ----------------------------------------------------------------
    def h_level(self, l: int) -> float:
        return self.grid.h0 / 2**l

    @staticmethod
    def _leaf_box(grid, l: int) -> Box:
        """Lattice-l node box of the leaves of level ≥ l."""
        sel = grid.depths >= l
        k = 2 ** (grid.depths[sel] - l)            # leaves per lattice-l cell, per axis
        i0 = grid.ii[sel] // k
        i1 = -(-(grid.ii[sel] + 1) // k)
        j1 = -(-(grid.jj[sel] + 1) // k)
        return Box(int(i0.min()), int(i1.max()), int(j1.max()))

    @classmethod
    def _boxes(cls, grid, margin, near):
        """Per level l ≥ 1: G (support of g_l), S (of r_l), X (targets), all on lattice l, and N
        (the exactly convolved part of Λ_{l−1}, lattice l−1); None if refinement nears ∂Ω₂."""
        D = grid.depth
        G, S, X, N = ([None] * (D + 1) for _ in range(4))
        for l in range(D, 0, -1):
            bb = cls._leaf_box(grid, l)
            if l < D:
                bb = bb.union(G[l + 1].coarse().grow(CPAD))       # c_{l+1} is part of g_l
            G[l] = bb.even()
            S[l] = G[l].grow(2 * CPAD)                             # r_l = g_l − c_l
            x = S[l].grow(2 * margin).even()
            if l < D:
                x = x.union(X[l + 1].coarse().grow(4)).even()      # W_l feeds level l+1's interpolation
            X[l] = x
        # targets inside the coarser level's targets less the interpolation stencil (3 coarse
        # cells); the root level's near load may hold the boundary nodes (their hats reach h0
        # beyond ∂Ω₂, kept exactly by the prolongation on N.grow(1)), finer levels keep NEAR + 1
        # coarse cells from ∂Ω₂ so that the boundary hats stay in their far part
        prev = Box(0, 2 * grid.n0, grid.n0)                         # root lattice
        for l in range(1, D + 1):
            X[l] = X[l].intersect(prev.grow(-3).fine())
            m = 2 ** (l - 1)
            if l == 1:
                N[l] = X[l].coarse().grow(near).intersect(prev)
            else:
                inner = Box(near + 1, 2 * grid.n0 * m - near - 1, grid.n0 * m - near - 1)
                X[l] = X[l].intersect(inner.fine())
                N[l] = X[l].coarse().grow(near)
            if X[l].i0 > X[l].i1 or not X[l].contains(S[l]):
                return None
            prev = X[l]
        return G, S, X, N

    @classmethod
    def applicable(cls, grid, near: int = NEAR) -> bool:
        """True for a symmetric, refined quadtree whose refinement keeps its
        distance from ∂Ω₂ (every level's sources inside its target box)."""
        return grid.symmetric and grid.depth > 0 and cls._boxes(grid, MARGIN, near) is not None

    def _interp(self, l, box):
        """(flat positions in box, (positions × N) matrix): exact values of the
        quadtree's Q1 field at the lattice-l nodes of box inside Ω₂ (zero outside)."""
        I, J = np.meshgrid(np.arange(box.i0, box.i1 + 1), np.arange(box.j0, box.j1 + 1), indexing="ij")
        I, J = I.ravel(), J.ravel()
        inside = np.flatnonzero((I >= 0) & (I <= 2 * self.grid.n0 * 2**l) & (J <= self.grid.n0 * 2**l))
        h = self.h_level(l)
        return inside, self.grid.interpolation(-self.grid.L + I[inside] * h, J[inside] * h)

    def _make_tiles(self, grid, margin, near, tile):
        """The finest level D as tiles instead of one box, or None where one box is as cheap. Its
        leaves' lattice points are partitioned into squares of `tile` nodes; per tile: G (the
        bounding box of its points, `mask` them), S = G grown by 2 CPAD (its residual load
        r_t = g_t − prolong(c_t), moment-free as c_t = restrict(g_t); restriction is linear, so
        Σ c_t is the one-box c_D), X (targets: S grown by 2 MARGIN, as the one-box level), N
        (near load of lattice D − 1) and the source box of its exact convolution, holding the
        residual loads of every tile within 2 MARGIN of its targets (`nb`). A tile whose near
        load, or a neighbour's residual, would reach Y = 0 starts at the axis (mirrored); the
        others' mirror images are ≥ NEAR coarse cells away, carried by the interpolated coarser
        field like any far source."""
        D = self.depth
        sel = grid.depths == D
        i, j = grid.ii[sel], grid.jj[sel]
        pts = np.unique(np.concatenate([np.stack([i + a, j + b], 1) for a in (0, 1) for b in (0, 1)]), axis=0)
        key = (pts[:, 0] // tile) * (1 << 20) + pts[:, 1] // tile
        X_D = self._X[D]
        tiles = []
        for k in np.unique(key):
            p = pts[key == k]
            G = Box(int(p[:, 0].min()), int(p[:, 0].max()), int(p[:, 1].max()), int(p[:, 1].min())).even()
            mask = np.zeros(G.shape)
            mask[p[:, 0] - G.i0, p[:, 1] - G.j0] = 1.0
            cbox = G.coarse().grow(CPAD)
            S = cbox.fine()
            tiles.append(SimpleNamespace(G=G, mask=mask, cbox=cbox, S=S,
                                         X=S.grow(2 * margin).even().intersect(X_D)))
        for t in tiles:
            if t.X.coarse().j0 - near < AXIS_GAP:
                t.X = Box(t.X.i0, t.X.i1, t.X.j1)
            while True:                  # neighbours of the final targets
                t.nb = [k for k, u in enumerate(tiles) if u.S.grow(NB_REACH * margin).overlaps(t.X)]
                if t.X.axis or not any(tiles[k].S.axis for k in t.nb):
                    break
                t.X = Box(t.X.i0, t.X.i1, t.X.j1)
            t.N = t.X.coarse().grow(near).intersect(self._N[D])
            src = t.N.grow(1).fine()
            for k in t.nb:
                src = src.union(tiles[k].S)
            t.src = src
        area = sum(t.X.size + t.src.size for t in tiles)
        if area > TILE_GAIN * (X_D.size + self._N[D].grow(1).fine().size):
            return None
        for t in tiles:
            t.A = BoxConvolution(t.N, t.X.coarse().grow(3), self.h_level(D - 1))
            t.B = BoxConvolution(t.src, t.X, self.h_level(D))
            t.Pi = self._interp(D, t.G)
        return tiles

    @staticmethod
    def _assign(v, n0, X, tiles=None):
        """Per level: (point ids, flat index into the level's target array), each point (integer
        coordinates v, unit h0 / 2^MAX_DEPTH: nodes or vertices) at the finest level whose target
        box holds it; with tiles, the finest level's entry is a list of those per tile."""
        D = len(X) - 1
        level = np.zeros(v.shape[0], int)
        owner = -np.ones(v.shape[0], int)
        for l in range(1, len(X)):
            s = 2 ** (MAX_DEPTH - l)
            on = (v[:, 0] % s == 0) & (v[:, 1] % s == 0)
            i, j = v[:, 0] // s, v[:, 1] // s
            tiled = bool(tiles) and l == D
            for k, b in enumerate([t.X for t in tiles] if tiled else [X[l]]):
                inside = on & (i >= b.i0) & (i <= b.i1) & (j >= b.j0) & (j <= b.j1)
                if tiled:                       # the first tile holding a point owns it
                    inside &= owner < 0
                    owner[inside] = k
                level[inside] = l
        out = []
        for l in range(len(X)):
            s = 2 ** (MAX_DEPTH - l)
            if tiles and l == D:
                per = []
                for k, t in enumerate(tiles):
                    ids = np.flatnonzero((level == l) & (owner == k))
                    i, j = v[ids, 0] // s, v[ids, 1] // s
                    per.append((ids, (i - t.X.i0) * t.X.shape[1] + j - t.X.j0))
                out.append(per)
                continue
            ids = np.flatnonzero(level == l)
            i, j = v[ids, 0] // s, v[ids, 1] // s
            b = X[l] if l else Box(0, 2 * n0, n0)
            out.append((ids, (i - b.i0) * b.shape[1] + j - b.j0))
        return out

    # -- the product ---------------------------------------------------------------
    def apply(self, q, strip: bool = True, at: str = "nodes", single: bool = False):
        """Deflection at the nodes (at="vertices": at every vertex, hanging ones included, exact
        there too) for nodal loads q (flat, node order); strip=False keeps the outside strip;
        single: the box arrays and their FFTs in float32 (``elastic.as_load``; the strip's field and
        the outputs in double).
        at="both": (at the nodes with the strip subtracted, at the vertices without it) from one
        pass — the film's deflection and the half-space pore map's potential of one load (the
        strip enters only through the root field, so its share is interpolated down apart: no
        second convolution)."""
        q = np.ravel(q)
        both = at == "both"
        if at in ("vertices", "both"):
            if self._out_vertices is None:
                self._out_vertices = self._assign(self.grid._vertices[0], self.grid.n0, self._X, self._tiles)
        if both:
            if not strip:
                raise ValueError("at='both' subtracts the strip at the nodes; strip=False has no meaning there")
            outs = [(self._out_vertices, np.empty(self.grid.vertex_xy.shape[0]), False),
                    (self._out, np.empty(q.size), True)]
        else:     # (assignment, output, whether the strip's own field is subtracted from it)
            outs = [(self._out_vertices if at == "vertices" else self._out,
                     np.empty(self.grid.vertex_xy.shape[0] if at == "vertices" else q.size), False)]
        D, G, S, X, N, Db = self.depth, self._G, self._S, self._X, self._N, self._data
        tiles = self._tiles
        q_strip, q = q, as_load(q, single)       # single: every box array in float32
        I = [None if b is None else _lattice_values(Pi, b, q) for Pi, b in zip(self._Pi, Db)]
        c, r = [None] * (D + 2), [None] * (D + 1)
        for l in range(D, 0, -1):                                  # loads, fine to coarse
            if l == D and tiles:
                # per tile: its share of d_D, its coarse load and residual
                cb = G[D].coarse().grow(CPAD)
                c[D] = np.zeros(cb.shape, q.dtype)
                r[D] = []
                for t in tiles:
                    g = _lattice_values(t.Pi, t.G, q) - prolong(Db[D - 1].sub(I[D - 1], t.G.coarse()))
                    g *= t.mask                                    # (in place: g keeps its precision)
                    ct = restrict(g, t.G)
                    cb.sub(c[D], t.cbox)[...] += ct
                    r[D].append(t.S.embed(g, t.G) - prolong(ct))
                continue
            g = Db[l].sub(I[l], G[l]) - prolong(Db[l - 1].sub(I[l - 1], G[l].coarse()))
            if l < D:
                g += G[l].embed(c[l + 1], G[l + 1].coarse().grow(CPAD))
            c[l] = restrict(g, G[l])
            r[l] = S[l].embed(g, G[l]) - prolong(c[l])
        lam = Db[0].sub(I[0], self._root_box) + self._root_box.embed(c[1], G[1].coarse().grow(CPAD))
        W = self.op0.apply(lam, single)
        Ws = (self._C0 @ q_strip[self._bnodes]).reshape(lam.shape) if strip else None   # the strip's root field
        if strip and not both:
            W, Ws = W - Ws.astype(W.dtype, copy=False), None      # (W keeps its precision)

        def put(level, field, strip_field, tile=None):
            for assign, out, minus_strip in outs:
                ids, k = assign[level] if tile is None else assign[level][tile]
                out[ids] = field.ravel()[k]
                if minus_strip:
                    out[ids] -= strip_field.ravel()[k]

        Xp = self._root_box
        put(0, W, Ws)
        for l in range(1, D + 1):                                  # fields, coarse to fine
            near = Db[l - 1].sub(I[l - 1], N[l]) + N[l].embed(c[l], G[l].coarse().grow(CPAD))
            if l == D and tiles:
                for ti, t in enumerate(tiles):
                    nt = N[D].sub(near, t.N)
                    T = t.X.coarse().grow(3)
                    F = Xp.sub(W, T) - t.A(nt, single)
                    Ng = t.N.grow(1)
                    src = t.src.embed(prolong(Ng.embed(nt, t.N)), Ng.fine())
                    for u in t.nb:
                        t.src.sub(src, tiles[u].S)[...] += r[D][u]
                    Wt = interp6(F, t.X.coarse().shape, t.X.axis) + t.B(src, single)
                    put(D, Wt, None if Ws is None else interp6(Xp.sub(Ws, T), t.X.coarse().shape, t.X.axis), ti)
                break
            T = X[l].coarse().grow(3)
            F = Xp.sub(W, T) - self._A[l](near, single)
            Ng = N[l].grow(1)
            src = prolong(Ng.embed(near, N[l])) + Ng.fine().embed(r[l], S[l])
            W = interp6(F, X[l].coarse().shape) + self._B[l](src, single)
            if Ws is not None:
                Ws = interp6(Xp.sub(Ws, T), X[l].coarse().shape)
            Xp = X[l]
            put(l, W, Ws)
        if both:
            return outs[1][1], outs[0][1]
        return outs[0][1]
