"""Ecosystem and reliability: a real (non-editable) install used from another
folder, VTU output read back with meshio and pyvista, off-screen pictures,
external references (VTU, CSV) for compare-bem, the on-disk cache, and
refusals up front."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import fem_slip
from fem_slip import State

ROOT = Path(__file__).resolve().parent.parent


def _cli(*args, cwd=None, env=None):
    return subprocess.run([sys.executable, "-m", "fem_slip", *args], capture_output=True, text=True,
                          cwd=cwd, env=env)


@pytest.fixture(scope="module")
def state_dir(tmp_path_factory):
    """One permeable repulsive state on `coarse`, written with every output option."""
    out = tmp_path_factory.mktemp("state")
    p = _cli("solve", "--lam", "0.1", "--kappa", "2.07e-4", "--Cr", "1", "--preset", "coarse",
             "--out", str(out), "--vtk", "--png")
    assert p.returncode == 0, p.stderr
    return out


def test_every_package_of_the_source_tree_is_installed():
    """pyproject.toml lists the packages explicitly (the presets ship as fem_slip._meshes from
    meshes/): a package folder missing there is missing from the wheel (a stale build/ folder can
    hide that from the install test below)."""
    import tomllib
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "fem_slip").rglob("__init__.py")}
    assert found <= listed, f"packages missing from pyproject.toml: {sorted(found - listed)}"


def test_install_from_a_wheel_works_from_another_folder(tmp_path):
    """pip install . (not editable) into a fresh venv as the README builds it,
    then fem-slip from a folder outside the checkout: presets ship as package data."""
    venv = tmp_path / "venv"
    subprocess.run(["/usr/bin/python3", "-m", "venv", "--system-site-packages", str(venv)], check=True)
    py = venv / "bin" / "python"
    cons = tmp_path / "constraints.txt"
    import numpy
    cons.write_text(f"numpy=={numpy.__version__}\n")
    p = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-build-isolation", "--no-deps", str(ROOT),
                        "-c", str(cons)], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    run = tmp_path / "elsewhere"
    run.mkdir()
    env = {**os.environ, "FEM_SLIP_CACHE": str(tmp_path / "cache")}
    p = subprocess.run([str(venv / "bin" / "fem-slip"), "solve", "--lam", "0.1", "--Cr", "2", "--preset", "coarse",
                        "--out", "res"], capture_output=True, text=True, cwd=run, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    d = json.loads((run / "res" / "result.json").read_text())
    assert d["converged"] and d["H_min"] == pytest.approx(0.24133169074400956, rel=1e-7)
    where = subprocess.run([str(py), "-c", "import fem_slip; print(fem_slip.__file__)"], capture_output=True,
                           text=True, cwd=run).stdout
    assert str(venv) in where, f"the installed package must be used, not the checkout: {where}"


def test_vtu_carries_every_field_of_fields_npz(state_dir):
    import meshio
    import pyvista as pv
    npz = np.load(state_dir / "fields.npz")
    XX, YY = np.meshgrid(npz["X"], npz["Y"], indexing="ij")
    for reader in ("meshio", "pyvista"):
        if reader == "meshio":
            m = meshio.read(state_dir / "film.vtu")
            pts, data = m.points, m.point_data
            assert [c.type for c in m.cells] == ["quad"], "one mesh of quadrilaterals"
        else:
            m = pv.read(state_dir / "film.vtu")
            pts, data = np.asarray(m.points), {k: m.point_data[k] for k in m.point_data.keys()}
            assert isinstance(m, pv.UnstructuredGrid) and m.n_cells == (XX.shape[0] - 1) * (XX.shape[1] - 1)
        assert np.array_equal(pts[:, 0], XX.ravel()) and np.array_equal(pts[:, 1], YY.ravel())
        for k in ("P", "H", "U_Z", "P_r", "V"):
            assert np.array_equal(np.asarray(data[k]), npz[k].ravel()), f"{reader}: field {k}"
    units = json.loads((state_dir / "film.units.json").read_text())
    assert units["P"] == "P_c" and units["H"] == "h0"
    pore = meshio.read(state_dir / "pore.vtu")
    assert pore.cells[0].type == "tetra" and np.isfinite(pore.point_data["p"]).all()
    assert pore.point_data["p"].max() > 0 > pore.point_data["p"].min(), "film pressure of both signs enters"


@pytest.mark.parametrize("name", ["film_fields.png", "surface.png", "pore.png"])
def test_pictures_are_not_blank(state_dir, name):
    from PIL import Image
    a = np.asarray(Image.open(state_dir / name).convert("RGB")).reshape(-1, 3)
    background = np.median(a[:50], axis=0)
    drawn = np.any(np.abs(a.astype(int) - background) > 30, axis=1).mean()
    colours = np.unique(a // 16, axis=0).shape[0]
    assert drawn > 0.1 and colours > 30, f"{name}: {drawn:.1%} drawn pixels, {colours} colours"


def _reference_files(state_dir, tmp_path):
    import meshio
    npz = np.load(state_dir / "fields.npz")
    XX, YY = np.meshgrid(npz["X"], npz["Y"], indexing="ij")
    pts = np.column_stack([XX.ravel(), YY.ravel(), 0 * XX.ravel()])
    files = {}
    files["vtu"] = tmp_path / "ref.vtu"
    meshio.write(files["vtu"], meshio.Mesh(pts, [("vertex", np.arange(len(pts))[:, None])],
                                           point_data={"P": npz["P"].ravel(), "V": npz["V"].ravel()}))
    files["csv"] = tmp_path / "ref.csv"
    half = YY.ravel() >= 0                      # the half domain is enough: it is mirrored
    np.savetxt(files["csv"], np.column_stack([npz["P"].ravel()[half], XX.ravel()[half], YY.ravel()[half]]),
               delimiter=",", header="P,X,Y", comments="")
    return files, pts, npz


@pytest.mark.parametrize("kind", ["vtu", "csv"])
def test_compare_bem_with_external_references(state_dir, tmp_path, kind):
    files, _, _ = _reference_files(state_dir, tmp_path)
    p = _cli("compare-bem", "--lam", "0.1", "--kappa", "2.07e-4", "--Cr", "1", "--preset", "coarse",
             "--bem-file", str(files[kind]))
    assert p.returncode == 0, p.stderr
    rows = [ln for ln in p.stdout.splitlines() if ln.startswith("| P ") or ln.startswith("| V ")]
    assert len(rows) == (4 if kind == "vtu" else 2), p.stdout
    for ln in rows:
        assert float(ln.split("|")[-2]) < 1e-12, f"its own fields must give zero difference: {ln}"


def test_compare_bem_refuses_shifted_or_partial_references(state_dir, tmp_path):
    import meshio
    _, pts, npz = _reference_files(state_dir, tmp_path)
    shifted = tmp_path / "shifted.vtu"
    meshio.write(shifted, meshio.Mesh(pts + [0.5, 0, 0], [("vertex", np.arange(len(pts))[:, None])],
                                      point_data={"P": npz["P"].ravel()}))
    nofield = tmp_path / "nofield.vtu"
    meshio.write(nofield, meshio.Mesh(pts, [("vertex", np.arange(len(pts))[:, None])],
                                      point_data={"pressure": npz["P"].ravel()}))
    part = tmp_path / "part.csv"
    inner = (np.abs(pts[:, 0]) < 1) & (np.abs(pts[:, 1]) < 1)
    np.savetxt(part, np.column_stack([pts[inner, 0], pts[inner, 1], npz["P"].ravel()[inner]]),
               delimiter=",", header="X,Y,P", comments="")
    base = ["compare-bem", "--lam", "0.1", "--kappa", "2.07e-4", "--Cr", "1", "--preset", "coarse", "--bem-file"]
    for f, words in ((shifted, "outside the film domain"), (nofield, "none of the point data P, V"),
                     (part, "film nodes lie outside the reference")):
        p = _cli(*base, str(f))
        assert p.returncode == 2 and words in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_cache_info_and_clear(tmp_path):
    env = {**os.environ, "FEM_SLIP_CACHE": str(tmp_path / "c")}
    p = _cli("solve", "--lam", "0.3", "--kappa", "2.07e-4", "--preset", "coarse", env=env)
    assert p.returncode == 0, p.stderr
    info = _cli("cache", "info", env=env).stdout
    # the coarse cap mesh ships with the package; the cache holds the map of the
    # coarse grid and of its grid-sequencing level (n = 10)
    assert str(tmp_path / "c") in info and "gmsh cap meshes (*.msh): 0 files" in info
    assert "pore-flow maps (dtn-*.npz): 2 files" in info, info
    assert "removed 2 files" in _cli("cache", "clear", env=env).stdout
    assert not any((tmp_path / "c").iterdir())


def test_truncated_cached_mesh_is_regenerated(tmp_path, monkeypatch):
    from fem_slip.model.porous.meshes import CapMeshSpec, cap_mesh_file, read_cap_mesh
    monkeypatch.setenv("FEM_SLIP_CACHE", str(tmp_path))
    spec = CapMeshSpec(radius=3.0, h_fine=0.8, r_fine=1.5, h_far=1.6, grading=1.5)
    path = cap_mesh_file(spec)
    path.write_bytes(path.read_bytes()[:200])
    mesh, _, facets = read_cap_mesh(spec)
    assert mesh.topology.index_map(3).size_local > 0


def test_concurrent_builds_of_the_same_cache_entry_both_succeed(tmp_path):
    env = {**os.environ, "FEM_SLIP_CACHE": str(tmp_path)}
    code = ("from fem_slip.model.porous.meshes import CapMeshSpec; from fem_slip.model.grid import FilmGrid; "
            "from fem_slip.model.porous.fem_map import DarcyFEM; "
            "d = DarcyFEM(FilmGrid(3.0, 6), CapMeshSpec(radius=3.0, h_fine=0.5, r_fine=1.5, h_far=1.0, grading=1.5)); "
            "print(repr(float(d.D.sum())))")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    assert outs[0][0] == outs[1][0], "both processes must see the same map"
    assert len(list(tmp_path.glob("*.tmp*"))) == 0, "no temporary files left behind"


@pytest.mark.parametrize("args,name", [
    (["--lam", "1e300"], "lam"), (["--lam", "0.1", "--kappa", "10"], "kappa"),
    (["--lam", "0.1", "--Cr", "1e10"], "Cr"), (["--lam", "0.1", "--Lr", "1e-6"], "Lr"),
    (["--lam", "0.1", "--max-time", "0"], "--max-time"), (["--lam", "0.1", "--tol", "2"], "tol")])
def test_refusals_are_immediate(args, name):
    t0 = time.perf_counter()
    p = _cli("solve", *args)
    assert p.returncode == 2 and name in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert time.perf_counter() - t0 < 20, "refused before any work"


def test_unwritable_out_is_refused_before_solving(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    p = _cli("solve", "--lam", "0.1", "--out", str(blocker / "sub"))
    assert p.returncode == 2 and "--out" in p.stderr and "cannot be written" in p.stderr, p.stderr
    assert "state" not in p.stdout, "nothing solved"


def test_time_budget_stops_a_long_path_with_its_status():
    """A sticking state walked by continuation: with a tiny budget it stops
    with time_limit (never a false convergence), quickly."""
    from fem_slip import SolverOptions
    t0 = time.perf_counter()
    r = fem_slip.solve(State(lam=0.05, kappa=2.07e-3), "coarse", SolverOptions(max_time=0.3))
    assert not r.converged and r.report.status == "time_limit", r.report.status
    assert time.perf_counter() - t0 < 10


def test_linear_algebra_failure_is_a_status(monkeypatch):
    from fem_slip.solvers.precond import dense

    def singular(*a, **k):
        raise RuntimeError("Factor is exactly singular")
    monkeypatch.setattr(dense.sla, "lu_factor", singular)
    r = fem_slip.solve(State(lam=0.1), "coarse")
    assert not r.converged and r.report.status == "linear_solver_failed"
    assert "exactly singular" in r.report.message


def test_every_cli_option_explains_itself():
    from fem_slip.cli import _parser
    p = _parser()
    subs = p._subparsers._group_actions[0].choices
    assert set(subs) == {"solve", "compare-bem", "sweep", "critical", "cache", "stick-point", "scales",
                         "phase-diagram"}
    for name, sp in subs.items():
        for a in sp._actions:
            if a.dest != "help":
                assert a.help and len(a.help) > 15, f"{name} {a.option_strings}: no help"
        assert sp.epilog.startswith("example:\n  fem-slip " + name), name
        if name not in ("cache", "scales"):  # their one positional has no default
            assert "(default:" in sp.format_help(), name


def test_sweep_vtk_writes_a_pvd_time_series(tmp_path):
    import meshio
    import pyvista as pv
    out = tmp_path / "sw"
    p = _cli("sweep", "--kappa", "0", "--Cr", "1", "--lam-max", "1", "--lam-min", "0.1", "--n", "3",
             "--preset", "coarse", "--out", str(out), "--vtk", "--no-progress")
    assert p.returncode == 0, p.stderr
    reader = pv.get_reader(str(out / "sweep.pvd"))
    assert list(reader.time_values) == [0.0, 1.0, 2.0]
    doc = json.loads((out / "sweep.json").read_text())
    lams = [r["lam"] for r in doc["rows"] if r["status"] == "converged"]
    for (k, lam, name), lam_row in zip(doc["vtk"], lams):
        m = meshio.read(out / name)
        assert lam == lam_row and set(m.point_data) == {"P", "H", "U_Z", "P_r", "V"}, name
        assert np.isclose(m.point_data["H"].min(), [r["H_min"] for r in doc["rows"]][k], rtol=1e-12)
