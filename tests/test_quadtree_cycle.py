"""The multilevel cycle on a film's coarser quadtrees (solvers/precond/quadtree_cycle.py):
its pieces against dense algebra, and its iteration counts against the depth of the tree."""
import numpy as np
import pytest
import scipy.sparse.linalg as spla

from fem_slip import State, solve
from fem_slip.fem import backend as fx
from fem_slip.model.grid import FilmGrid
from fem_slip.model.quadtree import QuadGrid
from fem_slip.options import SolverOptions
from fem_slip.params import ParameterError
from fem_slip.solvers import adaptive
from fem_slip.solvers.newton import newton
from fem_slip.solvers.precond import TwoLevel
from fem_slip.solvers.precond.multilevel import quadtree_transfer
from fem_slip.solvers.precond.quadtree_cycle import QuadtreeCycle, Transfer, chain

LUBRICATED = State(lam=0.05, kappa=2.07e-4)     # the film block carries the load: H_min = 0.05


def gmres_iterations(pb, z, pc, rtol=1e-6, seed=0):
    """Right-preconditioned GMRES iterations for J x = b, b random, to rtol (no restart)."""
    matvec, n = pb.jacobian_operator(z)
    count = [0]

    def op(v):
        count[0] += 1
        return matvec(pc.apply(v))

    b = np.random.default_rng(seed).standard_normal(n)
    _, info = fx.gmres(spla.LinearOperator((n, n), matvec=op, dtype=float), b, rtol, restart=300)
    assert info == 0, "GMRES did not converge within 300 iterations"
    return count[0]


@pytest.fixture(scope="module")
def hierarchy():
    """The adaptive loop's grids at the lubricated state, each refined from the last and solved:
    [(problem, z, its cycle)], coarsest first (levels of 2145 … ~12 k nodes)."""
    root = FilmGrid.preset("default")
    sv = adaptive.LevelSolver(root, 1e-8, 40, None, permeable=True, precond="cycle")
    pb, pc = sv.problem(QuadGrid.uniform(root.L, root.n, root.symmetric, name="adaptive"))
    pb.set_state(LUBRICATED)
    z, rep = newton(pb, pb.initial_guess(), 1e-8, 40, precond=pc)
    assert rep.converged
    out, tau = [(pb, z, pc)], adaptive.TAU0
    while len(out) < 5:
        nxt = adaptive.refined_grid(pb, z, tau, LUBRICATED)
        tau /= 2
        if nxt is None or nxt.grid.size < adaptive.GROWTH * pb.grid.size:
            continue
        pb, pc = sv.problem(nxt.grid, nxt.parent())
        pb.set_state(LUBRICATED)
        z, rep = newton(pb, pb.pack(nxt.P, nxt.H), 1e-8, 40, precond=pc)
        assert rep.converged, f"level {len(out)}: {rep.status}"
        out.append((pb, z, pc))
    return sv, out


def test_the_root_cycle_is_the_exact_inverse(hierarchy):
    """On the unrefined quadtree a cycle over the root alone is the root's dense LU (Π = W = I;
    its Galerkin blocks are the film's own) plus a smoothing of a zero residual: J⁻¹ to
    rounding. (The adaptive loop's unrefined level uses the near-field LU: nothing to cycle.)"""
    sv, levels = hierarchy
    pb, z, near = levels[0]
    assert isinstance(near, TwoLevel)
    pc = QuadtreeCycle([sv._root_level], dtype=np.float64)
    pc.refresh(pb, z)
    matvec, n = pb.jacobian_operator(z)
    v = np.random.default_rng(1).standard_normal(n)
    err = np.abs(pc.apply(matvec(v)) - v).max() / np.abs(v).max()
    assert err < 1e-8, f"M⁻¹ J v differs from v by {err:.1e} (tolerance 1e-8: the exact Jacobian, double LU)"


def test_the_incomplete_near_field_lu_takes_as_many_iterations(hierarchy):
    """Newton's near-field preconditioner on a quadtree is an incomplete LU (``near_ilu``,
    ``film.sparse_ilu``): on the finest level of the hierarchy (~12 k nodes) GMRES to 1e-6 takes
    at most two iterations more with it than with the exact LU (measured: the same), and to
    1e-10 it still converges (no floor: the factors are double)."""
    sv, levels = hierarchy
    pb, z, _ = levels[-1]
    transfer = quadtree_transfer(sv.root, pb.grid)
    lu = TwoLevel(sv.coarse, transfer=transfer, cycle="near")
    ilu = TwoLevel(sv.coarse, transfer=transfer, cycle="near", incomplete=True, fallback=lu)
    for pc in (lu, ilu):
        pc.refresh(pb, z)
    assert (lu.name, ilu.name) == ("near_lu", "near_ilu")
    a, b = gmres_iterations(pb, z, lu), gmres_iterations(pb, z, ilu)
    assert b <= a + 2, f"GMRES to 1e-6: {b} iterations with the incomplete LU, {a} with the exact one"
    gmres_iterations(pb, z, ilu, rtol=1e-10)


def test_the_exact_near_field_lu_backs_up_the_incomplete_one_and_the_cycle(hierarchy):
    """Where GMRES fails even with a fresh preconditioner Newton takes the step with its fallback:
    the exact near-field LU behind both the incomplete one (the unrefined level) and the cycle (the
    refined ones); the incomplete one on the whole pore block first falls back on itself, for good,
    with the pore block on K_near's pattern; with repulsion the split two-level cycle is exact
    already and has none."""
    sv, levels = hierarchy
    for k, (pb, z, pc) in enumerate(levels):
        pc.refresh(pb, z)
        fb = pc.fallback()
        if k == 0:                      # the near-field ILU at a permeable state
            assert fb is pc and not pc.whole_pore, "first: itself, with the narrow pore block"
            assert pc.fallback() is not pc, "asked again before a refresh: on to the exact LU"
            fb.refresh(pb, z)
            assert fb.name == "near_ilu" and not fb._whole_now
            fb = pc.fallback()
            pc.whole_pore = True        # (the module's fixture: as the loop built it)
            pc.refresh(pb, z)
        assert fb is not None and isinstance(fb, TwoLevel) and not fb.incomplete, (pc.name, fb)
        fb.refresh(pb, z)
        assert fb.name == "near_lu"
    assert [pc.name for _, _, pc in levels] == ["near_ilu"] + ["cycle"] * (len(levels) - 1)
    pb, z, _ = levels[0]
    rep = adaptive.LevelSolver(FilmGrid.preset("default"), 1e-8, 40, None, permeable=True)
    pr, pcr = rep.problem(pb.grid)
    pr.set_state(State(lam=0.05, kappa=2.07e-4, Cr=2.0))
    pcr.refresh(pr, pr.initial_guess())
    # the split cycle falls back on itself, switched for good to the whole near-field Jacobian's ILU
    assert pcr.name == "two_level" and pcr.fallback() is pcr and pcr.full_smoother and pcr.split_switched
    pcr.refresh(pr, pr.initial_guess())
    assert pcr.name == "near_ilu", pcr.name


def test_galerkin_blocks_are_the_triple_products(hierarchy):
    """Transfer.galerkin is W A Π on the free nodes and W B Π with the gap on all nodes, and a
    constant restricts to itself (W's rows average)."""
    _, levels = hierarchy
    (pc_, _, _), (pf, zf, _) = levels[1], levels[2]
    T = Transfer(pc_.grid, pf.grid)
    _, A, B = pf.film_blocks(zf)
    Ac, Bc = T.galerkin(A, B)
    Pi, W, _ = quadtree_transfer(pc_.grid, pf.grid)
    fc, ff = pc_.grid.free, pf.grid.free
    Pd, Wd = Pi.toarray(), W.toarray()
    ref_A = Wd[np.ix_(fc, ff)] @ A.toarray() @ Pd[np.ix_(ff, fc)]
    ref_B = Wd[np.ix_(fc, ff)] @ B.toarray() @ Pd
    assert np.abs(Ac.toarray() - ref_A).max() <= 1e-12 * np.abs(ref_A).max()
    assert np.abs(Bc.toarray() - ref_B).max() <= 1e-12 * np.abs(ref_B).max()
    assert np.allclose(T.W_ff @ np.ones(ff.size), 1.0, atol=1e-12)


def test_a_level_joins_the_cycle_when_coarse_enough(hierarchy):
    """chain(): the parent grid becomes a level of its child's cycle only at ≥ RATIO × the nodes
    of the last level (close levels would double a cycle's work for nothing)."""
    from fem_slip.solvers.precond import quadtree_cycle as qc
    sv, levels = hierarchy
    root = [sv._root_level]
    same = levels[0][0]                       # the unrefined quadtree: the root's own nodes
    assert len(chain(root, same)) == 1
    big = next(pb for pb, _, _ in levels if pb.grid.size >= qc.RATIO * root[0].grid.size)
    ext = chain(root, big)
    assert len(ext) == 2 and ext[1].grid is big.grid and ext[1].transfer.coarse is root[0].grid


def test_iterations_do_not_grow_with_the_depth(hierarchy):
    """To a relative residual of 1e-6 on a random right-hand side, the cycle's GMRES iterations
    stay within 10 at every level; the near-field LU's grow with the depth (17 → 31 here) and
    exceed the cycle's by 2× on the deepest level (measured: benchmarks/results/multilevel.md)."""
    sv, levels = hierarchy
    cyc, near = [], []
    for pb, z, pc in levels[1:]:
        pc.refresh(pb, z)
        cyc.append(gmres_iterations(pb, z, pc))
        tl = TwoLevel(sv.coarse, transfer=quadtree_transfer(sv.root, pb.grid), cycle="near")
        tl.refresh(pb, z)
        near.append(gmres_iterations(pb, z, tl))
    sizes = [pb.grid.size for pb, _, _ in levels[1:]]
    assert max(cyc) <= 10, f"cycle iterations {cyc} on {sizes} nodes (bound 10)"
    assert max(cyc) - min(cyc) <= 2, f"cycle iterations {cyc} grow with the depth ({sizes} nodes)"
    assert near[-1] >= 2 * cyc[-1], f"near-field LU {near} vs cycle {cyc}: the cycle should halve them"


def test_the_cycle_refuses_repulsion(hierarchy):
    sv, levels = hierarchy
    pb, z, pc = levels[1]
    pb.set_state(LUBRICATED.with_(Cr=1.0))
    try:
        with pytest.raises(ValueError, match="C_r = 0"):
            pc.refresh(pb, np.zeros(pb.n_unknowns()))
    finally:
        pb.set_state(LUBRICATED)


def test_precond_option_is_validated():
    with pytest.raises(ParameterError, match="precond"):
        SolverOptions(precond="multigrid")
    for choice in ("cycle", "near"):
        with pytest.raises(ParameterError, match=f"precond='{choice}' acts on refined films only"):
            solve(State(lam=0.1), grid="coarse", solver=SolverOptions(precond=choice))
    with pytest.raises(ParameterError, match="Cr = 0"):
        solve(State(lam=0.1, Cr=1.0), solver=SolverOptions(precond="cycle"), accuracy=0.02)


def test_cycle_solve_gives_the_same_answer():
    """The preconditioner changes the iterations, not the state: the accurate solve of the
    lubricated state agrees with the default preconditioner's to the Newton tolerance."""
    a = solve(LUBRICATED, accuracy=0.02)
    b = solve(LUBRICATED, accuracy=0.02, solver=SolverOptions(precond="cycle"))
    assert SolverOptions().precond == "auto"      # the half-space path's default: the near-field LU
    assert a.report.converged and b.report.converged
    for key in ("H_min", "F_D", "F_L", "Q"):
        x, y = getattr(a.observables, key), getattr(b.observables, key)
        assert abs(x - y) <= 1e-7 * abs(x), f"{key}: {x} (auto) vs {y} (cycle)"
    lv = b.accuracy["levels"]
    assert [L["nodes"] for L in lv] == [L["nodes"] for L in a.accuracy["levels"]]
    assert sum(L["gmres"] for L in lv[1:]) < sum(L["gmres"] for L in a.accuracy["levels"][1:])
    # result.json says which preconditioner ran on each level: the unrefined root has no coarser quadtree
    assert [L["precond"] for L in a.accuracy["levels"]] == ["near_ilu"] * len(lv)
    assert [L["precond"] for L in lv] == ["near_ilu"] + ["cycle"] * (len(lv) - 1)
    assert all(L["fallback_steps"] == 0 for L in lv), lv


def test_policy_takes_the_cycle_where_products_are_3d_solves():
    from fem_slip.solvers.precond.policy import uses_quadtree_cycle
    q, u = QuadGrid.uniform(3.0, 6), FilmGrid(3.0, 6)
    assert uses_quadtree_cycle(q, False, True) and not uses_quadtree_cycle(q, False, False)
    assert uses_quadtree_cycle(q, False, False, "cycle") and not uses_quadtree_cycle(q, False, True, "near")
    assert not uses_quadtree_cycle(q, True, True, "cycle"), "the cycle has no gap unknowns"
    assert not uses_quadtree_cycle(u, False, True, "cycle"), "a uniform grid has no coarser quadtrees"


def test_cli_refuses_precond_without_accuracy():
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-m", "fem_slip", "solve", "--lam", "0.1", "--precond", "cycle"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "precond" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
