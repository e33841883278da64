"""Honest outputs of solve, compare-bem and cache: an output directory holds
only what its last run wrote, every option acts or is refused before any work,
messages name the options as typed, file problems are one line."""
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import fem_slip
from fem_slip import State
from fem_slip.params import ParameterError


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "fem_slip", *args], capture_output=True, text=True, env=env)


def _one_line_refusal(p, *words):
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stdout + p.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert "state    " not in p.stdout, "refused before solving"
    return lines[0]


# -- 3: no stale files ------------------------------------------------------------------
def test_set_aside_moves_only_the_named_files_and_keeps_one_earlier_run(tmp_path):
    from fem_slip.storage import set_aside
    assert set_aside(tmp_path / "missing", ["result.json"]) is None
    (tmp_path / "result.json").write_text("old")
    (tmp_path / "last_converged").mkdir()
    (tmp_path / "last_converged" / "result.json").write_text("old lc")
    (tmp_path / "notes.txt").write_text("the user's")
    note = set_aside(tmp_path, ["result.json", "last_converged", "pore.vtu"])
    assert "result.json" in note and "last_converged" in note and "pore.vtu" not in note
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "previous"]
    assert (tmp_path / "previous" / "last_converged" / "result.json").read_text() == "old lc"
    (tmp_path / "pore.vtu").write_text("newer")
    set_aside(tmp_path, ["result.json", "last_converged", "pore.vtu"])
    assert sorted(p.name for p in (tmp_path / "previous").iterdir()) == ["pore.vtu"], "one earlier run only"
    assert set_aside(tmp_path, ["result.json"]) is None


def test_solve_leaves_no_file_of_an_earlier_run(tmp_path):
    """An impermeable solve into a permeable run's directory: the old pore
    files and pictures move to previous/, said in one line."""
    out = tmp_path / "d"
    out.mkdir()
    for name in ("result.json", "pore.vtu", "pore.png", "surface.png", "last_converged"):
        (out / name).write_text("earlier run")
    p = _cli("solve", "--lam", "0.1", "--preset", "coarse", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert sorted(x.name for x in out.iterdir()) == ["fields.npz", "previous", "result.json"]
    assert json.loads((out / "result.json").read_text())["params"]["lam"] == 0.1
    moved = [ln for ln in p.stdout.splitlines() if ln.startswith("moved")]
    assert len(moved) == 1 and "pore.vtu" in moved[0] and "previous" in moved[0], p.stdout
    assert (out / "previous" / "pore.png").read_text() == "earlier run"


def test_a_run_without_a_result_leaves_no_result_json(tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "result.json").write_text(json.dumps({"params": {"lam": 0.01}}))
    p = _cli("solve", "--lam", "0.1", "--preset", "coarse", "--max-iterations", "1", "--out", str(out))
    assert p.returncode == 3, p.stdout + p.stderr
    assert not (out / "result.json").exists() and (out / "previous" / "result.json").exists()


# -- 5, 6, 9: every option acts or is refused, in the user's terms ------------------------
@pytest.mark.parametrize("args, words", [
    (["--solver", "newton", "--picard-omega", "0.2"], ["--picard-omega", "--solver picard"]),
    (["--picard-rule", "published"], ["--picard-rule", "--solver picard"]),
    (["--kappa", "2e-4", "--darcy", "bem", "--degree", "2"], ["--degree", "--darcy fem"]),
    (["--kappa", "2e-4", "--darcy", "bem", "--geometry", "sphere"], ["--geometry", "--darcy fem"]),
    (["--kappa", "2e-4", "--geometry", "sphere", "--far-bc", "robin"], ["--far-bc", "--geometry sphere"]),
    (["--darcy", "bem"], ["--darcy", "--kappa > 0"]),
    (["--degree", "2"], ["--degree", "--kappa > 0"]),
    (["--Lr", "0.2"], ["--Lr", "--Cr > 0"]),
    (["--solver", "picard", "--picard-rule", "published", "--tol", "1e-6"], ["--tol", "--picard-rule"]),
    (["--out", ""], ["--out", "empty"]),
    (["--vtk"], ["--vtk", "--out"]), (["--png"], ["--png", "--out"]), (["--xdmf"], ["--xdmf", "--out"]),
    (["--accuracy", "0.01", "--preset", "fine"], ["--accuracy", "--preset"]),
    (["--accuracy", "0.01", "--solver", "picard"], ["--accuracy", "--solver newton"]),
    (["--kappa", "2e-4", "--accuracy", "0.01", "--darcy", "bem"], ["--darcy", "--accuracy"]),
    (["--kappa", "2e-4", "--accuracy", "0.01", "--degree", "2"], ["--degree", "--darcy fem", "default"]),
    (["--kappa", "2e-4", "--darcy", "halfspace", "--geometry", "sphere"], ["--geometry", "--darcy fem"]),
    (["--kappa", "2e-4", "--preset", "xfine"], ["--preset 'xfine'", "kappa > 0", "GB"]),
    (["--kappa", "2e-4", "--preset", "weak", "--lam", "0.01"], ["--preset 'weak'", "kappa > 0"]),
    (["--R-over-h0", "0.5"], ["--R-over-h0 0.5", "1 < --R-over-h0"]),
    (["--max-time", "-1"], ["--max-time -1"]),
    (["--solver", "picard", "--picard-omega", "2"], ["--picard-omega 2"]),
    (["--preset", "corse"], ["--preset 'corse'", "auto"]),
])
def test_solve_refuses_options_that_would_not_act(args, words):
    t0 = time.perf_counter()
    argv = ["solve", "--lam", "0.1", *args] if "--lam" not in args else ["solve", *args]
    line = _one_line_refusal(_cli(*argv), *words)
    for python_name in ("R_over_h0", "max_time", "picard_omega", "accuracy=", "(or None)"):
        assert python_name not in line, line
    assert time.perf_counter() - t0 < 20


def test_picard_respects_max_iterations():
    p = _cli("solve", "--lam", "0.1", "--preset", "coarse", "--solver", "picard", "--max-iterations", "5")
    assert p.returncode == 3 and "max_iterations" in p.stdout and "iterations=5 (picard)" in p.stdout, p.stdout
    assert "--max-iterations" in p.stderr


def test_changed_defaults_are_said_before_the_solve():
    from fem_slip import cli, driver
    from fem_slip.model.grid import FilmGrid

    def notes(*argv):
        args = cli._parser().parse_args(["solve", *argv])
        args._given = cli._given_dests(["solve", *argv])
        state = cli._state(args)
        return cli._notes(args, state, driver.resolve_grid(args.preset, state))
    assert notes("--lam", "0.1") == [] and notes("--lam", "0.1", "--kappa", "2e-4") == []
    sphere = notes("--lam", "0.1", "--kappa", "2e-4", "--geometry", "sphere")
    assert len(sphere) == 1 and "dirichlet" in sphere[0]
    assert notes("--lam", "0.1", "--kappa", "2e-4", "--geometry", "sphere", "--far-bc", "dirichlet") == []
    auto = notes("--lam", "1e-3")                     # the default auto: refined, and said so
    assert len(auto) == 1 and "--preset auto" in auto[0] and FilmGrid.auto(State(lam=1e-3)).name in auto[0]
    below = notes("--lam", "1e-3", "--preset", "default")      # measured: 32 s to end under_resolved
    assert len(below) == 1 and "under_resolved" in below[0] and "--preset auto" in below[0]
    assert notes("--lam", "1e-3", "--Cr", "1", "--preset", "default") == []


def test_help_shows_the_preset_default_and_auto():
    h = _cli("solve", "-h").stdout
    assert "(default: auto)" in " ".join(h.split())
    assert "0 < kappa <= 1" in " ".join(_cli("compare-bem", "-h").stdout.split())


def test_cli_terms_translate_python_names_only_as_names():
    from fem_slip.cli import _cli_terms
    assert _cli_terms("max_time=0.0 is out of range; valid range: max_time > 0 seconds (or None)") == \
        "--max-time 0.0 is out of range; valid range: --max-time > 0 seconds"
    assert _cli_terms("accuracy= needs solver='newton'") == "--accuracy needs --solver 'newton'"
    assert _cli_terms("grid auto(n=40): H_min lam") == "grid auto(n=40): H_min lam"


# -- 11: Python errors stay ParameterError with Python names --------------------------------
def test_python_unknown_preset_is_a_parameter_error_listing_auto():
    with pytest.raises(ParameterError, match=r"preset='corse'.*auto"):
        fem_slip.solve(State(lam=0.1), "corse")
    with pytest.raises(ParameterError, match="kappa > 0"):
        fem_slip.solve(State(lam=0.1, kappa=2e-4), "xfine")


# -- 10: file problems in one line ------------------------------------------------------------
def test_file_problems_are_one_line(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    _one_line_refusal(_cli("solve", "--lam", "0.1", "--out", str(afile)), "--out", "is a file")
    env = {**os.environ, "FEM_SLIP_CACHE": str(afile)}
    for argv in (["cache", "info"], ["solve", "--lam", "0.1"]):
        _one_line_refusal(_cli(*argv, env=env), "FEM_SLIP_CACHE", "is a file")
    line = _one_line_refusal(_cli("sweep", "--batch", str(tmp_path / "none.txt"), "--out", str(tmp_path / "s")),
                             "none.txt", "No such file")
    assert "Errno" not in line


def test_compare_bem_refuses_a_reference_it_cannot_use_before_solving(tmp_path):
    one = tmp_path / "one.csv"
    one.write_text("X,Y,P\n0,0,1\n")
    base = ["compare-bem", "--lam", "0.1", "--kappa", "2.07e-4", "--preset", "coarse", "--bem-file"]
    line = _one_line_refusal(_cli(*base, str(one)), "cannot be triangulated")
    assert "QH6214" in line                           # Qhull's reason, in the same line
    inner = tmp_path / "inner.csv"
    x = np.linspace(-1, 1, 5)
    XX, YY = np.meshgrid(x, x, indexing="ij")
    np.savetxt(inner, np.column_stack([XX.ravel(), YY.ravel(), 0 * XX.ravel()]), delimiter=",",
               header="X,Y,P", comments="")
    _one_line_refusal(_cli(*base, str(inner)), "must cover the film domain")


# -- 13: compare-bem explains itself -------------------------------------------------------------
def test_compare_bem_labels_engines_writes_out_and_a_valid_table(tmp_path):
    import re
    out = tmp_path / "cmp"
    out.mkdir()
    (out / "comparison.json").write_text("{}")                  # an earlier run's
    p = _cli("compare-bem", "--lam", "0.3", "--kappa", "2.07e-4", "--preset", "coarse", "--out", str(out))
    assert p.returncode == 0, p.stderr
    engines = [ln for ln in p.stdout.splitlines() if ln.startswith("engine")]
    assert len(engines) == 2 and "FEM" in engines[0] and "BEM" in engines[1], p.stdout
    table = [ln for ln in p.stdout.splitlines() if ln.startswith("|")]
    assert len(table) == 10
    for ln in table:
        assert len(re.split(r"(?<!\\)\|", ln)) == 6, f"not 4 cells: {ln}"
    doc = json.loads((out / "comparison.json").read_text())
    assert [r["quantity"] for r in doc["rows"]][:4] == ["H_min", "F_D", "F_L", "Q"]
    for engine in ("fem", "bem"):
        d = json.loads((out / engine / "result.json").read_text())
        assert d["converged"] and d["darcy"]["engine"] == engine
    fem = json.loads((out / "fem" / "result.json").read_text())
    assert doc["rows"][0]["fem"] == fem["H_min"]
    assert (out / "previous" / "comparison.json").read_text() == "{}"


# -- what a review as a new user found next ------------------------------------------
def test_previous_says_when_it_replaces_an_older_run(tmp_path):
    from fem_slip.storage import set_aside
    (tmp_path / "result.json").write_text("run 1")
    assert "replacing" not in set_aside(tmp_path, ("result.json",))
    (tmp_path / "result.json").write_text("run 2")
    assert "(replacing the older run kept there)" in set_aside(tmp_path, ("result.json",))
    assert (tmp_path / "previous" / "result.json").read_text() == "run 2"


def test_another_commands_files_move_aside(tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    for f in ("sweep.csv", "sweep.json", "state-3.npz", "stick.json"):
        (out / f).write_text("an earlier sweep and stick-point")
    p = _cli("solve", "--lam", "0.1", "--preset", "coarse", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in out.iterdir() if f.is_file()) == ["fields.npz", "result.json"]
    assert "moved" in p.stdout and (out / "previous" / "sweep.json").exists(), p.stdout
    # and a sweep into a solve's directory moves the solve's files
    p = _cli("sweep", "--kappa", "0", "--Cr", "1", "--lam-max", "0.2", "--lam-min", "0.1", "--n", "2",
             "--preset", "coarse", "--no-progress", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert not (out / "result.json").exists() and (out / "previous" / "result.json").exists(), p.stdout


def test_cache_clear_removes_only_fem_slips_entries(tmp_path):
    env = {**os.environ, "FEM_SLIP_CACHE": str(tmp_path)}
    (tmp_path / "thesis.tex").write_text("not a cache entry")
    (tmp_path / "dtn-0123.npz").write_bytes(b"x")
    info = _cli("cache", "info", env=env).stdout
    assert "left alone by cache clear): 1 files" in info and "set FEM_SLIP_CACHE" not in info, info
    assert "removed 1 files" in _cli("cache", "clear", env=env).stdout
    assert [p.name for p in tmp_path.iterdir()] == ["thesis.tex"]


def test_the_cache_stays_under_its_bound_least_recently_used_first(tmp_path):
    from fem_slip.storage import CACHE_GRACE_S, DiskStore, prune_cache
    now = time.time()
    old = now - 2 * CACHE_GRACE_S
    sizes = {"halfspace-a.msh": 400, "dtn-b.npz": 300, "sphere-c.msh": 200, "dtn-d.npz": 100}
    for k, (name, size) in enumerate(sizes.items()):      # a the least recently used, d the most
        (tmp_path / name).write_bytes(b"x" * size)
        os.utime(tmp_path / name, (old + k, old + k))
    (tmp_path / "thesis.tex").write_bytes(b"x" * 5000)    # not fem_slip's: never counted or removed
    (tmp_path / "halfspace-e.1234.tmp.msh").write_bytes(b"x" * 5000)   # being written: kept
    (tmp_path / "dtn-f.npz1234.tmp").write_bytes(b"x")                  # a killed run's, two days old: removed
    os.utime(tmp_path / "dtn-f.npz1234.tmp", (now - 2 * 86400, now - 2 * 86400))
    assert prune_cache(tmp_path, limit=1000, now=now) == [tmp_path / "dtn-f.npz1234.tmp"], \
        "1000 bytes of entries fit a 1000-byte bound; only the killed run's temporary goes"
    removed = prune_cache(tmp_path, limit=350, keep=[tmp_path / "halfspace-a.msh"], now=now)
    # a is the caller's (kept): b, c and d go, oldest first; only a stays over the bound
    assert [p.name for p in removed] == ["dtn-b.npz", "sphere-c.msh", "dtn-d.npz"], removed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["halfspace-a.msh", "halfspace-e.1234.tmp.msh",
                                                           "thesis.tex"]
    os.utime(tmp_path / "halfspace-a.msh", (now - 10, now - 10))
    assert prune_cache(tmp_path, limit=1, now=now) == [], "an entry used within the grace time stays"
    # a store prunes after writing and marks what it reads as used
    store = DiskStore(tmp_path, prefix="dtn")
    first = store.put("k1", a=np.zeros(10))
    os.utime(first, (old, old))
    assert store.get("k1") is not None and os.stat(first).st_mtime > now - 60, "read: used now"


@pytest.mark.parametrize("value", ["abc", "-1", "0", "nan"])
def test_a_cache_bound_that_is_no_size_is_refused(tmp_path, value):
    env = {**os.environ, "FEM_SLIP_CACHE": str(tmp_path), "FEM_SLIP_CACHE_MAX_GB": value}
    _one_line_refusal(_cli("solve", "--lam", "0.1", "--preset", "coarse", env=env), "FEM_SLIP_CACHE_MAX_GB",
                      "number > 0")
    assert "bound: 2.5 GB (FEM_SLIP_CACHE_MAX_GB" in _cli("cache", "info", env={**env, "FEM_SLIP_CACHE_MAX_GB": "2.5"}).stdout
    info = _cli("cache", "info", env=env)           # cache info names a bad bound; clear needs none
    assert info.returncode == 0 and "bound: none (FEM_SLIP_CACHE_MAX_GB" in info.stdout, info.stdout + info.stderr
    assert _cli("cache", "clear", env=env).returncode == 0
    # a library run keeps its result: the store writes and skips the pruning, with a warning
    from fem_slip.storage import DiskStore
    os.environ["FEM_SLIP_CACHE_MAX_GB"] = value
    try:
        assert DiskStore(tmp_path, prefix="dtn").put("k", a=np.zeros(3)).exists()
    finally:
        del os.environ["FEM_SLIP_CACHE_MAX_GB"]


def test_a_cache_that_cannot_be_created_is_named(tmp_path):
    (tmp_path / "f").write_text("a file")
    env = {**os.environ, "FEM_SLIP_CACHE": str(tmp_path / "f" / "cache")}
    _one_line_refusal(_cli("solve", "--lam", "0.1", "--preset", "coarse", env=env), "FEM_SLIP_CACHE")


@pytest.mark.parametrize("name, text, words", [
    ("bad.vtu", "garbage", ("meshio cannot read it",)),
    ("ragged.csv", "X,Y,P\n0,0,1\n1,1\n0.5,0.2,1\n", ("Line #3",)),
    ("junk.npz", "junk", ("junk.npz", "not a fields.npz")),
])
def test_unreadable_references_are_one_line(tmp_path, name, text, words):
    (tmp_path / name).write_text(text)
    _one_line_refusal(_cli("compare-bem", "--lam", "0.3", "--kappa", "2.07e-4", "--preset", "coarse",
                           "--bem-file", str(tmp_path / name)), *words)


def test_a_reference_inside_what_out_replaces_is_refused(tmp_path):
    (tmp_path / "bem").mkdir()
    (tmp_path / "bem" / "fields.npz").write_text("x")
    _one_line_refusal(_cli("compare-bem", "--lam", "0.3", "--kappa", "2.07e-4", "--preset", "coarse",
                           "--bem-file", str(tmp_path / "bem" / "fields.npz"), "--out", str(tmp_path)),
                      "--bem-file", "--out")


@pytest.mark.parametrize("argv, words", [
    (["sweep", "--kappa", "0", "--Cr", "0", "--Lr", "0.2", "--lam-max", "1", "--lam-min", "0.1", "--n", "3"],
     ("--Lr", "--Cr > 0")),
    (["stick-point", "--kappa", "1e-3", "--Lr", "0.2"], ("--Lr", "--Cr > 0")),
    (["stick-point", "--kappa", "1e-3", "--lam-min", "0"], ("--lam-min 0",)),
    # a permeable particle on a grid whose dense map does not fit: before the first state or level
    (["sweep", "--kappa", "1e-3", "--Cr", "0", "--preset", "xfine", "--lam-max", "1", "--lam-min", "0.1",
      "--n", "3"], ("--preset 'xfine'", "impermeable particles only")),
    (["stick-point", "--kappa", "1e-3", "--levels", "coarse,xfine"], ("--levels 'xfine'",)),
    (["critical", "--kappa", "1e-3", "--preset", "xfine"], ("--preset 'xfine'",)),
    # critical has no impermeable case: the range of --kappa, not the pore option that follows it
    (["critical", "--kappa", "0", "--darcy", "fem"], ("--kappa 0.0", "0 < kappa <= 1")),
])
def test_options_that_would_not_act_in_the_workflows(tmp_path, argv, words):
    _one_line_refusal(_cli(*argv, "--out", str(tmp_path / "o")), *words)


def test_batch_lines_with_extra_columns_are_refused(tmp_path):
    (tmp_path / "pairs.txt").write_text("0, 1, 3\n")
    _one_line_refusal(_cli("sweep", "--batch", str(tmp_path / "pairs.txt"), "--lam-max", "1", "--lam-min",
                           "0.1", "--n", "3", "--out", str(tmp_path / "o")), "line 1", "kappa, Cr")


@pytest.mark.parametrize("command", [
    ["sweep", "--lam-max", "1", "--lam-min", "0.1", "--n", "3", "--batch"],
    ["solve", "--lam", "0.1", "--si"],
])
def test_an_input_file_that_is_not_text_is_refused(tmp_path, command):
    """Bytes that are not UTF-8 in a --batch or --si file: one line naming the file, exit 2."""
    bad = tmp_path / "input.txt"
    bad.write_bytes(b"\xff\xfe kappa = 1\n")
    _one_line_refusal(_cli(*command, str(bad), "--out", str(tmp_path / "o")), str(bad))


def test_a_sweep_without_a_converged_state_has_no_answer(tmp_path):
    p = _cli("sweep", "--kappa", "2.07e-3", "--Cr", "0", "--lam-max", "0.1", "--lam-min", "0.05", "--n", "3",
             "--preset", "coarse", "--darcy", "bem", "--no-progress", "--out", str(tmp_path / "o"))
    assert p.returncode == 3 and "raise it" in p.stderr, p.stdout + p.stderr
