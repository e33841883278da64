"""Science workflows: fits on synthetic data, resumable and distributed sweeps,
bad sweep arguments."""
import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from fem_slip.workflows import fits

RNG = np.random.default_rng(2026)


def test_strong_flow_exponent_from_noisy_power_law():
    lam = np.geomspace(2.0, 0.25, 8)
    h = 0.5 * lam**0.5 * (1 + 0.01 * RNG.standard_normal(lam.size))
    f = fits.strong_flow_exponent(lam, h)
    assert abs(f.params["a"] - 0.5) < 0.03, f
    assert abs(f.params["a"] - 0.5) < 4 * f.errors["a"] + 1e-3, "error bar must cover the truth"


def test_sticking_point_from_noisy_square_root_law():
    lam_s, A = 0.2, 0.7
    lam = np.array([0.23, 0.215, 0.207, 0.2025])
    h = A * np.sqrt(lam - lam_s) * (1 + 0.005 * RNG.standard_normal(lam.size))
    f = fits.sticking_point(lam, h)
    assert abs(f.params["lambda_s"] - lam_s) < 0.01 * lam_s, f      # the 1 % the issue asks for
    assert abs(f.params["A"] - A) < 0.05 * A, f
    assert abs(f.params["lambda_s"] - lam_s) < 4 * f.errors["lambda_s"] + 1e-5
    g = fits.sticking_power(lam, h)
    assert abs(g.params["beta"] - 0.5) < 0.1 and abs(g.params["lambda_s"] - lam_s) < 0.01 * lam_s, g


def test_sticking_power_recovers_a_linear_approach():
    lam = np.array([0.3, 0.25, 0.22, 0.205])
    g = fits.sticking_power(lam, 2.0 * (lam - 0.2) * (1 + 1e-3 * RNG.standard_normal(4)))
    assert abs(g.params["beta"] - 1.0) < 0.05 and abs(g.params["lambda_s"] - 0.2) < 2e-3, g


def test_plateau_from_noisy_data():
    lam = np.geomspace(0.5, 1e-4, 12)
    h = 0.1 * lam + 0.2 * np.sqrt(lam) + 0.15 + 1e-3 * RNG.standard_normal(lam.size)
    f = fits.plateau(lam, h)
    assert abs(f.params["H_r"] - 0.15) < 3e-3, f
    assert abs(f.params["b"] - 0.2) < 0.03, f
    assert abs(f.params["H_r"] - 0.15) < 4 * f.errors["H_r"] + 1e-4


def test_fits_reject_too_few_points():
    with pytest.raises(ValueError, match="at least"):
        fits.plateau([0.1, 0.01], [0.2, 0.15])


def test_a_fit_needs_more_points_than_parameters_inside_its_range():
    """An exactly determined fit has no scatter, hence no error bar (it used
    to print ± 1e-16), and points outside a fit's range are not borrowed (a
    strong-flow exponent from λ = 0.01 and 1e-3 used to print a = 9.94)."""
    with pytest.raises(fits.Undetermined, match="got 0") as e:
        fits.strong_flow_exponent([0.01, 1e-3], [0.02, 0.01])
    rec = e.value.record
    assert rec["undetermined"] and rec["params"] == {"a": None, "C": None} and rec["errors"]["a"] is None
    with pytest.raises(fits.Undetermined, match="got 2"):
        fits.strong_flow_exponent([2.0, 0.5, 0.1], [0.7, 0.35, 0.15])     # two points in range: exact
    lam = np.geomspace(0.5, 1e-3, 4)[:3]                                     # three points, three parameters
    with pytest.raises(fits.Undetermined, match="at least 4"):
        fits.plateau(lam, 0.1 * lam + 0.2 * np.sqrt(lam) + 0.15)
    with pytest.raises(fits.Undetermined, match="at least 4"):
        fits.sticking_power([0.3, 0.25, 0.21], [0.2, 0.1, 0.02])
    # one point more than parameters: a value with the scatter's error bar
    lam = np.array([2.0, 1.0, 0.5])
    f = fits.strong_flow_exponent(lam, 0.5 * lam**0.5 * np.array([1.0, 1.01, 0.99]))
    assert f.to_dict()["undetermined"] is None and 1e-4 < f.errors["a"] < 0.1, f


def test_a_square_root_fit_above_a_converged_state_is_undetermined():
    """H_min closing linearly: the √ fit through the lowest four states put λ_s
    above the lowest of them (0.2146 for a state converged at 0.2077)."""
    lam = np.array([0.42, 0.33, 0.26, 0.2077])
    with pytest.raises(fits.Undetermined, match="not a square root"):
        fits.sticking_point(lam, 2.0 * (lam - 0.2077 + 2e-4))


# -- sweeps through the command line --------------------------------------------------
SWEEP = ["sweep", "--kappa", "2.07e-3", "--Cr", "0", "--lam-max", "1", "--lam-min", "0.05",
         "--n", "6", "--preset", "coarse", "--darcy", "bem", "--no-progress"]


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "fem_slip", *args], capture_output=True, text=True, **kw)


def _rows(path):
    """CSV rows without the wall-time column (the only one that may differ)."""
    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    p = _cli(*SWEEP, "--out", str(out))
    assert p.returncode == 0, p.stderr
    return out, p


@pytest.fixture(scope="module")
def serial_sweep(serial_run):
    return serial_run[0]


LONG_FLOAT = re.compile(r"\d\.\d{8,}")       # a number printed at full precision


def test_sweep_writes_rows_and_stops_at_sticking(serial_sweep):
    import json
    rows = _rows(serial_sweep / "sweep.csv")
    assert list(rows[0]) == ["lam", "H_min", "F_D", "F_L", "Q", "status", "iterations", "residual"]
    conv = [r for r in rows if r["status"] == "converged"]
    # every swept λ below the branch end's λ_s is answered `sticks`, the one the sweep stopped at
    # (0.0911) and the one it never solved (0.05), without fields
    below = [r for r in rows if float(r["lam"]) < 0.160328]
    assert [float(r["lam"]) for r in below] == pytest.approx([0.0911, 0.05], rel=1e-3), rows
    assert all(r["status"] == "sticks" and r["H_min"] == "" for r in below), below
    assert all(float(r["lam"]) > 0.160328 for r in conv)
    assert all(float(r["residual"]) <= 1e-8 for r in conv)
    lam = [float(r["lam"]) for r in rows]
    assert lam == sorted(lam, reverse=True), "rows walk from strong to weak flow"
    doc = json.loads((serial_sweep / "sweep.json").read_text())
    end = doc["branch_end"]
    last = doc["lam_last_converged"]
    # converged states right up to the sticking point: the branch end, within 1 %
    # below the last converged λ (as stick-point finds it on this grid: 0.160328)
    assert end["status"] == "contact" and last - 0.01 * last < end["lambda_s"] < last, (last, end)
    assert end["lambda_s"] == pytest.approx(0.160328, rel=1e-4)
    assert end["beta"] == pytest.approx(1.0, abs=0.05) and end["beta_points"] >= 3, end
    assert abs(doc["fits"]["sticking_power"]["params"]["lambda_s"] - last) < 0.01 * last


def test_sweep_sticking_point_is_the_branch_end_never_above_a_converged_state(serial_run):
    """The √ fit put λ_s above a converged state (0.2146 beside 0.2077) and the
    figure drew it right of the last point: the sticking point is now the
    branch end, the √ fit undetermined where the data contradict it, and the
    figure marks the branch end."""
    import json
    from fem_slip.workflows.figures import sticking_mark
    out, p = serial_run
    doc = json.loads((out / "sweep.json").read_text())
    conv = [r["lam"] for r in doc["rows"] if r["status"] == "converged"]
    sq = doc["fits"]["sticking"]
    assert sq["undetermined"] or sq["params"]["lambda_s"] < min(conv), sq
    assert sq["undetermined"] is None or "square root" in sq["undetermined"]
    assert sticking_mark(doc) == doc["branch_end"]["lambda_s"] < min(conv)
    assert f"lambda_s = {doc['branch_end']['lambda_s']:.6g} (branch end" in p.stdout, p.stdout
    assert "sticking (square-root fit): undetermined" in p.stdout or sq["undetermined"] is None
    # numbers to their meaningful digits (no "λ=0.20767703593699455"), every file written named
    assert not LONG_FLOAT.search(p.stdout), p.stdout
    wrote = next(line for line in p.stdout.splitlines() if line.startswith("wrote"))
    for f in ("sweep.csv", "sweep.json", doc["start"]):
        assert str(out / f) in wrote, wrote


def test_under_resolved_sweep_exits_3_with_the_hint_and_undetermined_fits(tmp_path):
    """A neutral-wall sweep below the coarse grid's λ_res ends under_resolved:
    exit 3 with solve's hint (it exited 0), the progress bar completed with
    why it stopped (it stopped at "1/2"), and the strong-flow fit from two
    points outside λ >= 0.25 undetermined in print, JSON (it printed
    a=9.9413 ± 3.4e-14)."""
    import json
    out = tmp_path / "ur"
    p = _cli("sweep", "--kappa", "0", "--Cr", "0", "--lam-max", "0.01", "--lam-min", "1e-3", "--n", "2",
             "--preset", "coarse", "--out", str(out))
    assert p.returncode == 3, p.stdout + p.stderr
    assert "under_resolved" in p.stderr and "--preset auto" in p.stderr, p.stderr
    bar = [line for line in p.stderr.splitlines() if line.startswith("[")]
    assert bar[-1].startswith("[" + "#" * 24 + "] stopped after 2/2: under_resolved"), bar
    assert "strong_flow: undetermined" in p.stdout and "± 3.4e-14" not in p.stdout, p.stdout
    fit = json.loads((out / "sweep.json").read_text())["fits"]["strong_flow"]
    assert fit["undetermined"] and fit["params"]["a"] is None


def test_batch_rows_stay_below_lam_max_and_undetermined_fits_say_so(tmp_path):
    """A sticking particle whose first λ already fails: the continuation's last
    converged state above --lam-max (λ = 0.16 for --lam-max 0.1) is no row, and
    that pair has no answer (exit 3);
    batch.csv writes "undetermined" where it wrote exactly determined fits;
    --kappa/--Cr beside --batch are refused (they were ignored)."""
    batch = tmp_path / "pairs.txt"
    batch.write_text("0 1\n2.07e-3 0\n")
    args = ["sweep", "--batch", str(batch), "--lam-max", "0.1", "--lam-min", "0.01", "--n", "3",
            "--preset", "coarse", "--darcy", "bem", "--no-progress", "--out", str(tmp_path / "b")]
    p = _cli(*args)
    # the sticking pair has no converged state at or below --lam-max: no answer for it, exit 3, named
    assert p.returncode == 3 and "kappa=0.00207 Cr=0: sweep has no answer" in p.stderr, p.stderr
    for d in ("kappa=0_Cr=1", "kappa=0.00207_Cr=0"):
        assert all(float(r["lam"]) <= 0.1 for r in _rows(tmp_path / "b" / d / "sweep.csv")), d
    with open(tmp_path / "b" / "batch.csv") as f:
        rows = {r["Cr"]: r for r in csv.DictReader(f)}
    assert rows["1"]["H_r"] == rows["1"]["a_strong_flow"] == "undetermined", rows     # 3 points, 3 parameters
    assert rows["0"]["status"] == "stick" and rows["0"]["lambda_s"] == "undetermined", rows
    for extra in (["--kappa", "0"], ["--Cr", "1"]):
        q = _cli(*args, *extra)
        assert q.returncode == 2 and extra[0] in q.stderr and "--batch" in q.stderr, q.stderr
        assert len(q.stderr.strip().splitlines()) == 1
    q = _cli("sweep", "--batch", str(tmp_path / "missing.txt"), "--out", str(tmp_path / "m"))
    assert q.returncode == 2 and q.stderr.count("\n") == 1 and "missing.txt" in q.stderr, q.stderr


def test_sweep_help_names_the_files_it_writes():
    from fem_slip.cli import _parser
    sub = _parser()._subparsers._group_actions[0].choices["sweep"]
    assert "vtk/film-<k>-lam=<λ>.vtu" in sub.format_help().replace("\n", " ").replace("  ", "")


def test_killed_sweep_resumes_to_the_same_csv(serial_sweep, tmp_path):
    out = tmp_path / "resumed"
    proc = subprocess.Popen([sys.executable, "-m", "fem_slip", *SWEEP, "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    csv_path = out / "sweep.csv"
    t0 = time.time()
    while time.time() - t0 < 300 and proc.poll() is None:
        if csv_path.exists() and len(csv_path.read_text().splitlines()) >= 3:   # 2 states done
            break
        time.sleep(0.05)
    killed = proc.poll() is None
    if killed:
        proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert killed, "the sweep finished before it could be interrupted"
    partial = _rows(csv_path)
    assert 2 <= len(partial) < len(_rows(serial_sweep / "sweep.csv"))
    p = _cli(*SWEEP, "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert _rows(csv_path) == _rows(serial_sweep / "sweep.csv")
    assert len(list(out.glob("state-*.npz"))) == 1


def test_sweep_with_other_arguments_in_the_same_directory_is_refused(serial_sweep):
    p = _cli(*[a if a != "6" else "7" for a in SWEEP], "--out", str(serial_sweep))
    assert p.returncode == 2 and "other arguments" in p.stderr


@pytest.mark.parametrize("args, name", [
    (["--lam-max", "0.01", "--lam-min", "1"], "lam-min"),
    (["--n", "1"], "--n 1"),
    (["--preset", "nope"], "auto"),                   # the unknown-preset message lists auto too
    (["--lam-max", "200"], "--lam-max 200"),          # named as typed, not as a state's --lam
    (["--lam-min", "-1"], "lam-min"),
    (["--lam-max", "1", "--lam-min", "1e-3", "--preset", "weak"], "lam-max"),   # weak: lam <= 0.02
])
def test_bad_sweep_arguments_exit_2(args, name, tmp_path):
    base = ["sweep", "--kappa", "0", "--Cr", "1", "--out", str(tmp_path / "x")]
    p = _cli(*base, *args)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and name in lines[0], p.stderr


# -- MPI ------------------------------------------------------------------------------
def _mpirun():
    exe = shutil.which("mpirun")
    if exe is None:
        pytest.skip("mpirun not installed")
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1")
    return [exe, "-n", "2"], env


def test_two_rank_batch_gives_the_serial_rows(tmp_path):
    """Pairs over ranks: each sweep is the serial computation, row for row —
    with one BLAS thread in both runs (thread counts change the round-off)."""
    batch = tmp_path / "pairs.txt"
    batch.write_text("kappa, Cr\n0, 1\n2.07e-3, 0\n")
    args = ["sweep", "--batch", str(batch), "--lam-max", "1", "--lam-min", "0.05", "--n", "5",
            "--preset", "coarse", "--darcy", "bem", "--no-progress"]
    mpi, env = _mpirun()
    env["OPENBLAS_NUM_THREADS"] = "1"
    p = subprocess.run([*mpi, sys.executable, "-m", "fem_slip", *args, "--out", str(tmp_path / "mpi")],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    s = _cli(*args, "--out", str(tmp_path / "serial"), env=env)
    assert s.returncode == 0, s.stderr
    for d in ("kappa=0_Cr=1", "kappa=0.00207_Cr=0"):
        assert _rows(tmp_path / "mpi" / d / "sweep.csv") == _rows(tmp_path / "serial" / d / "sweep.csv"), d
    assert (tmp_path / "mpi" / "batch.csv").read_text() == (tmp_path / "serial" / "batch.csv").read_text()


def test_two_rank_single_sweep_matches_serial(tmp_path):
    """One sweep split into two λ segments: the same states (to the solver
    tolerance; the second segment starts from a direct solve, not continuation)."""
    args = ["sweep", "--kappa", "0", "--Cr", "1", "--lam-max", "1", "--lam-min", "0.01", "--n", "6",
            "--preset", "coarse", "--no-progress"]
    mpi, env = _mpirun()
    p = subprocess.run([*mpi, sys.executable, "-m", "fem_slip", *args, "--out", str(tmp_path / "mpi")],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    s = _cli(*args, "--out", str(tmp_path / "serial"))
    assert s.returncode == 0, s.stderr
    a, b = _rows(tmp_path / "mpi" / "sweep.csv"), _rows(tmp_path / "serial" / "sweep.csv")
    assert len(a) == len(b) == 6
    for ra, rb in zip(a, b):
        assert ra["lam"] == rb["lam"] and ra["status"] == rb["status"] == "converged"
        for k in ("H_min", "F_D", "F_L"):
            assert abs(float(ra[k]) - float(rb[k])) <= 1e-7 * abs(float(rb[k])), (k, ra, rb)


def test_critical_repulsion_brackets_by_sweeps(tmp_path):
    """The published-route estimate exists, and the sweeps behind the check
    really stick below the bracket and slip (down to lam_min) above it."""
    import json
    from fem_slip.workflows.critical import CriticalSpec, critical_repulsion
    spec = CriticalSpec.of(2.07e-3, ladder=(0.5, 1.0, 2.0), bisections=1, preset="coarse", darcy="bem",
                           lam_min=1e-2, n=8)
    r = critical_repulsion(spec, tmp_path, log=lambda *a: None)
    est, sw = r["estimate"], r["sweeps"]
    assert est["Cr_star"] > 0 and est["beta"] > 0, est       # H_r grows with C_r
    lo, hi = sw["Cr_stick"], sw["Cr_slip"]
    assert 0 < lo < hi
    runs = sw["runs"]
    assert runs[f"{hi:.6g}"]["status"] == "complete"
    assert runs[f"{lo:.6g}"]["status"] in ("stick", "fold")
    assert json.loads((tmp_path / "critical.json").read_text())["sweeps"]["Cr_slip"] == hi
    # the branch ends bracket C_r* too, consistently with the sweeps (same grid and map)
    br = r["branches"]
    assert br["Cr_stick"] < br["Cr_star"] < br["Cr_slip"] and br["Cr_star_error"] > 0
    assert br["Cr_stick"] <= sw["Cr_slip"] and sw["Cr_stick"] <= br["Cr_slip"], (br, sw)
    stick = [c for c in br["curve"] if c["status"] in ("contact", "fold")]
    assert stick and all(c["lambda_s"] > 1e-2 for c in stick), br["curve"]


def test_critical_extrapolated_to_zero_lambda():
    """The contact curve λ_s(C_r) extrapolated linearly to λ = 0 from its two
    highest-C_r sticking points (slipping ends and lower points ignored); no
    answer from one point, a curve that does not fall, or outside the bracket."""
    from fem_slip.workflows.critical import extrapolated_critical
    line = [{"Cr": c, "lambda_s": 0.4 * (0.2 - c)} for c in (0.1, 0.17, 0.185)] + [{"Cr": 0.3, "lambda_s": None}]
    assert extrapolated_critical(line) == pytest.approx(0.2, rel=1e-12)
    assert extrapolated_critical(line, 0.185, 0.3) == pytest.approx(0.2, rel=1e-12)
    assert extrapolated_critical(line, 0.185, 0.19) is None           # beyond the slipping end of the bracket
    assert extrapolated_critical(line[:1]) is None
    assert extrapolated_critical([{"Cr": 0.1, "lambda_s": 0.01}, {"Cr": 0.2, "lambda_s": 0.02}]) is None


def test_figures_write_png_and_the_data_behind_them(serial_sweep, tmp_path):
    import json
    import fem_slip
    from fem_slip.workflows.figures import regime_map, state_figures, sweep_figures
    from fem_slip.workflows.sweep import last_converged
    doc = json.loads((serial_sweep / "sweep.json").read_text())
    files = sweep_figures([doc], tmp_path) + regime_map([doc], tmp_path)
    last = last_converged(serial_sweep)
    res = fem_slip.solve(last.state, "coarse", pore=fem_slip.PoreFlowOptions(engine="bem"), start=last)
    assert res.converged and res.state.lam == doc["lam_last_converged"]
    files += state_figures(res, tmp_path)
    for f in files:
        assert f.exists() and f.stat().st_size > 0, f
    prof = np.loadtxt(tmp_path / "state_profiles.csv", delimiter=",", skiprows=1)
    assert np.allclose(prof[:, 1], res.H[:, 0]) and np.allclose(prof[:, 4], res.V[:, 0])
    defl = np.loadtxt(tmp_path / "state_deflection.csv", delimiter=",", skiprows=1)
    # U_Z = K(λP) + K(P_r): the split adds up
    assert np.allclose(defl[:, 1], defl[:, 2] + defl[:, 3], atol=1e-10)
    reg = np.loadtxt(tmp_path / "regime_map.csv", delimiter=",", skiprows=1)
    assert set(reg[:, 2]) == {0.0, 1.0}, "a sticking sweep has slip and stick points"


@pytest.mark.parametrize("broken", ["sweep.json", "state"])
def test_an_unreadable_sweep_directory_is_refused_in_one_line(tmp_path, broken):
    """A truncated sweep.json or resume state in --out: exit 2 naming the file, no traceback."""
    out = tmp_path / "s"
    args = ["sweep", "--kappa", "0", "--Cr", "0", "--lam-max", "0.1", "--lam-min", "0.05", "--n", "2",
            "--preset", "coarse", "--no-progress", "--out", str(out)]
    assert _cli(*args).returncode == 0
    if broken == "sweep.json":
        (out / "sweep.json").write_text('{"args": ')
    else:
        doc = json.loads((out / "sweep.json").read_text())
        doc["finished"] = False                          # make it resume from its state file
        (out / "sweep.json").write_text(json.dumps(doc))
        (out / doc["start"]).write_bytes(b"PK\x03\x04 truncated")
    p = _cli(*args)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "unreadable" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
