"""Coupled steady states: symmetry, limits and trends of docs/formulation.md."""
import json
import subprocess
import sys

import numpy as np
import pytest

import fem_slip
from fem_slip import FilmGrid, State
from fem_slip.analytic import SOFT_EHL_FILM_EXPONENT
from fem_slip.model.coupled import CoupledProblem


def _solve(lam, Cr=0.0, preset="coarse", **kw):
    res = fem_slip.solve(State(lam=lam, Cr=Cr), preset, **kw)
    assert res.converged and res.report.residual <= 1e-8, res.report
    return res


@pytest.mark.parametrize("Cr", [0.0, 2.0])
def test_coupled_jacobian_matches_finite_difference(Cr):
    pb = CoupledProblem(FilmGrid(3.0, 8))
    pb.set_state(State(lam=0.3, Cr=Cr))
    z = pb.initial_guess()
    J = pb.jacobian(z)
    matvec, n = pb.jacobian_operator(z)
    v = np.random.default_rng(3).standard_normal(n)
    eps = 1e-6 * np.abs(z).max()
    fd = (pb.residual(z + eps * v) - pb.residual(z - eps * v)) / (2 * eps)
    scale = np.abs(fd).max()
    assert np.abs(J @ v - fd).max() < 1e-6 * scale, "dense Jacobian vs finite difference"
    assert np.abs(matvec(v) - J @ v).max() < 1e-10 * scale, "matrix-free vs dense Jacobian"
    single, _ = pb.jacobian_operator(z, single=True)
    err = np.abs(single(v) - J @ v).max() / scale
    assert 1e-12 < err < 1e-5, f"single-precision product vs dense Jacobian: {err:.1e}"


def test_symmetry_full_grid():
    """Solved on the whole Ω₂, P(X, −Y) = P(X, Y); the half-grid solve agrees."""
    full = fem_slip.solve(State(lam=0.3, Cr=1.0), FilmGrid(3.0, 12, symmetric=False))
    half = fem_slip.solve(State(lam=0.3, Cr=1.0), FilmGrid(3.0, 12))
    assert full.converged and half.converged
    scale = np.abs(full.P).max()
    assert np.abs(full.P - full.P[:, ::-1]).max() < 1e-9 * scale
    assert np.abs(full.H - full.H[:, ::-1]).max() < 1e-9
    assert np.abs(full.P[:, 12:] - half.P).max() < 1e-8 * scale
    for k in ("H_min", "F_D", "F_L"):
        assert abs(getattr(full, k) - getattr(half, k)) < 1e-8 * abs(getattr(half, k)), k


def test_static_limit_is_lambda_independent():
    """λ → 0 with C_r > 0 is a static contact problem (P_r enters (E) without λ)."""
    a, b = _solve(1e-3, Cr=2.0), _solve(1e-4, Cr=2.0)
    assert abs(a.H_min - b.H_min) < 1e-3, (a.H_min, b.H_min)
    # the plateau is a repulsive balance, not a thin film: well above zero
    assert b.H_min > 0.15


def test_H_min_grows_with_repulsion():
    h = [_solve(1e-3, Cr=Cr).H_min for Cr in (0.5, 1.0, 2.0)]
    assert h[0] < h[1] < h[2], h


def test_strong_flow_exponent_neutral_wall():
    """C_r = 0: H_min ∝ λ^0.5 at strong flows (slope between λ = 0.5 and 2)."""
    a, b = _solve(0.5), _solve(2.0)
    slope = np.log(b.H_min / a.H_min) / np.log(4.0)
    assert abs(slope - 0.5) < 0.1, f"log-log slope {slope:.3f}"


def test_neutral_wall_converges_at_the_weakest_flow():
    """κ̄ = 0, C_r = 0, λ = 1e-4 — the hardest corner of the range — converges on
    a grid that resolves the outlet constriction (h = 0.031), with the
    minimum of the gap behind the contact (outlet side X < 0)."""
    res = fem_slip.solve(State(lam=1e-4), "weak")
    assert res.converged and res.report.residual <= 1e-8, res.report
    assert res.report.status == "converged" and res.H.min() > 0.0
    assert res.observables.X_min < 0.0, f"H_min at X = {res.observables.X_min}: not on the outlet side"


def test_auto_grid_resolves_the_neutral_wall():
    """--preset auto: `default` unless a neutral-wall weak flow needs a finer
    spacing, then the same domain with λ_res(h) ≤ λ/1.25 (n a multiple of 8)."""
    from fem_slip.model.grid import AUTO_SAFETY, LAM_RES_COEF, LAM_RES_EXP
    base = FilmGrid.preset("default")
    for s in (State(lam=0.1), State(lam=1e-4, Cr=1.0), State(lam=1e-4, kappa=1e-3)):
        assert FilmGrid.auto(s) == base
    for lam in (1e-3, 1e-4):
        g = FilmGrid.auto(State(lam=lam))
        assert g.L == base.L and g.n % 8 == 0 and g.n > base.n
        assert LAM_RES_COEF * g.h**LAM_RES_EXP <= lam / AUTO_SAFETY
    p = _cli("solve", "--lam", "1e-3", "--preset", "auto")
    assert p.returncode == 0 and "converged" in p.stdout and "auto(n=40)" in p.stdout, p.stdout + p.stderr


def test_strong_flow_truncated_by_the_domain_is_flagged():
    """λ = 10 on L = 3: the gap minimum moves out to X ≈ −2.4 — flagged; λ = 2 is not."""
    assert any("edge of the film domain" in w for w in _solve(10.0).warnings)
    assert _solve(2.0).warnings == []


def test_under_resolved_h_min_is_flagged():
    """A neutral-wall state too weak for its grid's H_min carries a warning (in
    result.json too); a well-resolved or repulsive one does not."""
    weak = _solve(0.03)                         # coarse: needs λ ≥ 10 λ_res(0.15) ≈ 0.046
    assert len(weak.warnings) == 1 and "under-resolved" in weak.warnings[0]
    assert json.loads(weak.to_json())["warnings"] == weak.warnings
    assert _solve(0.1).warnings == [] and _solve(0.03, Cr=1.0).warnings == []


def test_central_film_follows_the_soft_ehl_law():
    """Weak flow, neutral wall: the film under the contact thins like λ^{3/5}
    (Snoeijer, Eggers & Venner 2013); log-log slope of H(0, 0) between
    λ = 1e-3 and 3e-4 on a grid of h = 0.042 (the central film is resolved
    there, unlike the outlet minimum)."""
    grid = FilmGrid(2.0, 48)
    H0 = []
    for lam in (1e-3, 3e-4):
        res = fem_slip.solve(State(lam=lam), grid)
        assert res.converged, res.report
        H0.append(res.H[grid.n, 0])                      # node X = 0, Y = 0
    slope = np.log(H0[0] / H0[1]) / np.log(1e-3 / 3e-4)
    assert abs(slope - SOFT_EHL_FILM_EXPONENT) < 0.03, f"slope {slope:.3f}, theory {SOFT_EHL_FILM_EXPONENT}"


def test_repulsion_lowers_drag():
    assert _solve(1e-2, Cr=2.0).F_D < _solve(1e-2, Cr=0.5).F_D


def test_pressure_sign_convention():
    """Sliding along +X: positive pressure on the leading side, negative lagging."""
    r = _solve(0.5)
    X = r.grid.XY[0]
    assert r.P[X > 0.3].max() > 0 and r.P[X < -0.3].min() < 0


def test_result_json_and_fields(tmp_path):
    r = _solve(0.5, Cr=1.0)
    r.save(tmp_path)
    d = json.loads((tmp_path / "result.json").read_text())
    for key in ("params", "converged", "residual", "iterations", "wall_time_s", "H_min",
                "F_D", "F_L", "Q", "preset", "n_unknowns"):
        assert key in d, key
    assert d["params"] == {"lam": 0.5, "kappa": 0.0, "Cr": 1.0, "Lr": 0.1, "R_over_h0": 10.0}
    f = np.load(tmp_path / "fields.npz")
    assert f["P"].shape == (f["X"].size, f["Y"].size) == (41, 41)
    assert np.isclose(f["H"].min(), d["H_min"])
    assert r.write_vtk(tmp_path).exists()


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "fem_slip", *args], capture_output=True, text=True)


@pytest.mark.parametrize("args, name", [
    (["--lam", "0"], "lam"), (["--lam", "1", "--Cr", "-1"], "Cr"),
    (["--lam", "1", "--Lr", "0"], "Lr"), (["--lam", "1", "--R-over-h0", "0.5"], "--R-over-h0"),
    (["--lam", "1", "--kappa", "-1"], "kappa"),
    (["--lam", "1", "--preset", "nope"], "preset"), (["--lam", "inf"], "lam"),
    (["--lam", "0.1", "--preset", "weak"], "lam"),          # above the preset's lam_max
])
def test_cli_bad_input_exits_2(args, name):
    p = _cli("solve", *args)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and name in lines[0], p.stderr


def test_cli_not_converged_exits_3_and_writes_nothing(tmp_path):
    p = _cli("solve", "--lam", "0.1", "--preset", "coarse", "--max-iterations", "1", "--out", str(tmp_path / "o"))
    assert p.returncode == 3, p.stdout + p.stderr
    assert not (tmp_path / "o" / "result.json").exists()


def test_cli_solve_writes_results(tmp_path):
    p = _cli("solve", "--lam", "1", "--Cr", "0.5", "--preset", "coarse", "--out", str(tmp_path), "--vtk", "--xdmf")
    assert p.returncode == 0, p.stderr
    d = json.loads((tmp_path / "result.json").read_text())
    assert d["converged"] and d["residual"] <= 1e-8
    for f in ("film.vtu", "film.xdmf", "film.h5", "fields.npz"):
        assert (tmp_path / f).exists(), f
