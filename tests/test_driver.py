"""The driver's interface: validated options, the cache object, grid
resolution ("auto" in the library and in sweeps), the version flag."""
import subprocess
import sys

import pytest

import fem_slip
from fem_slip import FilmGrid, ParameterError, PoreFlowOptions, SolverOptions, State
from fem_slip.driver import Cache, hierarchy, resolve_grid
from fem_slip.model.porous.meshes import CapMeshSpec


@pytest.mark.parametrize("kw,name", [
    (dict(tol=0.0), "tol"), (dict(tol=1.5), "tol"), (dict(tol=float("nan")), "tol"),
    (dict(max_iterations=0), "max_iterations"), (dict(max_iterations=2.5), "max_iterations"),
    (dict(solver="bfgs"), "solver"), (dict(picard_omega=0.0), "picard_omega"),
    (dict(picard_omega=1.5), "picard_omega"), (dict(picard_rule="fast"), "picard_rule"),
    (dict(picard_max_iterations=0), "picard_max_iterations")])
def test_solver_options_reject_bad_values_by_name(kw, name):
    with pytest.raises(ParameterError, match=f"^{name}="):
        SolverOptions(**kw)


@pytest.mark.parametrize("kw,name", [
    (dict(engine="fmm"), "engine"), (dict(geometry="cube"), "geometry"), (dict(degree=3), "degree"),
    (dict(degree=True), "degree"), (dict(far_bc="neumann"), "far_bc"), (dict(cap="huge"), "cap"),
    (dict(cap=3.0), "cap")])
def test_pore_flow_options_reject_bad_values_by_name(kw, name):
    with pytest.raises(ParameterError, match=f"^{name}="):
        PoreFlowOptions(**kw)


def test_solve_rejects_loose_keywords_and_wrong_types():
    with pytest.raises(TypeError):
        fem_slip.solve(State(lam=0.1), "coarse", "picard")
    with pytest.raises(TypeError):
        fem_slip.solve(State(lam=0.1), 42)


def test_cache_keeps_at_most_its_limit_and_clears():
    cache = Cache(max_problems=2, max_maps=1)
    grids = [FilmGrid(3.0, n) for n in (4, 6, 8)]
    first = cache.problem(grids[0])
    assert cache.problem(grids[0]) is first, "a cached problem is reused"
    cache.problem(grids[1])
    cache.problem(grids[0])                       # most recently used again
    cache.problem(grids[2])                       # evicts grids[1], the least recently used
    assert cache.info()["problems"] == ["custom(L=3, n=4)", "custom(L=3, n=8)"], cache.info()
    assert cache.problem(grids[0]) is first, "the recently used problem must survive eviction"
    cache.clear()
    assert cache.info()["problems"] == [] and cache.problem(grids[0]) is not first
    with pytest.raises(ParameterError, match="max_problems"):
        Cache(max_problems=0)


def test_cache_takes_a_pluggable_disk_store(tmp_path):
    from fem_slip.storage import DiskStore
    store = DiskStore(tmp_path, prefix="dtn")
    g = FilmGrid(3.0, 4)
    spec = CapMeshSpec(radius=3.0, h_fine=0.8, r_fine=1.5, h_far=1.6, grading=1.5)
    m = Cache(store=store).pore_map(g, PoreFlowOptions(cap=spec))
    assert m.factorizations == 1 and len(store.entries()) == 1, store.entries()
    again = Cache(store=store).pore_map(g, PoreFlowOptions(cap=spec))
    assert again.factorizations == 0, "read back from the store"
    assert Cache(store=None).pore_map(g, PoreFlowOptions(cap=spec)).factorizations == 1, "no store: rebuilt"


def test_auto_grid_in_the_library_and_in_sweeps():
    from fem_slip.workflows.sweep import SweepSpec
    default = FilmGrid.preset("default")
    assert resolve_grid("auto", State(lam=0.1)) == default
    weak = resolve_grid("auto", State(lam=1e-3))
    assert weak.n > default.n and weak.L == default.L
    spec = SweepSpec(kappa=0.0, Cr=0.0, lam_max=0.1, lam_min=1e-3, n=3, preset="auto")
    assert spec.grid() == weak, "a sweep's auto grid resolves its weakest flow"
    levels = hierarchy(default)
    assert [L.grid.n for L in levels] == [16, 32]
    rows = [r.split() for r in repr(levels).splitlines()]       # level, nodes, unknowns, time, estimate, iterations
    assert rows[0][:3] == ["level", "nodes", "unknowns"] and rows[2] == ["1", str(default.size)] + ["–"] * 5


def test_grid_sequencing_levels_count_their_iterations():
    # every level of the Levels table reports its own Newton and GMRES iterations: the finest the
    # report's, the coarser ones its coarse_iterations
    from fem_slip.driver.sequence import _sequence
    levels = hierarchy(FilmGrid.preset("default"))
    level, z, report = _sequence(State(lam=0.1), levels, SolverOptions(), PoreFlowOptions(), False,
                                 Cache(store=None), False)
    assert report.converged and level is levels[-1]
    assert levels[-1].newton == report.iterations and levels[-1].gmres == report.linear_iterations
    assert sum(L.newton for L in levels[:-1]) == report.coarse_iterations > 0
    assert all(L.gmres > 0 for L in levels), [L.gmres for L in levels]
    rows = [r.split() for r in repr(levels).splitlines()[1:]]
    assert [r[5:] for r in rows] == [[str(L.newton), str(L.gmres)] for L in levels], repr(levels)


def test_grid_range_is_checked_before_any_work():
    with pytest.raises(ParameterError, match="lam=0.5 is out of range"):
        fem_slip.solve(State(lam=0.5), "weak")


def test_cli_version():
    p = subprocess.run([sys.executable, "-m", "fem_slip", "--version"], capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.strip() == f"fem-slip {fem_slip.__version__}"


@pytest.mark.parametrize("kw", [dict(picard_omega=0.3), dict(picard_rule="published"),
                                dict(picard_max_iterations=5)])
def test_fixed_point_options_under_newton_are_refused(kw):
    """They would not act: refused by name, not silently ignored."""
    name = next(iter(kw))
    with pytest.raises(ParameterError, match=f"^{name}=.*solver='picard'"):
        SolverOptions(**kw)
    assert getattr(SolverOptions(solver="picard", **kw), name) == kw[name]
