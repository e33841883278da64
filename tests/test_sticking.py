"""The sticking transition from the solution branch: classification of how a
branch ends, the approach exponent, a coupled state that reaches contact,
and the stick-point command."""
import json
import re
import subprocess
import sys
import time

import numpy as np
import pytest

import fem_slip
from fem_slip import PoreFlowOptions, State
from fem_slip.solvers.arclength import Branch, BranchPoint, Fold, classify
from fem_slip.workflows.sticking import StickSpec, approach_exponent, stick_point


def _branch(lams, status, folds=(), dps=None):
    dps = dps if dps is not None else [-1.0] * len(lams)
    pts = [BranchPoint(np.zeros(1), float(np.log(l)), np.array([0.0, d])) for l, d in zip(lams, dps)]
    return Branch(pts, list(folds), status)


def test_classify_contact_extrapolates_the_gap_linearly_to_zero():
    lam = np.array([0.3, 0.25, 0.2, 0.18])
    gap = 2.0 * (lam - 0.17)                   # closes linearly at λ = 0.17; the last point below h_contact
    gap[-1] = 5e-5
    lam[-1] = 0.17 + 5e-5 / 2.0
    status, lam_s, h_s, _ = classify(_branch(lam, "stopped"), gap, 1e-4)
    assert status == "contact" and lam_s == pytest.approx(0.17, rel=1e-12) and h_s == 0.0


def test_classify_fold_slips_and_failure():
    fold = Fold(p=float(np.log(0.2)), z=np.zeros(1), phi=np.ones(1), residual=1e-12, converged=True, iterations=3)
    b = _branch([0.3, 0.21, 0.205], "past-fold", [fold], dps=[-1.0, -0.5, 0.4])
    status, lam_s, _, beyond = classify(b, np.array([0.1, 0.03, 0.02]), 1e-4)
    assert status == "fold" and lam_s == pytest.approx(0.2) and beyond["contact_beyond"] is None
    assert classify(_branch([0.3, 1e-3], "reached"), np.array([0.1, 0.05]), 1e-4)[0] == "slips"
    assert classify(_branch([0.3, 0.2], "corrector_failed"), np.array([0.1, 0.05]), 1e-4)[0] == "solver_failed"
    bad = Fold(p=float(np.log(0.2)), z=np.zeros(1), phi=np.ones(1), residual=1e-2, converged=False, iterations=9)
    assert classify(_branch([0.3, 0.2], "past-fold", [bad]), np.array([0.1, 0.05]), 1e-4)[0] == "solver_failed"


@pytest.mark.parametrize("beta", [0.5, 1.0])
def test_approach_exponent_recovers_known_laws(beta):
    lam_s, lam = 0.16, 0.16 * (1 + np.geomspace(1e-3, 0.09, 8))
    b, err, n = approach_exponent(lam, 0.02 + 3.0 * (lam - lam_s) ** beta, lam_s, 0.02)
    assert n == 8 and b == pytest.approx(beta, abs=1e-10) and err < 1e-8


def test_coupled_branch_reaches_contact_where_natural_continuation_stops():
    """κ̄ = 2.07e-3, C_r = 0 on `coarse` with the BEM map: the arclength branch
    runs into contact (no turning point on this grid) at λ_c; natural
    continuation's last converged λ lies above it within its stopping step."""
    d = stick_point(StickSpec(kappa=2.07e-3, darcy="bem", levels=("coarse",)), None, log=lambda *a: None)
    lev = d["levels"][0]
    assert d["status"] == "contact" and lev["folds"] == [], lev
    nat = fem_slip.solve(State(lam=0.05, kappa=2.07e-3), "coarse", pore=PoreFlowOptions(engine="bem"))
    lam_nat = nat.report.lam_reached
    assert d["lambda_s"] < lam_nat < 1.01 * d["lambda_s"], (d["lambda_s"], lam_nat)
    # the gap closes linearly there (β ≈ 1), not as a square root
    assert lev["beta"] == pytest.approx(1.0, abs=0.05) and lev["beta_points"] >= 3


def test_stick_point_command(tmp_path):
    def cli(*a):
        return subprocess.run([sys.executable, "-m", "fem_slip", "stick-point", *a], capture_output=True, text=True)
    p = cli("--kappa", "0", "--out", str(tmp_path / "a"))
    assert p.returncode == 0 and "slips" in p.stdout, p.stderr
    assert "None" not in p.stdout and "no sticking point (impermeable" in p.stdout, p.stdout   # was "= None"
    doc = json.loads((tmp_path / "a" / "stick.json").read_text())
    assert doc["status"] == "slips" and doc["lambda_s"] is None
    # a slipping run draws no figure: an earlier run's stick.png moves aside, said so
    (tmp_path / "a" / "stick.png").write_bytes(b"an earlier run's figure")
    p = cli("--kappa", "0", "--out", str(tmp_path / "a"))
    assert p.returncode == 0 and not (tmp_path / "a" / "stick.png").exists(), p.stdout
    assert (tmp_path / "a" / "previous" / "stick.png").exists() and "moved    stick.png" in p.stdout, p.stdout
    p = cli("--kappa", "2.07e-3", "--darcy", "bem", "--levels", "coarse", "--out", str(tmp_path / "b"))
    assert p.returncode == 0, p.stderr
    doc = json.loads((tmp_path / "b" / "stick.json").read_text())
    for k in ("lambda_s", "lambda_s_error", "beta", "beta_error", "H_at_lambda_s", "status", "levels"):
        assert k in doc, k
    assert doc["status"] == "contact" and (tmp_path / "b" / "stick.png").stat().st_size > 0
    stick = next(line for line in p.stdout.splitlines() if line.startswith("stick"))
    assert not re.search(r"\d\.\d{8,}", stick) and "None" not in stick, stick     # was "beta = 0.9931876669077394"
    assert f"beta = {doc['beta']:.4f} ± {doc['beta_error']:.4f}" in stick, (stick, doc["beta_error"])
    assert (tmp_path / "b" / "branch.csv").read_text().startswith("level,lam,H_min,dp_ds")
    for bad in (["--kappa", "-1"], ["--kappa", "nan"], ["--kappa", "1e-3", "--levels", "nope"],
                ["--kappa", "1e-3", "--lam-min", "2"], ["--kappa", "1e-3", "--accuracy", "0"],
                ["--kappa", "1e-3", "--accuracy", "1"], ["--kappa", "1e-3", "--accuracy", "nan"]):
        p = cli(*bad, "--out", str(tmp_path / "c"))
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, (bad, p.stderr)


@pytest.mark.parametrize("args, names", [
    (["--levels", "coarse", "--accuracy", "0.05"], ("--accuracy", "--levels")),   # ran, then "NOT reached"
    (["--accuracy", "0.05", "--darcy", "bem"], ("--darcy", "--accuracy")),        # refined films: fem or halfspace
    (["--accuracy", "0.05", "--degree", "2"], ("--degree", "--accuracy")),
    (["--accuracy", "0.05", "--darcy", "halfspace", "--geometry", "sphere"], ("--geometry", "--darcy fem")),
    (["--darcy", "bem", "--degree", "2"], ("--degree", "--darcy bem")),
    (["--kappa", "0", "--levels", "coarse", "--darcy", "bem"], ("--levels", "--darcy", "--kappa 0")),
])
def test_stick_point_refuses_options_it_would_not_use(args, names, tmp_path):
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "fem_slip", "stick-point", "--kappa", "2.07e-3", *args,
                        "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert all(n in p.stderr for n in names), p.stderr
    assert time.perf_counter() - t0 < 20 and not (tmp_path / "x").exists(), "refused before any work"


def test_stick_point_not_reached_exits_3(tmp_path, monkeypatch, capsys):
    """A run whose accuracy is not reached answers with exit 3 (it exited 0
    after printing "NOT reached")."""
    from fem_slip import cli
    from fem_slip.workflows import sticking

    def fake(spec, out_dir, **kw):
        doc = {"status": "contact", "lambda_s": 0.16, "lambda_s_error": 0.004, "beta": 1.0, "beta_error": 0.01,
               "H_at_lambda_s": 0.0, "levels": [{}, {}], "accuracy_requested": spec.accuracy,
               "accuracy_reached": spec.accuracy > 0.1, "message": ""}
        sticking._write(out_dir, doc, [])
        return doc

    monkeypatch.setattr(sticking, "stick_point", fake)
    base = ["stick-point", "--kappa", "2.07e-3", "--levels", "coarse,default", "--out", str(tmp_path)]
    assert cli.main(base + ["--accuracy", "0.01"]) == 3
    err = capsys.readouterr().err
    assert "--accuracy 0.01 not reached after 2 levels (estimated error 0.025)" in err, err
    assert cli.main(base + ["--accuracy", "0.2"]) == 0


def test_critical_prints_the_cost_of_an_accuracy_before_the_run(tmp_path, monkeypatch, capsys):
    """critical --accuracy 0.001 ran long without a word: the estimate comes first."""
    from fem_slip import cli
    from fem_slip.workflows import critical

    def fake(spec, out_dir, **kw):
        note = capsys.readouterr().err
        assert "estimated 23 min" in note and "about 7 refined branch ends" in note, note
        raise RuntimeError("stopped by the test")

    monkeypatch.setattr(critical, "critical_repulsion", fake)
    assert cli.main(["critical", "--kappa", "1e-3", "--accuracy", "0.001", "--jobs", "1",
                     "--out", str(tmp_path)]) == 3
    assert "stopped by the test" in capsys.readouterr().err


def test_coupled_branch_rounds_a_fold_at_a_finite_gap():
    """κ̄ = 1.03e-3, C_r = 0 on `default` (FEM P1): the branch turns at a fold
    at a finite gap — located to |dλ/ds| ≤ 1e-6 — approaching it like a
    saddle-node, H − H_f ∝ (λ − λ_f)^{1/2}; beyond it the unstable branch
    goes back up in λ and reaches contact. Natural continuation stops within
    its last step above λ_f, and `solve` reports that fold."""
    d = stick_point(StickSpec(kappa=1.03e-3, levels=("default",)), None, log=lambda *a: None)
    lev = d["levels"][0]
    assert d["status"] == "fold" and lev["folds"][0]["converged"], lev
    lam_f = d["lambda_s"]
    assert 0.01 < d["H_at_lambda_s"] < 0.03, d["H_at_lambda_s"]          # measured 0.0230
    assert lev["contact_beyond"] is not None and lev["contact_beyond"] > lam_f
    assert lev["beta"] == pytest.approx(0.5, abs=0.05) and lev["beta_points"] >= 6, (lev["beta"], lev["beta_points"])
    nat = fem_slip.solve(State(lam=0.05, kappa=1.03e-3), "default")
    assert nat.report.status == "fold" and nat.report.lam_critical == pytest.approx(lam_f, rel=1e-6)
    assert lam_f < nat.report.lam_reached < 1.02 * lam_f, (lam_f, nat.report.lam_reached)


def test_accuracy_stops_refining_once_two_levels_agree():
    """λ_s on coarse and default (BEM map) differ by a few per cent: a loose
    request is met after these two levels, a tight one is not met on the
    levels given — and says so; a single level cannot be checked, so it is refused."""
    kw = dict(kappa=2.07e-3, darcy="bem", levels=("coarse", "default"))
    loose = stick_point(StickSpec(**kw, accuracy=0.5), None, log=lambda *a: None)
    err = loose["lambda_s_error"] / loose["lambda_s"]
    assert loose["accuracy_reached"] is True and len(loose["levels"]) == 2 and 1e-4 < err < 0.5, err
    tight = stick_point(StickSpec(**kw, accuracy=err / 2), None, log=lambda *a: None)
    assert tight["accuracy_reached"] is False and tight["lambda_s"] == pytest.approx(loose["lambda_s"], rel=1e-9)
    with pytest.raises(fem_slip.ParameterError, match="levels"):     # one level cannot meet an accuracy
        StickSpec(kappa=2.07e-3, darcy="bem", levels=("coarse",), accuracy=1e-3)


def test_adaptive_stick_point_refines_until_lambda_s_is_estimated():
    """stick-point on refined quadtrees (half-space map): κ̄ = 2.07e-3 reaches
    contact on every level, linearly (β ≈ 1, ≥ 6 states within 10 % of λ_s
    on the finest level), with λ_s settling to within the request —
    measured at accuracy 0.005: 0.153722 ± 6.0e-4 (levels 0.15498, 0.15379,
    0.15372); a request of 1 % must land within 1 % of that."""
    d = stick_point(StickSpec(kappa=2.07e-3, lam_start=0.4, mesh="adaptive", accuracy=0.01), None,
                    log=lambda *a: None)
    levels = d["levels"]
    assert d["status"] == "contact" and d["accuracy_reached"] is True and len(levels) >= 3, d
    assert all(L["status"] == "contact" for L in levels)
    assert all(b["nodes"] > a["nodes"] and b["h"] <= a["h"] for a, b in zip(levels, levels[1:]))
    assert d["lambda_s_error"] <= 0.01 * d["lambda_s"]
    assert d["lambda_s"] == pytest.approx(0.153722, rel=0.01), d["lambda_s"]
    assert d["beta"] == pytest.approx(1.0, abs=0.05) and levels[-1]["beta_points"] >= 6, (d["beta"], levels[-1])
    with pytest.raises(fem_slip.ParameterError, match="accuracy"):
        StickSpec(kappa=2.07e-3, mesh="adaptive")
    with pytest.raises(fem_slip.ParameterError, match="mesh"):
        StickSpec(kappa=2.07e-3, mesh="uniform", accuracy=0.01)


def test_adaptive_stick_point_confirms_slipping_on_a_refined_level(tmp_path):
    """A strongly repulsive wall holds the gap open (C_r = 10): the root level
    reaches lam_min and a level refined just above lam_min slips too — status
    `slips`, no λ_s, accuracy reached (nothing to estimate)."""
    spec = StickSpec(kappa=2.07e-3, Cr=10.0, lam_start=0.3, lam_min=0.1, mesh="adaptive", accuracy=0.02)
    d = stick_point(spec, tmp_path, log=lambda *a: None)
    levels = d["levels"]
    assert d["status"] == "slips" and d["lambda_s"] is None and d["accuracy_reached"] is True, d
    assert len(levels) == 2 and all(L["status"] == "slips" for L in levels)
    assert levels[1]["nodes"] > levels[0]["nodes"]
    rows = [r.split(",") for r in (tmp_path / "branch.csv").read_text().splitlines()[1:]]
    last = [float(r[1]) for r in rows if r[0] == "adaptive 1"]
    assert min(last) <= 0.1 + 1e-12 and max(last) <= 0.11 * (1 + 1e-9), last     # anchored at 1.1 lam_min
    assert min(float(r[2]) for r in rows) > 0.1        # the plateau gap, H_r(10) ≈ 0.33
    again = stick_point(spec, tmp_path, log=lambda *a: None, resume=True)   # resumed: nothing recomputed
    assert again == json.loads((tmp_path / "stick.json").read_text())


def test_critical_refuses_a_bad_accuracy(tmp_path):
    for bad in ("0", "1", "nan", "-0.1"):
        p = subprocess.run([sys.executable, "-m", "fem_slip", "critical", "--kappa", "1e-3", "--accuracy", bad,
                            "--out", str(tmp_path / "c")], capture_output=True, text=True)
        assert p.returncode == 2 and "accuracy" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_resume_over_an_unreadable_stick_json_computes_anew(tmp_path):
    """A truncated stick.json in the directory of a resumed stick-point (critical resumes its
    branch ends) is no answer and no traceback: the point is computed again and rewritten."""
    from fem_slip.workflows.sticking import StickSpec, stick_point
    (tmp_path / "stick.json").write_text('{"status": "contact", "lambda_s": 0.1')
    doc = stick_point(StickSpec(kappa=0.0), tmp_path, log=lambda *a: None, resume=True)
    assert doc["status"] == "slips" and json.loads((tmp_path / "stick.json").read_text())["status"] == "slips"


def test_a_branch_that_cannot_start_exits_3_without_a_figure(tmp_path):
    """At R/h0 = 1e4 (κ̄ = 2.07e-3) the particle sticks above λ = 1 (λ_s ≈ 1.21): the start state
    does not converge. stick-point says so and how to start higher, exits 3, writes stick.json and
    branch.csv but no figure (it crashed drawing an empty branch on log axes)."""
    p = subprocess.run([sys.executable, "-m", "fem_slip", "stick-point", "--kappa", "2.07e-3", "--R-over-h0", "1e4",
                        "--accuracy", "0.02", "--out", str(tmp_path)], capture_output=True, text=True)
    assert p.returncode == 3 and "Traceback" not in p.stderr, p.stderr
    assert "start the branch higher" in p.stderr and "--lam-start" in p.stderr, p.stderr
    assert sorted(f.name for f in tmp_path.iterdir()) == ["branch.csv", "stick.json"]
    assert json.loads((tmp_path / "stick.json").read_text())["status"] == "solver_failed"


def test_a_refined_level_over_the_memory_limit_leaves_the_last_level_as_the_answer(tmp_path, monkeypatch):
    """The first refined grid (or its 3D cap) projected over the memory limit: stick-point keeps
    the root level's λ_s as the answer (accuracy not reached), records the refused level with
    the limit's message, and writes stick.json and branch.csv, instead of losing the run."""
    from fem_slip import limits
    from fem_slip.solvers import adaptive
    from fem_slip.workflows.sticking import StickSpec, stick_point

    def refuse(self, *a, **k):
        raise limits.MemoryLimit("the factorisation of a 3D cap of 9999999 unknowns", 99.0, 1.0)

    monkeypatch.setattr(adaptive.LevelSolver, "solve_refined", refuse)
    d = stick_point(StickSpec(kappa=2.07e-3, lam_start=0.4, mesh="adaptive", accuracy=0.01), tmp_path,
                    log=lambda *a: None)
    assert d["status"] == "contact" and d["accuracy_reached"] is False and 0.14 < d["lambda_s"] < 0.17, d
    assert [L["status"] for L in d["levels"]] == ["contact", "solver_failed"], d["levels"]
    assert d["levels"][1]["message"].startswith("memory_limit: the factorisation of a 3D cap"), d["levels"][1]
    assert (tmp_path / "stick.json").exists() and len((tmp_path / "branch.csv").read_text().splitlines()) > 1
