"""The finite sphere of the FEM pore flow: its radius follows the state's R/h0 (presets and
given cap specs), the half ball does not, and the film outside the sphere's footprint gets
no pore inflow."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import fem_slip
from fem_slip import FilmGrid, ParameterError, PoreFlowOptions, State
from fem_slip.driver import Cache, cap_spec
from fem_slip.model.porous.meshes import CapMeshSpec, cap_mesh_file, shipped_mesh

SPHERE = PoreFlowOptions(geometry="sphere")
STATE = State(lam=0.3, kappa=2.07e-4)


def test_preset_caps_follow_R_over_h0_only_for_the_sphere():
    g = FilmGrid.preset("coarse")
    for R in (10.0, 100.0, 1000.0):
        assert cap_spec(g, SPHERE, R).sphere_radius == pytest.approx(np.sqrt(R), rel=1e-15)
        assert cap_spec(g, PoreFlowOptions(), R) == CapMeshSpec.preset("coarse"), "the half ball ignores R/h0"
    # R/h0 = 10 is the presets' own sphere: its shipped mesh is read, not regenerated
    for name in ("coarse", "default", "fine"):
        spec = cap_spec(FilmGrid.preset(name), SPHERE, 10.0)
        assert spec == CapMeshSpec.preset(name, geometry="sphere") and shipped_mesh(spec) is not None
    assert shipped_mesh(cap_spec(g, SPHERE, 100.0)) is None
    with pytest.raises(ValueError, match="R_over_h0"):
        cap_spec(g, SPHERE)                     # a sphere preset without the state's R/h0


def test_a_given_sphere_that_disagrees_with_the_state_is_refused():
    spec = CapMeshSpec(geometry="sphere", sphere_radius=10.0**0.5, h_fine=1.0, r_fine=1.5, h_far=2.0,
                       grading=1.5)
    pore = PoreFlowOptions(cap=spec)
    assert cap_spec(FilmGrid(3.0, 4), pore, 10.0) is spec
    with pytest.raises(ParameterError, match=r"sphere_radius=3\.16228 .*R_over_h0=100") as e:
        fem_slip.solve(STATE.with_(R_over_h0=100.0), FilmGrid(3.0, 4), pore=pore)
    assert "10" in str(e.value).split("valid:")[1], "names the radius R/h0 asks for"


def test_sphere_radius_is_sqrt_R_over_h0_in_the_result_and_result_json(tmp_path, monkeypatch):
    """cap_radius = sqrt(R/h0) r0 at R/h0 = 10 (shipped mesh) and 100 (meshed into the on-disk
    cache), in the library's result and the CLI's result.json; each R/h0 has its own map."""
    monkeypatch.setenv("FEM_SLIP_CACHE", str(tmp_path / "cache"))
    cache = Cache()
    radii = {}
    for R in (10.0, 100.0):
        res = fem_slip.solve(STATE.with_(R_over_h0=R), "coarse", pore=SPHERE, cache=cache)
        assert res.converged and res.darcy.geometry == "sphere"
        radii[R] = res.darcy.cap_radius
    assert radii == {10.0: pytest.approx(10**0.5, rel=1e-12), 100.0: pytest.approx(10.0, rel=1e-12)}
    big = cap_spec(FilmGrid.preset("coarse"), SPHERE, 100.0)
    assert cap_mesh_file(big).parent == tmp_path / "cache"
    assert len(cache.info()["pore_maps"]) >= 2, cache.info()
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "fem_slip", "solve", "--lam", "0.3", "--kappa", "2.07e-4",
                        "--R-over-h0", "100", "--geometry", "sphere", "--far-bc", "dirichlet",
                        "--preset", "coarse", "--out", str(out)],
                       capture_output=True, text=True, env={**os.environ, "FEM_SLIP_CACHE": str(tmp_path / "cache")})
    assert p.returncode == 0, p.stderr
    darcy = json.loads((out / "result.json").read_text())["darcy"]
    assert darcy["geometry"] == "sphere" and darcy["cap_radius"] == pytest.approx(10.0, rel=1e-12), darcy


def test_no_pore_inflow_outside_the_spheres_footprint():
    """At R/h0 = 10 the sphere (R_s = 3.16 r0) covers only part of the film (corners at 4.24 r0):
    V = 0 exactly at film nodes whose Q1 support misses the footprint (ρ > R_s + √2 h), and
    V ≠ 0 at every node well inside it."""
    res = fem_slip.solve(STATE, "coarse", pore=SPHERE)
    assert res.converged
    h, Rs = res.grid.h, res.darcy.cap_radius
    X, Y = res.grid.XY
    rho = np.hypot(X, Y)
    outside, inside = rho > Rs + np.sqrt(2) * h, rho < Rs - np.sqrt(2) * h
    assert outside.sum() > 10 and inside.sum() > 100
    assert np.all(res.V[outside] == 0.0), np.abs(res.V[outside]).max()
    assert np.all(res.V[inside] != 0.0)
    assert np.abs(res.V[inside]).max() > 1e-3
