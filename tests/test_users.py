"""Users' side of the outputs: files readable by others (the umask), pictures
without empty maps or overlapping colour-bar text, physical (SI) units in and
out, limits on memory and time, progress reports."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


def _cli(*args, env=None, cwd=None):
    return subprocess.run([sys.executable, "-m", "fem_slip", *args], capture_output=True, text=True, env=env,
                          cwd=cwd)


def _one_line_refusal(p, *words):
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stdout + p.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


# -- readable outputs -----------------------------------------------------------------------
def test_json_outputs_are_standard_json():
    """A missing estimate (inf/NaN) is null: Python's json would write Infinity/NaN, which
    jq, JavaScript or a spreadsheet cannot read; numpy scalars are plain numbers."""
    from fem_slip.storage import json_text
    doc = {"error_estimate": {"H_min": float("inf"), "Q": np.float64(0.02)}, "levels": [(float("nan"), 1)],
           "n": np.int64(3)}
    text = json_text(doc)
    assert "Infinity" not in text and "NaN" not in text, text
    assert json.loads(text) == {"error_estimate": {"H_min": None, "Q": 0.02}, "levels": [[None, 1]], "n": 3}
    assert '"n": 3\n' in text, text


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o077])
def test_atomic_write_gives_the_umask_mode(tmp_path, mask):
    from fem_slip.storage import atomic_write
    old = os.umask(mask)
    try:
        atomic_write(tmp_path / "a.json", "{}")
        atomic_write(tmp_path / "b.npz", lambda f: np.savez(f, x=np.zeros(2)))
    finally:
        os.umask(old)
    for name in ("a.json", "b.npz"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~mask, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.npz"], "no temporary left"


def test_solve_outputs_are_readable_by_others(tmp_path):
    out = tmp_path / "d"
    p = subprocess.run([sys.executable, "-c", "import os, sys; os.umask(0o022); from fem_slip.cli import main; "
                        f"sys.exit(main(['solve', '--lam', '0.1', '--preset', 'coarse', '--out', {str(out)!r}, "
                        "'--vtk']))"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    for name in ("result.json", "fields.npz", "film.vtu", "film.units.json"):
        assert (out / name).stat().st_mode & 0o777 == 0o644, name


# -- pictures -------------------------------------------------------------------------------
def _fields(zero=("P_r", "V")):
    X = np.linspace(-3, 3, 41)
    XX, YY = np.meshgrid(X, X, indexing="ij")
    f = {"X": X, "Y": X.copy(), "P": np.exp(-XX**2 - YY**2) * XX, "H": 1 + XX**2 + YY**2,
         "U_Z": np.exp(-XX**2 - YY**2), "P_r": np.exp(-(XX + 1)**2 - YY**2), "V": -XX * np.exp(-XX**2 - YY**2)}
    for k in zero:
        f[k] = np.zeros_like(XX)
    return f


def _panel_colours(png, row, col):
    """Distinct colours in the map area of panel (row, col) of film_fields.png
    (2 × 3 panels; the caption strip and the colour bar excluded)."""
    import matplotlib.image as mpimg
    img = mpimg.imread(png)[..., :3]
    h, w = img.shape[0] // 2, img.shape[1] // 3
    block = img[row * h + h // 8: row * h + (3 * h) // 4, col * w + w // 8: col * w + (7 * w) // 8]
    return len(np.unique((block * 255).astype(np.uint8).reshape(-1, 3), axis=0)), float(block.mean())


@pytest.mark.filterwarnings("ignore")
def test_identically_zero_fields_get_no_map(tmp_path):
    pytest.importorskip("pyvista")
    from fem_slip.io.render import film_pictures
    film_pictures(_fields(zero=()), tmp_path / "all")
    film_pictures(_fields(), tmp_path / "zero")
    n_all, _ = _panel_colours(tmp_path / "all" / "film_fields.png", 1, 0)     # P_r drawn
    n_zero, mean = _panel_colours(tmp_path / "zero" / "film_fields.png", 1, 0)
    assert n_all > 30, "P_r is drawn when it is not zero"
    assert n_zero <= 2 and mean > 0.95, "no (uniformly coloured) map for an identically zero P_r"
    for col in range(3):                                                       # P, H, U_Z still drawn
        assert _panel_colours(tmp_path / "zero" / "film_fields.png", 0, col)[0] > 30


# -- physical units ---------------------------------------------------------------------------
MICROGEL = {"eta": 1e-3, "U": 1e-4, "R": 220e-9, "h0": 22e-9, "G_p": 1e5, "kappa": 1e-18, "c_r": 7e4, "l_r": 5e-9}


def _toml(path, values):
    path.write_text("".join(f"{k} = {v!r}\n" for k, v in values.items()))
    return path


def _doc_expr(text):
    """A formula of docs/formulation.md as Python, in the SI inputs (implicit
    products made explicit: "6 η U R^{1/2}" → "6*eta*U*R**(1/2))"."""
    import re
    e = text.replace("η", " eta ").replace("√", " sqrt ").replace("G_p", "Gp").replace("κ", " kappa ")
    e = re.sub(r"\^\{([^}]*)\}", r"**(\1)", e).replace("²", "**2")
    tokens = re.findall(r"\*\*|[A-Za-z_][A-Za-z_0-9]*|\d+(?:\.\d+)?|[()*/+-]", e)
    out = []
    for t in tokens:
        if out and (re.match(r"[\w)]", out[-1][-1]) and re.match(r"[\w(]", t)) and out[-1] != "sqrt":
            out.append("*")
        out.append(t)
    return "".join(out)


def _formulation_tables():
    text = (Path(__file__).resolve().parent.parent / "docs" / "formulation.md").read_text()
    sect = text.split("## §1", 1)[1].split("\n## ", 1)[0]
    rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in sect.splitlines()
            if ln.startswith("|") and "---" not in ln]
    return rows


def test_si_round_trip_follows_the_scalings_table(tmp_path):
    """CASE.toml → dimensionless state and scales, each as the formula in
    docs/formulation.md §1 evaluated on the SI inputs; back from the state
    to the SI inputs; observables times their units."""
    import math
    from fem_slip.params import PhysicalInputs, read_case
    case = read_case(_toml(tmp_path / "c.toml", MICROGEL))
    env = {**MICROGEL, "Gp": MICROGEL["G_p"], "sqrt": math.sqrt}
    env["r0"] = math.sqrt(env["R"] * env["h0"])
    env["V_c"] = env["U"] * math.sqrt(env["h0"]) / (2 * math.sqrt(env["R"]))
    units = {"r0 = √(R h0)": "r0", "h0": "h0", "P_c = 6 η U R^{1/2} / h0^{3/2}": "P_c",
             "G_p h0^{1/2} / R^{1/2} (\"elastic units\")": "elastic_pressure",
             "V_c = U h0^{1/2} / (2 R^{1/2})": "V_c", "6 η R U": "F", "V_c r0²": "Q"}
    groups = {"flow strength λ": "lam", "permeability κ̄": "kappa", "repulsion strength C_r": "Cr",
              "repulsion length L_r": "Lr"}
    scales, state, seen = case.scales(), case.state(), set()
    for row in _formulation_tables():
        if row[1] in units:
            expr = row[1].split("=")[-1].split("(\"")[0]
            assert math.isclose(scales[units[row[1]]], eval(_doc_expr(expr), env), rel_tol=1e-12), row
            seen.add(units[row[1]])
        if row[0] in groups:
            expr = row[1].split("(")[0] if "κ the" in row[1] else row[1]
            assert math.isclose(getattr(state, groups[row[0]]), eval(_doc_expr(expr), env), rel_tol=1e-12), row
            seen.add(groups[row[0]])
    assert seen == set(units.values()) | set(groups.values()), "every row of the tables checked"
    back = PhysicalInputs.from_state(state, eta=MICROGEL["eta"], G_p=MICROGEL["G_p"], h0=MICROGEL["h0"])
    for k in ("U", "R", "kappa", "c_r", "l_r"):
        assert math.isclose(getattr(back, k), MICROGEL[k], rel_tol=1e-12), k
    assert math.isclose(case.U_of(state.lam), MICROGEL["U"], rel_tol=1e-12)
    assert math.isclose(case.c_r_of(state.Cr), MICROGEL["c_r"], rel_tol=1e-12)
    si = case.si_observables(H_min=0.5, F_D=2.0, F_L=3.0, Q=4.0)
    assert si["H_min"] == 0.5 * 22e-9 and math.isclose(si["F_D"], 2.0 * 6 * 1e-3 * 220e-9 * 1e-4)
    assert math.isclose(si["Q"], 4.0 * env["V_c"] * env["r0"]**2)
    e_case = read_case(_toml(tmp_path / "e.toml", {**{k: v for k, v in MICROGEL.items() if k != "G_p"},
                                                   "E": 3e4, "nu": 0.4}))
    assert math.isclose(e_case.Gp, math.pi * 3e4 / (1 - 0.16))


@pytest.mark.parametrize("change, words", [
    ({"U": None}, ["missing key U", "m/s"]),
    ({"mu": 1e-3}, ["unknown key 'mu'", "eta"]),
    ({"R": 220.0}, ["R = 220.0 is out of range", "1 m"]),
    ({"h0": 3e-7}, ["h0", "below R"]),
    ({"eta": "water"}, ["eta", "not a number", "Pa s"]),
    ({"E": 3e4}, ["exactly one of E", "G_p"]),
    ({"c_r": 7e9}, ["dimensionless Cr", "1e4"]),
    ({"l_r": None}, ["missing key l_r"]),
])
def test_a_bad_case_file_is_refused_naming_the_key(tmp_path, change, words):
    from fem_slip.params import ParameterError, read_case
    vals = {**MICROGEL, **change}
    path = _toml(tmp_path / "bad.toml", {k: v for k, v in vals.items() if v is not None})
    with pytest.raises(ParameterError) as e:
        read_case(path)
    for w in words:
        assert w in str(e.value), (w, str(e.value))
    p = _cli("solve", "--si", str(path))
    _one_line_refusal(p, "bad.toml", *words)


def test_si_refuses_a_dimensionless_option_beside_it_and_needs_one_of_them(tmp_path):
    path = _toml(tmp_path / "c.toml", MICROGEL)
    _one_line_refusal(_cli("solve", "--si", str(path), "--lam", "0.1"), "--lam", "conflicts with --si", "lam = ")
    _one_line_refusal(_cli("solve", "--si", str(path), "--R-over-h0", "5"), "--R-over-h0", "conflicts")
    _one_line_refusal(_cli("stick-point", "--si", str(path), "--kappa", "1e-3", "--out", str(tmp_path / "o")),
                      "--kappa", "conflicts")
    _one_line_refusal(_cli("sweep", "--si", str(path), "--batch", "x", "--out", str(tmp_path / "o")),
                      "--batch", "conflicts")
    _one_line_refusal(_cli("solve", "--Cr", "1"), "--lam is required", "--si")
    _one_line_refusal(_cli("critical", "--out", str(tmp_path / "o")), "--kappa is required", "--si")
    no_lr = _toml(tmp_path / "n.toml", {**MICROGEL, "c_r": 0.0, "l_r": None} | {})
    no_lr.write_text("\n".join(ln for ln in no_lr.read_text().splitlines() if not ln.startswith("l_r")))
    _one_line_refusal(_cli("critical", "--si", str(no_lr), "--out", str(tmp_path / "o")), "missing key l_r")
    # an impermeable case: the refusal names the case file's kappa, not the --kappa nobody typed
    dry = _toml(tmp_path / "dry.toml", {k: v for k, v in {**MICROGEL, "kappa": 0.0}.items() if k != "U"})
    line = _one_line_refusal(_cli("critical", "--si", str(dry), "--out", str(tmp_path / "o")),
                             "dry.toml", "kappa = 0", "0 < kappa <= 1e-4 m²")
    assert "--kappa" not in line, line


def test_solve_si_writes_si_beside_the_dimensionless_result(tmp_path):
    path = _toml(tmp_path / "c.toml", MICROGEL)
    p = _cli("solve", "--si", str(path), "--preset", "coarse", "--out", str(tmp_path / "o"))
    assert p.returncode == 0, p.stderr
    doc = json.loads((tmp_path / "o" / "result.json").read_text())
    assert doc["params"]["lam"] == pytest.approx(6 * 1e-3 * 1e-4 * 220e-9 / (1e5 * 22e-9**2), rel=1e-12)
    assert doc["si"]["H_min"] == pytest.approx(doc["H_min"] * 22e-9, rel=1e-12)
    assert doc["si"]["F_D"] == pytest.approx(doc["F_D"] * 6 * 1e-3 * 220e-9 * 1e-4, rel=1e-12)
    assert set(doc["si"]["scales"]) >= {"r0", "h0", "P_c", "V_c", "F"}
    si_line = [ln for ln in p.stdout.splitlines() if ln.startswith("si ")]
    assert len(si_line) == 1 and " m " in si_line[0] and " N " in si_line[0], p.stdout
    assert "result   H_min=" in p.stdout, "the dimensionless summary stays"
    plain = _cli("solve", "--lam", "0.1", "--preset", "coarse", "--out", str(tmp_path / "d"))
    assert "si" not in json.loads((tmp_path / "d" / "result.json").read_text()), "unchanged without --si"
    assert "si " not in plain.stdout


def test_scales_prints_the_state_and_the_units(tmp_path):
    path = _toml(tmp_path / "c.toml", {k: v for k, v in MICROGEL.items() if k != "U"})
    p = _cli("scales", str(path))
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert "C_r" in out and "2.21359" in out and "needs U" in out and "r0" in out and "6.95701e-08 m" in out
    p = _cli("scales", str(_toml(tmp_path / "u.toml", MICROGEL)))
    assert "0.00272727" in p.stdout and "P_c" in p.stdout and "86.2439 Pa" in p.stdout


def test_stick_point_si_gives_the_sticking_speed(tmp_path):
    case = {k: v for k, v in MICROGEL.items() if k not in ("U", "l_r")} | {"c_r": 0.0}
    path = _toml(tmp_path / "c.toml", case)
    p = _cli("stick-point", "--si", str(path), "--levels", "coarse", "--out", str(tmp_path / "o"))
    assert p.returncode == 0, p.stderr
    doc = json.loads((tmp_path / "o" / "stick.json").read_text())
    U_s = doc["lambda_s"] * 1e5 * 22e-9**2 / (6 * 1e-3 * 220e-9)
    assert doc["si"]["U_s"] == pytest.approx(U_s, rel=1e-12)
    assert "U_s = " in p.stdout and "m/s" in p.stdout and "lambda_s = " in p.stdout


# -- limits and progress ----------------------------------------------------------------------
def test_a_memory_limit_stops_a_refined_run_cleanly_with_its_last_level_and_progress(tmp_path):
    """λ = 0.1 to 0.003 refines through 2145, 3035, 5124, … nodes: a limit
    between the projections of 3035 and 5124 nodes stops it before the third
    level — status memory_limit, exit 3, one line, the second level in
    last_converged/ with its estimate; progress.jsonl holds every stage."""
    from fem_slip import limits
    limit = 0.5 * (limits.level_gb(3035) + limits.level_gb(5124))
    out = tmp_path / "d"
    p = _cli("solve", "--lam", "0.1", "--accuracy", "0.003", "--max-memory", f"{limit:.6f}", "--out", str(out))
    assert p.returncode == 3, p.stdout + p.stderr
    err = [ln for ln in p.stderr.splitlines() if not ln.startswith("progress ")]
    assert len(err) == 1 and "memory_limit" in err[0] and "5124 nodes" in err[0] and "GB" in err[0], p.stderr
    assert "Traceback" not in p.stderr and not (out / "result.json").exists()
    lc = json.loads((out / "last_converged" / "result.json").read_text())
    assert lc["converged"] and [lev["nodes"] for lev in lc["accuracy"]["levels"]] == [2145, 3035]
    assert lc["error_estimate"]["H_min"] > 0
    recs = [json.loads(ln) for ln in (out / "progress.jsonl").read_text().splitlines()]
    assert recs and all({"stage", "elapsed_s"} <= set(r) for r in recs)
    assert [r["elapsed_s"] for r in recs] == sorted(r["elapsed_s"] for r in recs)
    assert any("5124 nodes" in r["stage"] for r in recs)
    assert any(ln.startswith("progress accuracy level") for ln in p.stderr.splitlines()), "the stderr line"


def test_quiet_silences_the_progress_line_but_keeps_the_file(tmp_path):
    out = tmp_path / "d"
    p = _cli("solve", "--lam", "0.1", "--accuracy", "0.05", "--quiet", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "progress" not in p.stderr
    recs = [json.loads(ln) for ln in (out / "progress.jsonl").read_text().splitlines()]
    assert any(r["stage"].startswith("accuracy level") and "eta_s" in r for r in recs)


def test_progress_reporter_line_and_file(tmp_path):
    import io
    from fem_slip import progress
    s = io.StringIO()
    rep = progress.Progress(tmp_path, stream=s)
    rep.report("task a", done=1, total=4)
    rep.report("task b", done=2, total=4, estimate=float("inf"))
    lines = s.getvalue().splitlines()
    assert lines[0].startswith("progress task a [1/4]: 0:00 elapsed, ETA") and len(lines) == 2
    recs = [json.loads(ln) for ln in (tmp_path / "progress.jsonl").read_text().splitlines()]
    assert recs[1]["stage"] == "task b" and recs[1]["estimate"] is None and recs[1]["total"] == 4


def test_memory_error_anywhere_is_a_clean_ending(tmp_path):
    code = ("import sys, fem_slip.driver as d\n"
            "def boom(*a, **k): raise MemoryError('Unable to allocate 5.2 GiB')\n"
            "d.solve = boom\n"
            "from fem_slip.cli import main\n"
            "sys.exit(main(['solve', '--lam', '0.1', '--preset', 'coarse']))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 3 and "Traceback" not in p.stderr, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "memory_limit" in lines[0] and "5.2 GiB" in lines[0]


def test_a_dense_map_that_cannot_fit_is_refused_before_any_work():
    from fem_slip import FilmGrid, limits
    need = limits.dense_map_gb(FilmGrid.preset("default").size, "bem")
    assert need > limits.dense_map_gb(FilmGrid.preset("default").size, "fem")
    p = _cli("solve", "--lam", "0.1", "--kappa", "1e-3", "--preset", "default", "--darcy", "bem",
             "--max-memory", f"{0.9 * need:.4f}")
    line = _one_line_refusal(p, "dense pore-flow map", f"{need:.2f} GB", "--max-memory", "bem")
    assert "state    " not in p.stdout, line
    _one_line_refusal(_cli("solve", "--lam", "0.1", "--max-memory", "0"), "--max-memory", "0 < GB")


def test_max_time_bounds_stick_point(tmp_path):
    p = _cli("stick-point", "--kappa", "2.07e-3", "--levels", "coarse", "--max-time", "0.01", "--quiet",
             "--out", str(tmp_path / "o"))
    assert p.returncode == 3, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "time_limit" in lines[0] and "--max-time" in lines[0], p.stderr
