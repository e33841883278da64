"""fem_slip.farm, the engine of every concurrent workflow: results in item order
from spawned workers with one BLAS thread and their share of the limits, no
nested pools, failures re-raised; and the workflows on it (sweep --batch --jobs,
critical's (J+1)-section) against their serial runs."""
import csv
import os
import subprocess
import sys

import pytest

from fem_slip import farm, limits


def probe(x):
    """A task: what the worker sees (module level: the spawned workers import it)."""
    import numpy  # noqa: F401  (BLAS loaded in the worker, with the environment it inherited)
    return x * x, os.getpid(), os.environ.get("OPENBLAS_NUM_THREADS"), limits.current()[0], farm.workers(4)


def over_memory(x):
    raise limits.MemoryLimit(f"task {x}", 9.0, 1.0)


def test_two_workers_return_the_results_in_item_order():
    limits.configure(4.0, None)
    try:
        out = farm.map(probe, range(6), jobs=2)
    finally:
        limits.configure(None, None)
    assert [r[0] for r in out] == [x * x for x in range(6)]
    pids = {r[1] for r in out}
    assert len(pids) == 2 and os.getpid() not in pids
    assert {r[2] for r in out} == {"1"} and {r[3] for r in out} == {2.0}      # one thread, half the memory
    assert {r[4] for r in out} == {1}                # a farm inside a task runs serially
    assert os.environ.get("OPENBLAS_NUM_THREADS") == (None if "OPENBLAS_NUM_THREADS" not in os.environ else
                                                      os.environ["OPENBLAS_NUM_THREADS"])
    serial = farm.map(probe, range(3), jobs=1)
    assert [r[1] for r in serial] == [os.getpid()] * 3


def test_a_session_reuses_its_workers():
    with farm.session(2) as n:
        a = {r[1] for r in farm.map(probe, range(4))}
        b = {r[1] for r in farm.map(probe, range(4))}
    assert n == 2 and len(a | b) <= 2 and os.getpid() not in a      # the second map started no new process


def test_a_workers_failure_is_raised_in_the_parent():
    with pytest.raises(limits.MemoryLimit, match="task 0 would need 9.00 GB"):
        farm.map(over_memory, range(2), jobs=2)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_a_bad_jobs_is_refused(bad):
    with pytest.raises(ValueError, match="jobs"):
        farm.workers(bad)


def _rows(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)]


def test_batch_with_two_jobs_gives_the_serial_rows(tmp_path):
    """sweep --batch --jobs 2 against --jobs 1, the serial run with one BLAS thread too (thread
    counts change the round-off): the same rows and batch.csv."""
    batch = tmp_path / "pairs.txt"
    batch.write_text("kappa, Cr\n0, 1\n2.07e-3, 0\n")
    args = ["sweep", "--batch", str(batch), "--lam-max", "1", "--lam-min", "0.05", "--n", "4",
            "--preset", "coarse", "--darcy", "bem", "--no-progress"]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    for jobs in ("1", "2"):
        p = subprocess.run([sys.executable, "-m", "fem_slip", *args, "--jobs", jobs, "--out", str(tmp_path / jobs)],
                           capture_output=True, text=True, env=env)
        assert p.returncode == 0, p.stdout + p.stderr
    for d in ("kappa=0_Cr=1", "kappa=0.00207_Cr=0"):
        assert _rows(tmp_path / "2" / d / "sweep.csv") == _rows(tmp_path / "1" / d / "sweep.csv"), d
    assert (tmp_path / "2" / "batch.csv").read_text() == (tmp_path / "1" / "batch.csv").read_text()


def test_critical_with_two_jobs_brackets_consistently_with_bisection(tmp_path):
    """C_r* of a cheap case by bisection (jobs 1) and by 3-section rounds (jobs 2): the same
    estimate; every C_r either evaluated sticks below every one that slips; each bracket
    sticks at its low end and slips at its high end, the two overlap, and the 3-section's is
    tighter (a round shrinks it 3×, not 2×, and the bracket is the tightest its points give)."""
    from fem_slip.workflows.critical import CriticalSpec, critical_repulsion
    spec = CriticalSpec.of(2.07e-3, ladder=(0.5, 1.0, 2.0), bisections=2, check_sweeps=False, preset="coarse",
                           darcy="bem", lam_min=1e-2, n=8)
    one = critical_repulsion(spec, tmp_path / "j1", log=lambda *a: None, jobs=1)
    two = critical_repulsion(spec, tmp_path / "j2", log=lambda *a: None, jobs=2)
    assert two["estimate"]["Cr_star"] == pytest.approx(one["estimate"]["Cr_star"], rel=1e-8)
    status = {}
    for r in (one, two):
        for c in r["branches"]["curve"]:
            status[c["Cr"]] = c["status"] == "slips"
    stick = [c for c, s in status.items() if not s]
    slip = [c for c, s in status.items() if s]
    assert stick and slip and max(stick) < min(slip), sorted(status.items())
    (a, b), (c, d) = [(r["branches"]["Cr_stick"], r["branches"]["Cr_slip"]) for r in (one, two)]
    for lo, hi in ((a, b), (c, d)):
        assert not status[lo] and status[hi] and lo < hi
    assert c < b and a < d
    assert d / c < b / a, ((a, b), (c, d))


@pytest.mark.parametrize("argv, words", [
    (["sweep", "--kappa", "0", "--Cr", "1", "--lam-max", "1", "--lam-min", "0.1", "--n", "3", "--jobs", "2"],
     ("--jobs", "with --batch")),
    (["critical", "--kappa", "1e-3", "--jobs", "0"], ("--jobs 0", "integer >= 1")),
])
def test_a_jobs_that_would_not_act_or_is_out_of_range_is_refused(tmp_path, argv, words):
    p = subprocess.run([sys.executable, "-m", "fem_slip", *argv, "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and all(w in lines[0] for w in words), p.stderr
    assert not (tmp_path / "o").exists()         # refused before any work
