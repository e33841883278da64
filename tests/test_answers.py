"""Every state answered (``fem_slip.answer``, ``fem-slip solve``): a permeable particle below its
sticking point is `sticks` with λ_s and its estimate, a sliding state near the transition or on a
repulsive plateau with pore flow converges to the request, and a status tells the truth on its
own (exit codes, what is kept).

The references: the sticking points of docs/validation.md (refined, half-space map: κ̄ = 1.03e-3
λ_s = 0.09955 ± 0.0004; coarse preset, BEM: κ̄ = 2.07e-3 λ_s = 0.1603, the sweep's branch end of
tests/test_sweep.py), traced independently here by ``stick_point`` from another start."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import fem_slip
from fem_slip import PoreFlowOptions, SolverOptions, State

BEM = PoreFlowOptions(engine="bem")


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "fem_slip", *args], capture_output=True, text=True, env=env)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A stick store of this module's own (never the user's cache)."""
    from fem_slip.workflows.state import StickStore
    return StickStore(tmp_path_factory.mktemp("sticks"))


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """The CLI runs of this module with a cache folder of their own."""
    return {**os.environ, "FEM_SLIP_CACHE": str(tmp_path_factory.mktemp("cache"))}


# -- sticking states -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def refined_stick(env, tmp_path_factory):
    out = tmp_path_factory.mktemp("stick") / "d"
    p = _cli("solve", "--lam", "0.01", "--kappa", "1.03e-3", "--accuracy", "0.02", "--out", str(out), env=env)
    return p, out


def test_a_state_below_its_sticking_point_sticks_with_lambda_s(refined_stick):
    p, out = refined_stick
    assert p.returncode == 0, p.stdout + p.stderr
    err = [ln for ln in p.stderr.splitlines() if not ln.startswith(("progress", "INFO"))]
    assert len(err) == 1 and "sticks at lam=0.01" in err[0] and "lambda_s" in err[0], p.stderr
    doc = json.loads((out / "result.json").read_text())
    st = doc["sticking"]
    assert doc["status"] == "sticks" and not doc["converged"], doc["status"]
    # docs/validation.md: 0.0995519 ± 0.00039 (4 levels at accuracy 0.005)
    assert st["lambda_s"] == pytest.approx(0.09955, abs=max(st["lambda_s_error"], 2e-4)), st
    assert 0 < st["relative_error"] <= 0.02 and st["accuracy_reached"], st
    # the fields are the branch end: a converged slipping state just above λ_s, nearly in contact
    assert st["lambda_s"] < doc["params"]["lam"] < 1.01 * st["lambda_s"], (doc["params"], st)
    assert doc["residual"] <= 1e-8 and 0 < doc["H_min"] < 0.01, (doc["residual"], doc["H_min"])
    assert (out / "fields.npz").exists() and not (out / "last_converged").exists()


def test_a_sticks_answer_agrees_with_stick_point_traced_from_another_start(refined_stick):
    """stick-point from lam_start 0.5 (another trace: other branch points, other refinement
    anchors) in a store of its own: λ_s agrees within the larger of the two estimates."""
    from fem_slip.workflows.sticking import StickSpec, stick_point
    doc = json.loads((refined_stick[1] / "result.json").read_text())["sticking"]
    other = stick_point(StickSpec(kappa=1.03e-3, lam_start=0.5, mesh="adaptive", accuracy=0.02), log=lambda *a: None)
    assert other["status"] == "contact" and other["accuracy_reached"], other["status"]
    bound = max(doc["lambda_s_error"], other["lambda_s_error"])
    assert abs(doc["lambda_s"] - other["lambda_s"]) <= bound, (doc["lambda_s"], other["lambda_s"], bound)


def test_the_next_state_of_the_same_particle_is_answered_from_the_store(refined_stick, env, tmp_path):
    p = _cli("solve", "--lam", "0.001", "--kappa", "1.03e-3", "--accuracy", "0.02", "--out", str(tmp_path / "d"),
             env=env)
    assert p.returncode == 0, p.stderr
    doc = json.loads((tmp_path / "d" / "result.json").read_text())
    first = json.loads((refined_stick[1] / "result.json").read_text())
    assert doc["status"] == "sticks" and doc["sticking"]["from_store"], doc["sticking"]
    assert doc["sticking"]["lambda_s"] == first["sticking"]["lambda_s"]
    assert doc["H_min"] == first["H_min"], "the stored branch end's fields"
    assert "from the stick store" in p.stdout, p.stdout


def test_a_preset_state_below_sticking_sticks_and_its_lambda_s_is_the_driver_s(store):
    """On presets the stick workflow pairs the preset with its neighbour (coarse: default) and
    answers default's λ_s. The driver's own natural λ path on default, stopped and traced on from
    its last converged state (``driver.transition``), ends at the same λ_s: another start and
    other steps on the same branch."""
    res = fem_slip.answer(State(lam=0.05, kappa=2.07e-3), "coarse", pore=BEM, store=store)
    st = res.sticking
    assert res.status == "sticks" and res.answered and not res.converged, res.report.status
    assert list(st["spec"]["levels"]) == ["coarse", "default"] and st["lambda_s_error"] > 0, st
    path = fem_slip.solve(State(lam=0.05, kappa=2.07e-3), "default", pore=BEM)
    assert path.report.status in ("stick", "fold"), path.report.status
    assert path.report.lam_critical == pytest.approx(st["lambda_s"], rel=1e-3), (path.report.lam_critical, st)
    assert any("biased high" in w for w in res.warnings), res.warnings
    again = fem_slip.answer(State(lam=0.02, kappa=2.07e-3), "coarse", pore=BEM, store=store)
    assert again.status == "sticks" and again.sticking["from_store"]


def test_an_impermeable_particle_is_never_sent_to_the_stick_workflow(store, monkeypatch):
    """κ̄ = 0: no sticking mechanism; a failure stays a failure, nothing traced."""
    from fem_slip.workflows import state as st
    monkeypatch.setattr(st, "compute", lambda *a, **k: pytest.fail("the stick workflow ran"))
    res = fem_slip.answer(State(lam=1e-3), "coarse", SolverOptions(max_iterations=1, continuation=False),
                          store=store)
    assert not res.answered and res.status == "max_iterations", res.status


# -- sliding states near the transition and on plateaus -----------------------------------------------
@pytest.mark.parametrize("lam, kappa, Cr", [
    (0.03, 2.07e-3, 0.2),    # repulsive plateau with pore flow: line_search_failed on main ceb73aa
    (0.1, 2.07e-3, 0.5),     # its second level's line search failed: "converged" on two levels
    (0.3, 1.03e-3, 0.0),     # above sticking (λ_s = 0.0996), neutral wall
    (1e-3, 0.0, 0.5),        # impermeable, repulsive
])
def test_sliding_states_of_the_stress_grid_converge_to_the_request(lam, kappa, Cr, store):
    res = fem_slip.answer(State(lam=lam, kappa=kappa, Cr=Cr), accuracy=0.02, store=store)
    assert res.status == "converged" and res.answered, (res.status, res.report.message)
    assert res.accuracy["reached"] and len(res.accuracy["levels"]) >= 3, res.accuracy
    worst = max(res.error_estimate.values())
    assert worst <= 0.02, f"estimate {worst:.3g} above the request 0.02 with status converged"


def test_a_split_smoother_that_fails_switches_to_the_whole_near_field_lu():
    """The split cycle (repulsion: film block + gap diagonal) returns itself switched for good
    to the whole near-field Jacobian's LU as its fallback; a second call goes on to the exact one."""
    from fem_slip.model.coupled import CoupledProblem
    from fem_slip.model.grid import FilmGrid
    from fem_slip.solvers.precond import TwoLevel
    exact = TwoLevel(CoupledProblem(FilmGrid.preset("coarse")), cycle="near", full_smoother=True)
    coarse = CoupledProblem(FilmGrid(3.0, 10))
    pb = CoupledProblem(FilmGrid.preset("coarse"))
    pb.set_state(State(lam=0.1, Cr=0.5))
    pc = TwoLevel(coarse, cycle="near", incomplete=True, fallback=exact)
    pc.refresh(pb, pb.initial_guess())
    assert pc.name == "two_level" and not pc.full_smoother
    assert pc.fallback() is pc and pc.full_smoother, "switched to the whole near-field LU"
    pc.refresh(pb, pb.initial_guess())
    assert pc.name == "near_ilu", pc.name
    assert pc.fallback() is exact


# -- statuses tell the truth -----------------------------------------------------------------------
def test_levels_short_of_the_request_are_accuracy_not_reached_and_kept(monkeypatch):
    from fem_slip.solvers import adaptive
    monkeypatch.setattr(adaptive, "MAX_LEVELS", 2)
    res = fem_slip.answer(State(lam=0.1), accuracy=0.001)
    assert res.status == "accuracy_not_reached" and not res.answered and not res.converged, res.status
    assert "no error estimate: 2 converged levels" in res.report.message, res.report.message
    kept = res.last_converged
    assert kept is not None and kept.converged and kept.status == "accuracy_not_reached"
    assert [L["nodes"] for L in kept.accuracy["levels"]] == [2145, 3035], kept.accuracy["levels"]


def test_cli_accuracy_not_reached_exits_3_and_keeps_the_last_level(tmp_path, monkeypatch, capsys):
    """Two levels allowed (no estimate): accuracy_not_reached, exit 3, one line naming an option of
    --accuracy (not --preset), no result.json, the last level in last_converged/ with that status."""
    from fem_slip import cli
    from fem_slip.solvers import adaptive
    monkeypatch.setattr(adaptive, "MAX_LEVELS", 2)
    out = tmp_path / "d"
    code = cli.main(["solve", "--lam", "0.1", "--accuracy", "0.001", "--quiet", "--out", str(out)])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("fem-slip:")]
    assert code == 3 and len(err) == 1, err
    assert "accuracy_not_reached" in err[0] and "--accuracy" in err[0] and "--preset" not in err[0], err
    assert not (out / "result.json").exists()
    kept = json.loads((out / "last_converged" / "result.json").read_text())
    assert kept["converged"] and kept["status"] == "accuracy_not_reached" and kept["params"]["lam"] == 0.1, kept
    assert [L["nodes"] for L in kept["accuracy"]["levels"]] == [2145, 3035]


def test_a_sticking_point_short_of_its_accuracy_is_no_answer_and_is_not_stored(tmp_path, monkeypatch):
    """A stick workflow whose levels stopped short of the request (here: faked) gives λ_s in the
    message, the solve's own status, and nothing in the store."""
    from fem_slip.workflows import state as st
    store = st.StickStore(tmp_path)
    doc = {"status": "contact", "lambda_s": 0.1, "lambda_s_error": 0.03, "accuracy_reached": False,
           "accuracy_requested": 0.02, "levels": [], "spec": {"lam_min": 1e-3}, "message": ""}
    monkeypatch.setattr(st, "compute", lambda *a, **k: (doc, [], None))
    res = st.solve(State(lam=0.05, kappa=2.07e-3), "coarse", pore=BEM, store=store)
    assert not res.answered and res.status != "sticks", res.status
    assert "lambda_s = 0.1" in res.report.message and "accuracy was not reached" in res.report.message
    assert store.disk.entries() == []


def test_the_store_key_holds_what_changes_the_answer():
    from fem_slip.workflows.state import StickStore, stick_spec
    s = State(lam=0.01, kappa=1e-3)
    base = PoreFlowOptions(engine="fem")
    keys = {StickStore.key(stick_spec(s, None, p, 0.02)) for p in (
        base, base.with_(degree=2), base.with_(geometry="sphere"), base.with_(far_bc="dirichlet"))}
    keys |= {StickStore.key(stick_spec(s, None, base, 0.01)), StickStore.key(stick_spec(s.with_(Cr=0.1), None, base, 0.02)),
             StickStore.key(stick_spec(s.with_(Lr=0.2, Cr=0.1), None, base, 0.02))}
    assert len(keys) == 7, "each pore option, accuracy, C_r and L_r a key of its own"
    assert StickStore.key(stick_spec(s, None, base, 0.02)) == StickStore.key(stick_spec(s.with_(lam=1e-4), None,
                                                                                          base, 0.02))


def test_a_sliding_state_its_path_misses_is_solved_from_the_branch_end(store, monkeypatch):
    """λ = 0.2 > λ_s = 0.156 (default preset, BEM): the driver's first solve is made to fail; the
    answer is the solve again from the stick workflow's branch end on the same grid, converged."""
    from fem_slip import driver
    from fem_slip.workflows import state as st
    real, calls = driver.solve, []

    def first_fails(state, grid=None, solver=None, pore=None, **kw):
        res = real(state, grid, solver, pore, **kw)
        calls.append(kw.get("start"))
        if len(calls) == 1:
            res.report.converged, res.report.status = False, "line_search_failed"
        return res
    monkeypatch.setattr(st.driver, "solve", first_fails)
    res = st.solve(State(lam=0.2, kappa=2.07e-3), "default", pore=BEM, store=store)
    assert res.status == "converged" and len(calls) == 2 and calls[1] is not None, (res.status, calls)
    assert calls[1].grid.name == "default" and calls[1].state.lam < 0.2
    assert "from the sticking-point trace's branch end" in res.report.message
    direct = real(State(lam=0.2, kappa=2.07e-3), "default", pore=BEM)
    assert res.H_min == pytest.approx(direct.H_min, rel=1e-6), (res.H_min, direct.H_min)


# -- the phase boundary ------------------------------------------------------------------------------
def test_phase_diagram_brackets_the_critical_repulsion_and_reuses_the_store(store, tmp_path):
    """κ̄ = 2.07e-3 on presets with the BEM: sticks at C_r = 0 (λ_s as `answer` found it, from the
    store) and at 0.1, slips at 0.2 (C_r* = 0.181 ± 0.006 with three bisections, benchmarks/results);
    the files hold one row per branch end, a second run reads every point from the store."""
    from fem_slip.workflows.phase import PhaseSpec, phase_diagram, write
    spec = PhaseSpec(kappas=(2.07e-3,), accuracy=None, pore=BEM, ladder=(0.2,), bisections=1)
    doc = phase_diagram(spec, store, log=lambda line: None)
    c = doc["curves"][0]
    assert c["status"] == "bracketed" and c["bracket"] == [0.1, 0.2] and c["Cr_star"] == pytest.approx(0.15), c
    rows = {r["Cr"]: r for r in c["rows"]}
    assert rows[0.0]["status"] == "contact", rows[0.0]
    assert rows[0.1]["status"] == "contact" and rows[0.2]["status"] == "slips", rows
    # the repulsion holds the gap open: the particle must slow down further before it sticks
    assert rows[0.1]["lambda_s"] < rows[0.0]["lambda_s"] - rows[0.0]["lambda_s_error"], rows
    files = write(doc, tmp_path)
    lines = (tmp_path / "phase.csv").read_text().splitlines()
    assert lines[0] == "kappa,Cr,lambda_s,lambda_s_error,status" and len(lines) == 4, lines
    assert all(f.exists() and f.stat().st_size > 0 for f in files)
    again = phase_diagram(spec, store, log=lambda line: None)["curves"][0]
    assert all(r["from_store"] for r in again["rows"]) and again["bracket"] == c["bracket"]


@pytest.mark.parametrize("args, words", [
    (["--kappa", "0"], ["--kappa", "0 < kappa <= 1"]),
    (["--kappa", "1e-3,abc"], ["--kappa", "comma-separated"]),
    (["--kappa", "1e-3", "--bisections", "-1"], ["--bisections", "integer >= 0"]),
    (["--kappa", "1e-3", "--accuracy", "0.02", "--darcy", "bem"], ["--darcy", "presets only"]),
    (["--kappa", "1e-3", "--degree", "2", "--darcy", "bem"], ["--degree", "--darcy fem"]),
])
def test_phase_diagram_refuses_bad_input_in_one_line(args, words, tmp_path):
    p = _cli("phase-diagram", *args, "--out", str(tmp_path / "d"))
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert all(w in lines[0] for w in words), lines[0]


def test_phase_files_in_si_are_the_dimensionless_rows_times_their_scales(tmp_path):
    """--si: phase.csv's c_r [Pa] and U_s [m/s] columns are C_r and λ_s through the case's scales
    (``Case.c_r_of``, ``Case.U_of``), a slipping row without a speed; the picture is written."""
    from fem_slip.params import read_case
    from fem_slip.workflows.phase import write
    case_file = tmp_path / "case.toml"
    case_file.write_text("eta = 1e-3\nR = 220e-9\nh0 = 22e-9\nG_p = 1e5\nkappa = 1e-19\nl_r = 2.2e-9\n")
    case = read_case(case_file, optional=("U", "c_r"), repulsion=True)
    doc = {"curves": [{"kappa": 2.07e-3, "status": "bracketed", "Cr_star": 0.15, "Cr_star_error": 0.05,
                       "bracket": [0.1, 0.2], "rows": [
                           {"Cr": 0.0, "lambda_s": 0.156, "lambda_s_error": 0.004, "status": "contact"},
                           {"Cr": 0.1, "lambda_s": 0.11, "lambda_s_error": 0.003, "status": "contact"},
                           {"Cr": 0.2, "lambda_s": None, "lambda_s_error": None, "status": "slips"}]}]}
    write(doc, tmp_path / "out", case)
    import csv
    with open(tmp_path / "out" / "phase.csv") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["c_r_Pa"]) for r in rows] == pytest.approx([case.c_r_of(c) for c in (0.0, 0.1, 0.2)], rel=1e-5)
    assert float(rows[1]["U_s_m_per_s"]) == pytest.approx(case.U_of(0.11), rel=1e-5)
    assert float(rows[1]["U_s_error"]) == pytest.approx(case.U_of(0.003), rel=1e-5)
    assert rows[2]["U_s_m_per_s"] == "" and rows[2]["status"] == "slips"
    assert (tmp_path / "out" / "phase.png").stat().st_size > 10_000
