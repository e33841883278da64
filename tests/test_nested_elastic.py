"""The deflection on refined grids by nested lattice boxes
(``model.elastic_nested``) against the exact lattice convolution, the
multipole series of the influence kernel against its closed form, and the
interpolated outside-strip correction against its closed form."""
import numpy as np
import pytest

import fem_slip.model.elastic as elastic
from fem_slip.model.coupled import CoupledProblem
from fem_slip.model.elastic import LatticeElastic, unit_kernel
from fem_slip.model.elastic_nested import Box, NestedElastic, interp6, restrict
from fem_slip.model.quadtree import QuadGrid


def ring_grid(levels, n0=32, r0=0.6, width=0.15):
    """Refined towards the circle |(X + 0.8, Y)| = r0 (a lagging-side rim)."""
    g = QuadGrid.uniform(3.0, n0)
    for _ in range(levels):
        s = g.cell_size
        cx, cy = -g.L + (g.ii + 0.5) * s, (g.jj + 0.5) * s
        g = g.refine(np.abs(np.hypot(cx + 0.8, cy) - r0) < width + 2 * s)
    return g


def test_kernel_series_matches_the_closed_form(monkeypatch):
    """Where both are accurate (8 ≤ ρ ≤ 32) the far-field series and the
    closed form agree to their truncation and cancellation errors; the
    series' error falls like ρ⁻⁶ (truncation after the ρ⁻⁵ terms)."""
    m = np.arange(41)
    rho = np.hypot(m[:, None], m[None, :])
    monkeypatch.setattr(elastic, "SERIES_RADIUS", np.inf)
    closed = unit_kernel(m[:, None], m[None, :])
    monkeypatch.setattr(elastic, "SERIES_RADIUS", 0.5)
    series = unit_kernel(m[:, None], m[None, :])
    rel = np.abs(series / closed - 1)
    e8, e16 = rel[(rho >= 8) & (rho < 9)].max(), rel[(rho >= 16) & (rho < 18)].max()
    assert e16 < 2e-9, f"series vs closed form at ρ ≈ 16: {e16:.1e}"
    assert e8 / e16 > 30, f"series error ratio ρ = 8 → 16 is {e8 / e16:.0f} (≈ 64 for O(ρ⁻⁶))"
    assert rel[(rho >= 20) & (rho <= 32)].max() < 2e-9, "series and closed form disagree at ρ ∈ [20, 32]"


def test_box_helpers():
    """Restriction keeps monopole and dipole; 6-point interpolation is exact for quintics."""
    box = Box(4, 40, 40)
    i, j = np.meshgrid(np.arange(box.i0, box.i1 + 1), np.arange(box.j1 + 1), indexing="ij")
    g = np.exp(-((i - 21.0) ** 2 + (j - 19.0) ** 2) / 8)          # a blob away from the mirror line
    c = restrict(g, box)
    cb = box.coarse().grow(2)
    I, J = np.meshgrid(np.arange(cb.i0, cb.i1 + 1), np.arange(cb.j1 + 1), indexing="ij")
    # fine hats have mass 1, coarse hats 4 (lattice units)
    for w_f, w_c in [(1, 1), (i, 2 * I), (j, 2 * J)]:
        assert abs(np.sum(w_f * g) - 4 * np.sum(w_c * c)) < 1e-12 * np.sum(g), "restriction moment lost"
    T = box.coarse().grow(3)
    I, J = np.meshgrid(np.arange(T.i0, T.i1 + 1), np.arange(T.j1 + 1), indexing="ij")
    f = lambda x, y: 1 + (0.1 * x) ** 5 - (0.1 * x) ** 2 * (0.1 * y) ** 2 + (0.1 * y) ** 4
    out = interp6(f(2.0 * I, 2.0 * J), box.coarse().shape)
    assert np.abs(out - f(i, j)).max() < 1e-12, "6-point interpolation is not exact for quintics"


@pytest.mark.parametrize("load", ["rim", "hertz+rim", "boundary"])
def test_nested_matches_the_exact_lattice_convolution(load):
    """Against the exact convolution on the finest lattice: the nodes of the
    finest level (the constriction) exact to 1e-8 of max |U_Z|, all nodes to
    1e-5 (measured 2.5e-6: the far fields of the residual loads dropped
    beyond MARGIN coarse cells)."""
    g = ring_grid(3)
    X, Y = g.XY
    rim = np.exp(-((np.hypot(X + 0.8, Y) - 0.6) / 0.05) ** 2)
    q = {"rim": rim, "hertz+rim": np.sqrt(np.clip(1 - X**2 - Y**2, 0, None)) + 3 * rim,
         "boundary": 0.2 + X / (5 * (1 + X**2 + Y**2)) + rim}[load]
    exact = LatticeElastic(g).apply(q)
    ne = NestedElastic(g)
    err = np.abs(ne.apply(q) - exact) / np.abs(exact).max()
    ids, _ = ne._out[g.depth]
    assert err[ids].max() < 1e-8, f"finest-level nodes: {err[ids].max():.1e}"
    assert err.max() < 1e-5, f"nested deflection error {err.max():.1e} of max |U_Z|"


def test_nested_error_falls_with_the_margin():
    """The dropped far fields decay with the target margin (residual loads
    with zero monopole, dipole and mean quadrupole): 4 → 16 coarse cells at
    least 2.5× smaller (measured 3.8×)."""
    g = ring_grid(3, width=0.08)
    X, Y = g.XY
    q = np.exp(-((np.hypot(X + 0.8, Y) - 0.6) / 0.05) ** 2)
    exact = LatticeElastic(g).apply(q)
    e = [np.abs(NestedElastic(g, margin=m).apply(q) - exact).max() for m in (4, 16)]
    assert e[0] / e[1] > 2.5, f"margin 4 → 16: error {e[0]:.1e} → {e[1]:.1e}"


def test_interpolated_strip_correction():
    """The outside-strip correction, interpolated from the root nodes beyond
    STRIP_EXACT root cells of ∂Ω₂, against its closed form at every node."""
    g = QuadGrid.uniform(3.0, 32)
    for k in range(2):
        s = g.cell_size
        cx, cy = -g.L + (g.ii + 0.5) * s, (g.jj + 0.5) * s
        g = g.refine(np.hypot(cx + 0.5, cy) < 2.8 - 0.5 * k)
    E = LatticeElastic(g)
    X, Y = g.XY
    q = X / (5 * (1 + X**2 + Y**2)) + 0.1
    bn, C = E._strip_correction()
    ref = C @ q[bn]
    err = np.abs(E._strip(q[E._bnodes]) - ref).max() / np.abs(ref).max()
    assert err < 1e-4, f"interpolated strip correction off by {err:.1e} of its maximum"


def test_coupled_problem_uses_nested_boxes_where_applicable():
    g = ring_grid(2)
    assert isinstance(CoupledProblem(g).elastic, NestedElastic)
    edge = QuadGrid.uniform(3.0, 16)
    edge = edge.refine(edge.ii < 2)                          # refined at X = −L
    assert not NestedElastic.applicable(edge)
    assert type(CoupledProblem(edge).elastic) is LatticeElastic


def test_tiles_of_the_finest_level(monkeypatch):
    """The finest level as tiles (forced here; by default only where they are
    cheaper than one box): a single tile is the one-box operator to rounding;
    tiles of 32 nodes, some away from the axis, keep the finest-level nodes
    within 3e-7 of max |U_Z| of the exact lattice convolution (measured
    1.3e-7: the other tiles' near loads, ≥ NEAR coarse cells away, come from
    the 6-point interpolation) and all nodes within 1e-5."""
    import fem_slip.model.elastic_nested as en
    monkeypatch.setattr(en, "TILE_GAIN", 100.0)
    g = ring_grid(3)
    X, Y = g.XY
    rim = np.exp(-((np.hypot(X + 0.8, Y) - 0.6) / 0.05) ** 2)
    for q in (rim, np.sqrt(np.clip(1 - X**2 - Y**2, 0, None)) + 3 * rim):
        one = NestedElastic(g, tile=None).apply(q)
        single = NestedElastic(g, tile=10**6)
        assert single._tiles is not None and len(single._tiles) == 1
        assert np.abs(single.apply(q) - one).max() < 1e-13 * np.abs(one).max(), "one tile differs from one box"
        tiled = NestedElastic(g, tile=32)
        assert len(tiled._tiles) > 5 and not all(t.X.axis for t in tiled._tiles), "no tiles away from the axis"
        exact = LatticeElastic(g).apply(q)
        err = np.abs(tiled.apply(q) - exact) / np.abs(exact).max()
        ids = np.concatenate([i for i, _ in tiled._out[g.depth]])
        assert err[ids].max() < 3e-7, f"finest-level nodes on tiles: {err[ids].max():.1e} (tolerance 3e-7)"
        assert err.max() < 1e-5, f"tiled deflection error {err.max():.1e} of max |U_Z|"
        # the vertices' assignment (pore flow) covers every vertex once
        v = tiled.apply(q, at="vertices")
        assert v.shape == (g.vertex_xy.shape[0],) and np.isfinite(v).all()


@pytest.mark.parametrize("kind", ["nested", "tiled", "lattice"])
def test_one_pass_gives_deflection_and_vertex_potential(kind, monkeypatch):
    """apply(q, at="both") is the pair (nodes with the strip subtracted, vertices without it)
    of two separate products, to rounding: the strip's share is interpolated down apart."""
    import fem_slip.model.elastic_nested as en
    g = ring_grid(3)
    if kind == "tiled":
        monkeypatch.setattr(en, "TILE_GAIN", 100.0)
    E = {"nested": lambda: NestedElastic(g), "tiled": lambda: NestedElastic(g, tile=32),
         "lattice": lambda: LatticeElastic(g)}[kind]()
    assert kind != "tiled" or len(E._tiles) > 5
    X, Y = g.XY
    q = np.sqrt(np.clip(1 - X**2 - Y**2, 0, None)) + np.exp(-((np.hypot(X + 0.8, Y) - 0.6) / 0.05) ** 2)
    q[g.boundary] = 1.0                                  # the strip acts: boundary loads
    n, v = E.apply(q, at="both")
    a, b = E.apply(q), E.apply(q, strip=False, at="vertices")
    assert np.abs(n - a).max() < 1e-13 * np.abs(a).max(), "nodes differ from apply(q)"
    assert np.abs(v - b).max() < 1e-13 * np.abs(b).max(), "vertices differ from apply(q, strip=False)"
    assert np.abs(a - E.apply(q, strip=False)).max() > 1e-6 * np.abs(a).max(), "the strip did not act"


@pytest.mark.parametrize("kind", ["nested", "tiled", "lattice"])
def test_single_precision_product_is_the_double_one_to_float32_rounding(kind, monkeypatch):
    """apply(q, single=True) (Newton's GMRES products) is the double product to float32 rounding:
    within 2e-6 of max |U_Z| (measured ~4e-7), not bit-equal (it did run in float32), for the
    nodes, the vertices and the pair of one pass."""
    import fem_slip.model.elastic_nested as en
    g = ring_grid(3)
    if kind == "tiled":
        monkeypatch.setattr(en, "TILE_GAIN", 100.0)
    E = {"nested": lambda: NestedElastic(g), "tiled": lambda: NestedElastic(g, tile=32),
         "lattice": lambda: LatticeElastic(g)}[kind]()
    X, Y = g.XY
    q = np.sqrt(np.clip(1 - X**2 - Y**2, 0, None)) + np.exp(-((np.hypot(X + 0.8, Y) - 0.6) / 0.05) ** 2)
    q[g.boundary] = 1.0
    for kw in (dict(), dict(strip=False, at="vertices"), dict(at="both")):
        d, f = (np.concatenate(u) if isinstance(u, tuple) else u     # at="both": a pair
                for u in (E.apply(q, **kw), E.apply(q, single=True, **kw)))
        err = np.abs(f - d).max() / np.abs(d).max()
        assert 1e-9 < err < 2e-6, f"{kw}: single against double {err:.1e} of max |U_Z|"


def test_kernel_table_is_unit_kernel():
    """The boxes read their kernels from one growing table: the same numbers as unit_kernel,
    bit for bit, for offset ranges on both sides of zero, before and after the table grows."""
    from fem_slip.model.elastic import unit_kernel
    from fem_slip.model.elastic_nested import _KernelTable
    table = _KernelTable()
    rng = np.random.default_rng(3)
    shapes = []
    for _ in range(12):
        a = np.arange(rng.integers(1, 200)) - rng.integers(0, 300)
        b = np.arange(rng.integers(1, 200)) + rng.integers(-50, 150)
        assert np.array_equal(table(a, b), unit_kernel(a[:, None], b[None, :]))
        shapes.append(table.T.shape)
    assert len(set(shapes)) > 1, "the table never grew: the test did not exercise growth"
    big = np.arange(_KernelTable.MAX + 2)
    assert np.array_equal(table(big[:3], big), unit_kernel(big[:3, None], big[None, :]))
