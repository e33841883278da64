"""benchmarks/validate.py: its tasks computed concurrently (two spawned workers)
give the outputs of the serial run byte for byte, timings apart. The tasks are
fakes (module level here, so the workers import them): cheap, deterministic
numbers in the shape of the real ones, finishing in a shuffled order."""
import json
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"
sys.path.insert(0, str(BENCH))
import validate  # noqa: E402  (benchmarks/validate.py)

LAM = np.geomspace(2.0, 1e-3, 16)


def _rng(name):
    """Numbers that depend on the task alone, and a short sleep that shuffles the finishing order."""
    seed = zlib.crc32(name.encode())
    time.sleep((seed % 7) * 0.02)
    return np.random.default_rng(seed)


def _task(name, make):
    return validate.cached(name, lambda: make(_rng(name)))


def fake_swept(kappa, Cr, preset, short=False):
    def make(r):
        sticks = kappa > 0 and Cr < 0.6
        lam = LAM[:9] if sticks else (np.geomspace(0.1, 1e-3, 6) if short else LAM)
        h = 0.3 * lam ** 0.55 * (1 + 0.01 * r.random(lam.size)) + 0.1 * np.log1p(Cr)
        H_r = 0.16 + 0.1 * np.log(Cr) + 1e-4 * r.random() if Cr > 0 else None
        return {"status": "stick" if sticks else "complete", "lam_last_converged": float(lam[-1]),
                "fits": {} if H_r is None else {"plateau": {"params": {"H_r": H_r}, "errors": {"H_r": 1e-4}}},
                "lam": lam.tolist(), "H_min": h.tolist(), "F_D": (2 + 0.1 * np.log(lam) + 0.001 * Cr).tolist(),
                "F_L": (0.5 / (1 + 10 * Cr) * lam ** 0.1).tolist(), "Q": (0.01 * kappa * lam).tolist()}
    return _task(f"fake_sweep_{kappa:g}_{Cr:g}_{preset}_{short}", make)


def fake_accurate_state(kappa, Cr, lam, accuracy=0.01):
    def make(r):
        X = np.linspace(-3, 3, 41)
        w = 1.0 / (1 + Cr)
        return {"converged": True, "reached": True, "H_min": 0.1 * lam ** 0.5 + r.random() * 1e-3,
                "F_D": 2 - 0.01 * Cr, "F_L": 0.5 / (1 + 100 * Cr), "Q": 0.03 * w,
                "error": {"H_min": 0.004, "F_D": 0.001, "F_L": 0.002, "Q": 0.001}, "mesh": {"nodes": 1000},
                "X": X.tolist(), "V_Y0": (w * np.tanh(X)).tolist(), "H_Y0": (1 + X ** 2 / 2).tolist()}
    return _task(f"fake_state_{kappa:g}_{Cr:g}_{lam:g}_{accuracy:g}", make)


def fake_deflection_split(kappa, Cr, lam, preset="default"):
    def make(r):
        X = np.linspace(-3, 3, 41)
        return {"converged": True, "X": X.tolist(), "U_hyd": (0.1 * X + r.random()).tolist(),
                "U_rep": (-0.2 * X).tolist(), "P": np.exp(-X ** 2).tolist(), "H": (0.2 + X ** 2).tolist(),
                "H_min": 0.2}
    return _task(f"fake_split_{kappa:g}_{Cr:g}_{lam:g}", make)


def fake_sensitivity(kappa, Cr, lam):
    def make(r):
        row = lambda f: {"H_min": 0.1 * f, "Q": 0.01 * f, "F_D": 2.0 * f}
        return {"state": [kappa, Cr, lam], "rows": {
            "default BEM": row(1.01), "default FEM sphere": row(0.97 + 0.01 * r.random()),
            "BEM, domain L=2.25 (h = 0.0938)": row(1.02), "refined, half-space map (reference)": row(1.0)}}
    return _task(f"fake_sens_{kappa:g}_{Cr:g}_{lam:g}", make)


def fake_sticking(kappa):
    def make(r):
        ls = 0.036 * (kappa / 2.07e-4) ** 0.6 * (1 + 0.001 * r.random())
        pre = {lab: {"status": "contact", "lambda_s": ls * (1.1 + 0.1 * i), "H_at_lambda_s": 0.0, "beta": 1.0,
                     "beta_error": 0.01, "last4_fit": {"lambda_s": ls, "beta": 0.6 + 0.1 * i, "beta_error": 0.1}}
               for i, lab in enumerate(("coarse FEM P1", "default FEM P1", "coarse BEM", "default BEM"))}
        lam = ls * (1 + np.geomspace(1, 1e-3, 8))
        return {"status": "contact", "lambda_s": ls, "lambda_s_error": 1e-4, "beta": 1.0, "beta_error": 0.01,
                "H_at_lambda_s": 0.0, "accuracy_reached": True, "levels": [{"preset": "adaptive", "nodes": 999}],
                "branch": [{"lam": float(x), "H_min": float(0.5 * (x - ls))} for x in lam], "presets": pre}
    return _task(f"fake_stick_{kappa:g}", make)


def _fake_critical(name, kappa, refined):
    def make(r):
        c = 0.2 * (kappa / 2.07e-4) ** 0.05 + 0.001 * r.random()
        curve = [{"Cr": c * f, "lambda_s": 0.05 * (1 - f) if f < 1 else None,
                  "status": "contact" if f < 1 else "slips"} for f in (0.5, 0.8, 0.95, 1.05, 2.0)]
        d = {"published_route": 2 * c, "H_close": 0.08, "Cr_star": c, "Cr_star_error": 0.01 * c,
             "bracket": [0.95 * c, 1.05 * c], "curve": curve}
        return {**d, "Cr_star_lambda0": 1.01 * c} if refined else d
    return _task(name, make)


def fake_critical(kappa, preset):
    return _fake_critical(f"fake_critical_{kappa:g}_{preset}", kappa, False)


def fake_critical_refined(kappa):
    return _fake_critical(f"fake_critical_refined_{kappa:g}", kappa, True)


def fake_sticking_fem(kappa):
    def make(r):
        ls = 0.036 * (kappa / 2.07e-4) ** 0.6 * (1 + 0.003 * r.random())
        return {"status": "contact", "lambda_s": ls, "lambda_s_error": 0.002 * ls, "beta": 1.0,
                "accuracy_reached": True, "darcy": {"engine": "fem", "degree": 2}, "levels": 4}
    return _task(f"fake_stick_fem_{kappa:g}", make)


FAKES = {"swept": fake_swept, "accurate_state": fake_accurate_state, "deflection_split": fake_deflection_split,
         "sensitivity": fake_sensitivity, "sticking": fake_sticking, "critical": fake_critical,
         "critical_refined": fake_critical_refined, "sticking_fem": fake_sticking_fem}
TIMINGS = ("run_time_s", "wall_s", "from_scratch_s", "fem_stick_s", "jobs", "stamp")


def _untimed(x):
    """`x` without the task documents' own compute times (`_time_s`, in the sections that hold them)."""
    if isinstance(x, dict):
        return {k: _untimed(v) for k, v in x.items() if k != "_time_s"}
    return [_untimed(v) for v in x] if isinstance(x, list) else x


def _run(tmp, monkeypatch, jobs):
    """validate.main with --jobs `jobs` into tmp: (validation.json without its timings, the CSVs,
    validation.md without its run-time and stamp lines)."""
    for name, path in (("RUNS", "runs"), ("FIGS", "figs"), ("OUT_JSON", "validation.json"),
                       ("OUT_MD", "validation.md"), ("CRITICAL_RUNS", "critical_runs"),
                       ("FEM_STICK_RUNS", "fem_stick_runs")):
        monkeypatch.setattr(validate, name, tmp / path)
    validate.TASK_TIMES.clear()
    validate.main(["--quiet", "--jobs", str(jobs)])
    doc = json.loads((tmp / "validation.json").read_text())
    md = [ln for ln in (tmp / "validation.md").read_text().splitlines()
          if not ln.startswith(("*Run time:", "*Generated "))]       # the stamp's minute may differ
    return (_untimed({k: v for k, v in doc.items() if k not in TIMINGS}), doc,
            {p.name: p.read_bytes() for p in sorted((tmp / "figs").glob("*.csv"))}, md)


def test_two_workers_give_the_serial_outputs(tmp_path, monkeypatch):
    for name, fake in FAKES.items():
        monkeypatch.setattr(validate, name, fake)
    computed = []                 # tasks this process computed (the workers' own module is not spied on)
    real = validate.cached

    def spy(name, fn):
        if validate.DiskStore(validate.RUNS, prefix="task").get(name) is None:
            computed.append(name)
        return real(name, fn)
    monkeypatch.setattr(validate, "cached", spy)
    serial, s_doc, s_csv, s_md = _run(tmp_path / "serial", monkeypatch, 1)
    n_tasks, computed[:] = len(computed), []
    farmed, f_doc, f_csv, f_md = _run(tmp_path / "farm", monkeypatch, 2)
    assert n_tasks >= 60 and computed == []          # every task of the farmed run ran in a worker
    assert len(serial["claims"]) == len(validate.CLAIMS)
    assert json.dumps(farmed, sort_keys=True) == json.dumps(serial, sort_keys=True)
    assert len(s_csv) >= 6 and f_csv == s_csv
    assert f_md == s_md
    assert f_doc["jobs"] == 2 and s_doc["jobs"] == 1
    assert f_doc["from_scratch_s"] > 0 and f_doc["wall_s"] >= f_doc["run_time_s"] > 0


def test_claims_compute_only_their_tasks_in_the_workers(tmp_path, monkeypatch, capsys):
    """--claims 2a,9 with two workers: the 14 plateau sweeps and 3 deflection splits, all
    computed by the workers (the parent only reads them), nothing else."""
    for name, fake in FAKES.items():
        monkeypatch.setattr(validate, name, fake)
    monkeypatch.setattr(validate, "RUNS", tmp_path)
    validate.main(["--quiet", "--jobs", "2", "--claims", "2a,9"])
    names = sorted(str(np.load(p)["key"]) for p in tmp_path.glob("task-*.npz"))
    assert len(names) == 17 and sum(n.startswith("fake_split_") for n in names) == 3, names
    out = capsys.readouterr().out                       # this process's prints (the workers' go to the fd)
    assert "2a: " in out and "9: " in out and "  task " not in out      # it computed none


def test_the_claims_name_the_tasks_they_need():
    """Every claim has its task groups, every group is known (a new claim without them would
    be computed serially after the concurrent phase, silently)."""
    assert set(validate.CLAIM_GROUPS) == {c.id for c in validate.CLAIMS}
    assert {g for gs in validate.CLAIM_GROUPS.values() for g in gs} <= set(validate.TASK_GROUPS) | {"inflow"}


def test_a_bad_jobs_is_refused(capsys):
    with pytest.raises(SystemExit) as e:
        validate.main(["--jobs", "0"])
    assert e.value.code == 2 and "--jobs" in capsys.readouterr().err
