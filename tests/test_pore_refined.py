"""The FEM pore flow on refined (quadtree) films: the cap that refines with the film
(``meshes.FilmCapSpec``), ``DarcyFEM`` as an operator with hanging nodes, its exact
Jacobian block, and ``solve(…, accuracy=…, pore=fem)`` against the half-space map
(docs/pore-flow.md, "Refined films")."""
import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from fem_slip import PoreFlowOptions, State, solve
from fem_slip.model.coupled import CoupledProblem
from fem_slip.model.grid import FilmGrid
from fem_slip.model.porous.fem_map import DarcyFEM
from fem_slip.model.porous.halfspace_map import DarcyHalfSpace
from fem_slip.model.porous.meshes import FilmCapSpec
from fem_slip.model.quadtree import QuadGrid
from fem_slip.params import ParameterError


def corner_grid(n0=8, levels=2):
    """Refined twice around (X, Y) = (−1, 0.5), ≥ 3 root cells from ∂Ω₂."""
    g = QuadGrid.uniform(3.0, n0)
    for _ in range(levels):
        s = g.cell_size
        cx, cy = -g.L + (g.ii + 0.5) * s, (g.jj + 0.5) * s
        g = g.refine(np.hypot(cx + 1.0, cy - 0.5) < 0.6)
    return g


# cheap caps: the tests check identities, not accuracy
CHEAP = dict(factor=2.0, rate=0.6, h_far=3.0, radius=8.0)


# -- the size field ------------------------------------------------------------------
def test_cap_size_follows_the_leaves_and_is_graded():
    g = corner_grid()
    spec = FilmCapSpec.from_quadtree(g, factor=1.0, rate=0.3)
    deep = np.flatnonzero(g.depths == g.depth)
    s = g.cell_size
    cx, cy = -g.L + (g.ii + 0.5) * s, (g.jj + 0.5) * s
    for k in deep[:20]:
        assert spec.size(cx[k], cy[k], 0.0) == pytest.approx(g.h), "base size ≠ factor × the leaf beneath"
    assert spec.size(0.0, 2.9, 0.0) == pytest.approx(g.h0), "an unrefined root leaf far from the refinement"
    ds = g.h0 / 2**FilmCapSpec.RASTER_DEPTH
    r = spec.raster
    steps = max(np.abs(np.diff(r, axis=0)).max(), np.abs(np.diff(r, axis=1)).max())
    assert steps <= 0.3 * ds * (1 + 1e-9), f"size grows by {steps / ds:.3f} per unit length, more than the rate 0.3"
    # out of Ω₂ and up into the volume at the rate, capped at h_far
    assert spec.size(g.L + 1.0, 0.5, 0.0) == pytest.approx(g.h0 + 0.3)
    assert spec.size(cx[deep[0]], cy[deep[0]], 2.0) == pytest.approx(g.h + 0.6)
    assert spec.size(0.0, 0.0, 100.0) == spec.h_far
    # the key is the content: the same leaves the same key, other leaves another
    assert FilmCapSpec.from_quadtree(corner_grid(), factor=1.0, rate=0.3).key() == spec.key()
    assert FilmCapSpec.from_quadtree(corner_grid(levels=1), factor=1.0, rate=0.3).key() != spec.key()
    assert FilmCapSpec.from_quadtree(g, factor=1.0, rate=0.25).key() != spec.key()


def test_cap_resolution_is_refined_with_the_film():
    """The grading slope falls with the finest leaf: the level sequence refines the volume too."""
    for degree in (1, 2):
        root, fine = FilmCapSpec.resolution(degree, 1.0), FilmCapSpec.resolution(degree, 1 / 16)
        assert fine["rate"] == pytest.approx(root["rate"] / 2)
        assert fine["factor"] == root["factor"]
    # the far size: 3 r0, on a sphere beyond 33 r0 0.09 R_s (R/h0 = 1e4: R_s = 100 r0, 9 r0)
    assert FilmCapSpec.resolution(2, 1.0)["h_far"] == 3.0
    assert FilmCapSpec.resolution(2, 1.0, "sphere", 1000**0.5)["h_far"] == 3.0
    assert FilmCapSpec.resolution(2, 1.0, "sphere", 100.0)["h_far"] == pytest.approx(9.0)
    assert FilmCapSpec.resolution(2, 1.0, "halfspace", 100.0)["h_far"] == 3.0


# -- the operator --------------------------------------------------------------------
def test_operator_on_an_unrefined_quadtree_is_the_dense_map():
    """An unrefined quadtree numbers its nodes as the FilmGrid: the operator D P and d0
    equal the dense map's on the same cap mesh."""
    q = QuadGrid.uniform(3.0, 8)
    spec = FilmCapSpec.from_quadtree(q, **CHEAP)
    dense = DarcyFEM(FilmGrid(3.0, 8), spec, store=None)
    op = DarcyFEM(q, spec, near=DarcyHalfSpace(q))
    P = np.exp(-(q.xy**2).sum(1))
    assert isinstance(dense.D, np.ndarray) and not isinstance(op.D, np.ndarray)
    ref = dense.D @ P
    assert np.abs(op.D @ P - ref).max() < 1e-12 * np.abs(ref).max()
    assert np.abs(op.d0 - dense.d0).max() < 1e-12 * np.abs(dense.d0).max()


@pytest.mark.parametrize("degree", [1, 2])
def test_refined_operator_restricts_to_the_root_map(degree):
    """On one cap mesh the root grid's Q1 space is nested in the quadtree's (R: root → quadtree
    nodal values, exact), so the trace and the test functions agree: Rᵀ D_fine R = D_root. This
    checks the refined operator itself, hanging nodes included, against the dense map."""
    g = corner_grid()
    root = FilmGrid(g.L, g.n0)
    spec = FilmCapSpec.from_quadtree(g, **CHEAP)
    dense = DarcyFEM(root, spec, degree, store=None)
    op = DarcyFEM(g, spec, degree, near=DarcyHalfSpace(g))
    R = g.transfer_from(root)
    rng = np.random.default_rng(5)
    X, Y = (np.ravel(a) for a in root.XY)
    for P in (np.exp(-(X**2 + Y**2) / 0.5), rng.standard_normal(root.size)):
        ref = dense.D @ P
        err = np.abs(R.T @ (op.D @ (R @ P)) - ref).max() / np.abs(ref).max()
        assert err < 1e-10, f"P{degree}: Rᵀ D_fine R differs from the root map by {err:.2e}"
    assert np.abs(R.T @ op.d0 - dense.d0).max() < 1e-10 * np.abs(dense.d0).max()


@pytest.mark.parametrize("degree", [1, 2])
def test_transfer_with_hanging_nodes(degree):
    """The film → base transfer reproduces a linear field exactly (hanging vertices included) and
    the mixed mass integrates the film's partition of unity over the base inside Ω₂."""
    g = corner_grid()
    spec = FilmCapSpec.from_quadtree(g, **CHEAP)
    m = DarcyFEM(g, spec, degree, near=DarcyHalfSpace(g))
    X, Y = g.XY
    f = 1.0 + 0.3 * X - 0.2 * Y
    from fem_slip.fem import backend as fx
    xyz = fx.dof_coordinates(m.space)[m.base]
    inside = (np.abs(xyz[:, 0]) <= g.L) & (xyz[:, 1] <= g.L)
    err = np.abs((m.T @ f)[inside] - (1.0 + 0.3 * xyz[inside, 0] - 0.2 * xyz[inside, 1])).max()
    assert err < 1e-12, f"Q1 transfer of a linear field off by {err:.2e}"
    assert np.all((m.T @ f)[~inside] == 0.0)
    # Σ_j φ_j = 1 on Ω₂, so for a base function ψ_i supported inside Ω₂, Σ_j G_ji = ∫ ψ_i (the base
    # mass row sum): the quadrature is exact for the polynomial ψ_i
    well_inside = (np.abs(xyz[:, 0]) < g.L - 2.0) & (xyz[:, 1] < g.L - 2.0)
    colsum, mass = np.asarray(m.G.sum(0)).ravel(), np.asarray(m.M_B.sum(1)).ravel()
    err = np.abs(colsum[well_inside] - mass[well_inside]).max() / mass[well_inside].max()
    assert well_inside.sum() > 20 and err < 1e-12, f"mixed mass misses the partition of unity by {err:.2e}"


def test_pore_jacobian_block_matches_finite_differences_on_a_refined_mesh():
    """The coupled Jacobian with the FEM operator map (c D, exact: the map is linear), matrix-free,
    against central differences of the residual on a quadtree with hanging nodes."""
    g = corner_grid(n0=12, levels=2)
    pb = CoupledProblem(g)
    hs = DarcyHalfSpace(g, film=pb.film, elastic=pb.elastic)
    pb.set_darcy(DarcyFEM(g, FilmCapSpec.from_quadtree(g, **CHEAP), near=hs))
    for Cr in (0.0, 2.0):
        pb.set_state(State(lam=0.1, Cr=Cr, kappa=2.07e-3))
        z = pb.initial_guess()
        v = np.random.default_rng(3).standard_normal(z.size)
        v /= np.abs(v).max()
        eps = 1e-6 * max(1.0, np.abs(z).max())
        fd = (pb.residual(z + eps * v) - pb.residual(z - eps * v)) / (2 * eps)
        mv, _ = pb.jacobian_operator(z)
        err = np.abs(mv(v) - fd).max() / np.abs(fd).max()
        # the pore block is ~1e-3 of the whole here (dropping it errs by 1e-3): 1e-9 sees it
        assert err < 1e-9, f"C_r={Cr}: Jacobian with the FEM pore block off finite differences by {err:.2e}"
        # and the pore block alone: c D_ff v against differences of the pore load (free rows)
        P = pb.pressure(z[: pb.n_free])
        e = np.zeros(g.size)
        e[g.free] = v[: pb.n_free]
        fd_pore = (pb.pore_load(P + eps * e) - pb.pore_load(P - eps * e))[g.free] / (2 * eps)
        blk = pb.film_pressure_block(sp.csr_matrix((g.free.size,) * 2)) @ v[: pb.n_free]
        rel = np.abs(blk - fd_pore / pb.h2).max() / np.abs(fd_pore / pb.h2).max()
        assert rel < 1e-8, f"C_r={Cr}: pore block off the pore load's differences by {rel:.2e}"


def test_operator_needs_a_near_map_for_preconditioners():
    q = QuadGrid.uniform(3.0, 8)
    m = DarcyFEM(q, FilmCapSpec.from_quadtree(q, **CHEAP))
    with pytest.raises(RuntimeError, match="near="):
        m.near(1)


# -- refined solves -----------------------------------------------------------------
def test_refined_fem_state_agrees_with_the_half_space_map():
    """The FEM half ball on caps refined with the film reaches the request and lands within the
    two estimates of the half-space map's answer (P2: measured 0.0–0.2 % at accuracy 0.01)."""
    s = State(lam=0.3, kappa=2.07e-4)
    fem = solve(s, accuracy=0.03, pore=PoreFlowOptions(engine="fem", degree=2))
    hs = solve(s, accuracy=0.03)
    assert fem.converged and fem.accuracy["reached"], fem.accuracy
    assert (fem.darcy.engine, fem.darcy.degree, fem.darcy.cap_radius) == ("fem", 2, FilmCapSpec.RADIUS)
    assert fem.darcy.cap_h_min == pytest.approx(FilmCapSpec.FACTOR[2] * fem.grid.h)
    assert hs.darcy.engine == "halfspace"
    for key in ("H_min", "F_D", "Q"):
        a, b = getattr(fem, key), getattr(hs, key)
        tol = max(0.01, 2 * (fem.error_estimate[key] + hs.error_estimate[key]))
        assert abs(a / b - 1) < tol, f"{key}: FEM {a:.6g} vs half-space {b:.6g} (tolerance {tol:.3g})"
    # the Result keeps the map for pore.vtu, not its factorisation (refactorised on demand)
    assert fem.pore_map is not None and fem.pore_map._chol is None
    n = fem.pore_map.factorizations
    assert fem.pore_map.pore_pressure(fem.P) is not None and fem.pore_map.factorizations == n + 1


def test_refined_pore_options_are_checked():
    s = State(lam=0.3, kappa=2.07e-4)
    with pytest.raises(ParameterError, match="engine='bem'"):
        solve(s, accuracy=0.05, pore=PoreFlowOptions(engine="bem"))
    with pytest.raises(ParameterError, match="cap="):
        solve(s, accuracy=0.05, pore=PoreFlowOptions(cap="fine"))
    with pytest.raises(ParameterError, match="degree=2.*engine='halfspace'"):
        PoreFlowOptions(engine="halfspace", degree=2)


def test_stick_spec_pore_flow_is_what_runs():
    """StickSpec's darcy says the engine a run uses (fem on presets, halfspace on refined films
    unless fem is asked for); options that would not act are refused."""
    from fem_slip.workflows.sticking import StickSpec
    assert StickSpec(kappa=2.07e-3).darcy == "fem"
    assert StickSpec(kappa=2.07e-3, mesh="adaptive", accuracy=0.01).darcy == "halfspace"
    fem = StickSpec(kappa=2.07e-3, mesh="adaptive", accuracy=0.01, darcy="fem", degree=2, geometry="sphere")
    assert fem.pore_options() == PoreFlowOptions(engine="fem", degree=2, geometry="sphere")
    with pytest.raises(ParameterError, match="darcy='bem'"):
        StickSpec(kappa=2.07e-3, mesh="adaptive", accuracy=0.01, darcy="bem")
    with pytest.raises(ParameterError, match="degree=2"):
        StickSpec(kappa=2.07e-3, mesh="adaptive", accuracy=0.01, degree=2)


def test_cli_solve_accuracy_with_the_fem_sphere(tmp_path):
    """`solve --accuracy --darcy fem --geometry sphere --degree 2` acts: result.json records the
    engine, geometry, degree, radius √(R/h0) and mesh size used, and pore.vtu is written."""
    out = tmp_path / "s"
    p = subprocess.run([sys.executable, "-m", "fem_slip", "solve", "--lam", "0.3", "--kappa", "2.07e-4",
                        "--R-over-h0", "20", "--accuracy", "0.05", "--darcy", "fem", "--geometry", "sphere",
                        "--degree", "2", "--out", str(out), "--vtk"], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    d = json.loads((out / "result.json").read_text())["darcy"]
    assert (d["engine"], d["geometry"], d["degree"], d["far_bc"]) == ("fem", "sphere", 2, "dirichlet")
    assert d["cap_radius"] == pytest.approx(20**0.5) and d["volume_dofs"] > 0 and d["cap_h_min"] > 0
    assert (out / "pore.vtu").stat().st_size > 0


def test_half_space_map_on_a_preset():
    """`--darcy halfspace` on a uniform preset: the dense 1/r map, within 1 % of the BEM in H_min
    (both are the half-space formulation; the BEM's Q is 3.5 % low, its flux truncated at its
    grid's edge: docs/pore-flow.md) and projected to fit in memory."""
    from fem_slip import limits
    s = State(lam=0.3, kappa=2.07e-4)
    hs = solve(s, "coarse", pore=PoreFlowOptions(engine="halfspace"))
    bem = solve(s, "coarse", pore=PoreFlowOptions(engine="bem"))
    assert hs.converged and hs.darcy.engine == "halfspace" and hs.pore_map is None
    for key, tol in (("H_min", 0.01), ("Q", 0.05)):
        assert abs(getattr(hs, key) / getattr(bem, key) - 1) < tol, (key, getattr(hs, key), getattr(bem, key))
    assert limits.dense_map_gb(4753, "halfspace") > 0.84, "under the measured 0.84 GB peak on `fine`"


def test_critical_branch_ends_use_the_pore_flow_asked_for():
    """critical's branch ends: on presets the sweep's pore flow (degree and geometry too), on
    refined films `refined_darcy` with the sweep's degree and geometry; critical.json says which."""
    from fem_slip.workflows.critical import CriticalSpec
    pre = CriticalSpec.of(2.07e-3, darcy="fem", degree=2, geometry="sphere").branch_spec(0.5)
    assert (pre.mesh, pre.Cr, pre.pore_options()) == (
        "presets", 0.5, PoreFlowOptions(engine="fem", degree=2, geometry="sphere"))
    hs = CriticalSpec.of(2.07e-3, accuracy=0.02).branch_spec(0.5)
    assert (hs.mesh, hs.darcy, hs.accuracy) == ("adaptive", "halfspace", 0.02)
    fem = CriticalSpec.of(2.07e-3, accuracy=0.02, refined_darcy="fem", degree=2, geometry="sphere").branch_spec(1)
    assert (fem.mesh, fem.pore_options()) == ("adaptive", PoreFlowOptions(engine="fem", degree=2, geometry="sphere"))
    with pytest.raises(ParameterError, match="refined_darcy='fem'.*accuracy="):
        CriticalSpec.of(2.07e-3, refined_darcy="fem")
    with pytest.raises(ParameterError, match="refined_darcy='bem'"):
        CriticalSpec.of(2.07e-3, accuracy=0.02, refined_darcy="bem")


def test_critical_records_its_pore_flows_and_keeps_branch_ends_of_another_apart(tmp_path):
    """critical.json's sweep_darcy/branch_darcy name the engines (degree and geometry with fem
    only); an --out whose refined branch ends ran another pore flow is refused, not overwritten."""
    from fem_slip.workflows.critical import CriticalSpec, _check_branch_dirs, _pore_record
    assert _pore_record(PoreFlowOptions(engine="bem")) == {"engine": "bem"}
    assert _pore_record(PoreFlowOptions(degree=2, geometry="sphere")) == {
        "engine": "fem", "degree": 2, "geometry": "sphere"}
    fem = CriticalSpec.of(2.07e-4, accuracy=0.02, refined_darcy="fem", degree=2, geometry="sphere")
    d = tmp_path / "branch_Cr=0.18"
    d.mkdir()
    stored = {"spec": {"Cr": 0.18, "mesh": "adaptive", "darcy": "halfspace"}, "darcy": {"engine": "halfspace"}}
    (d / "stick.json").write_text(json.dumps(stored))
    _check_branch_dirs(CriticalSpec.of(2.07e-4, accuracy=0.02), tmp_path)         # the same: resumes
    with pytest.raises(ParameterError, match="another pore flow.*branch_Cr=0.18: halfspace"):
        _check_branch_dirs(fem, tmp_path)
    stored = {"spec": {"Cr": 0.18, "darcy": "fem", "degree": 1, "geometry": "sphere"}, "darcy": {"engine": "fem"}}
    (d / "stick.json").write_text(json.dumps(stored))
    with pytest.raises(ParameterError, match="degree 1"):
        _check_branch_dirs(fem, tmp_path)


def test_cli_critical_pore_options_act_or_are_refused(tmp_path, monkeypatch, capsys):
    """`critical --accuracy --darcy fem --geometry sphere --degree 2` reaches the sweeps and the
    refined branch ends; 3D options with the half-space map (the --accuracy default) and --darcy
    bem with --accuracy are refused (exit 2, one line naming the option)."""
    from fem_slip import cli
    from fem_slip.workflows import critical
    seen = []

    def fake(spec, out_dir, **kw):
        seen.append(spec)
        raise RuntimeError("stopped by the test")

    monkeypatch.setattr(critical, "critical_repulsion", fake)
    base = ["critical", "--kappa", "2.07e-4", "--out", str(tmp_path / "c"), "--jobs", "1"]
    assert cli.main(base + ["--accuracy", "0.02", "--darcy", "fem", "--geometry", "sphere", "--degree", "2"]) == 3
    s = seen.pop()
    assert (s.refined_darcy, s.sweep.darcy, s.sweep.degree, s.sweep.geometry) == ("fem", "fem", 2, "sphere")
    assert s.branch_spec(1.0).pore_options() == s.sweep.pore()
    assert "about 15 min each (fem pore flow" in capsys.readouterr().err, "the cost note knows the engine"
    assert cli.main(base + ["--accuracy", "0.02"]) == 3
    s = seen.pop()
    assert (s.refined_darcy, s.sweep.darcy) == ("halfspace", "fem")
    assert cli.main(base + ["--accuracy", "0.02", "--darcy", "bem"]) == 3       # the BEM's own formulation
    s = seen.pop()
    assert (s.refined_darcy, s.sweep.darcy) == ("halfspace", "bem")
    assert "the refined branch ends its formulation on refined films" in capsys.readouterr().err
    for extra, option in ((["--accuracy", "0.02", "--geometry", "sphere"], "--geometry"),
                          (["--accuracy", "0.02", "--darcy", "halfspace", "--degree", "2"], "--degree"),
                          (["--darcy", "bem", "--degree", "2"], "--degree")):
        assert cli.main(base + extra) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and option in err[0], (extra, err)
    assert not seen


def test_sweep_geometry_reaches_the_pore_flow_and_old_sweeps_resume():
    """SweepSpec.geometry is the cap's shape; a sweep.json stored before the field existed
    (its args without `geometry`) still matches a half-ball spec."""
    from fem_slip.workflows.sweep import SweepSpec
    s = SweepSpec(kappa=2.07e-3, Cr=0.0, preset="coarse", geometry="sphere")
    assert s.pore() == PoreFlowOptions(engine="fem", geometry="sphere")
    assert "geometry" not in SweepSpec(kappa=2.07e-3, Cr=0.0).signature()
    assert s.signature()["geometry"] == "sphere"
    with pytest.raises(ParameterError, match="geometry"):
        SweepSpec(kappa=2.07e-3, Cr=0.0, darcy="bem", geometry="sphere")


def test_a_cap_factorisation_over_the_memory_limit_is_refused_before_it_is_made():
    """A near-contact state's refined cap can need more memory than the film's projection says
    (a sphere at 1.05 λ_s grew to 22.8 GB): the cap's MUMPS factorisation is projected first
    (2.2 n^1.456 entries of 10 bytes, over the measured 5.7 GB at 726 k unknowns) and refused by
    MemoryLimit."""
    from fem_slip import limits
    q = QuadGrid.uniform(3.0, 8)
    d = DarcyFEM(q, FilmCapSpec.from_quadtree(q, **CHEAP), 1, "robin")
    n, made = d.A_II.shape[0], d.factorizations
    assert 0.0 < limits.cap_factor_gb(n) < 0.1 and limits.cap_factor_gb(8 * n) > 15 * limits.cap_factor_gb(n)
    assert 5.7 < limits.cap_factor_gb(726_322) < 8.0, "measured 5.7 GB (MUMPS INFOG(22)) at 726 k unknowns"
    assert 0.88 < limits.cap_factor_gb(136_499, "preset") < 1.2, "`fine` sphere P2: measured 882 MB"
    d.release()
    try:
        limits.configure(max_memory_gb=limits.rss_gb() + 0.5 * limits.cap_factor_gb(n))
        with pytest.raises(limits.MemoryLimit, match=f"3D cap of {n} unknowns"):
            d.apply(np.ones(q.size))
        assert d.factorizations == made
        limits.configure(max_memory_gb=limits.rss_gb() + 1.0)
        assert np.all(np.isfinite(d.apply(np.ones(q.size)))) and d.factorizations == made + 1
    finally:
        limits.configure(None)
