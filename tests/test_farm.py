"""fem_slip.farm, the engine of every concurrent workflow: results in item order
from spawned workers with one BLAS thread and their share of the limits, no
nested pools, failures re-raised; and the workflows on it (sweep --batch --jobs,
critical's speculative bisection) against their serial runs."""
import csv
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from fem_slip import farm, limits


def probe(x):
    """A task: what the worker sees (module level: the spawned workers import it)."""
    import numpy  # noqa: F401  (BLAS loaded in the worker, with the environment it inherited)
    return x * x, os.getpid(), os.environ.get("OPENBLAS_NUM_THREADS"), limits.current()[0], farm.workers(4)


def probe_together(item):
    """`probe` once two workers are running (each task waits until two worker pids have checked
    in under `directory`): with two workers each takes a task, however the load delays them."""
    x, directory = item
    open(os.path.join(directory, str(os.getpid())), "w").close()
    t0 = time.monotonic()
    while len(os.listdir(directory)) < 2 and time.monotonic() - t0 < 120:
        time.sleep(0.02)
    return probe(x)


def over_memory(x):
    raise limits.MemoryLimit(f"task {x}", 9.0, 1.0)


def test_two_workers_return_the_results_in_item_order(tmp_path):
    limits.configure(4.0, None)
    try:
        out = farm.map(probe_together, [(x, str(tmp_path)) for x in range(6)], jobs=2)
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
    with pytest.raises(limits.MemoryLimit, match="task [01] would need 9.00 GB"):   # whichever ends first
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


def _serial_bracket_reference(slips, estimate, bisections):
    """The serial bracket written out: each end widened up to three times, then bisected."""
    lo, hi = estimate / 2.0, estimate * 2.0
    for _ in range(3):
        if not slips(lo):
            break
        lo /= 2.0
    for _ in range(3):
        if slips(hi):
            break
        hi *= 2.0
    for _ in range(bisections):
        mid = float(np.sqrt(lo * hi))
        lo, hi = (lo, mid) if slips(mid) else (mid, hi)
    return lo, hi


def test_speculative_rounds_follow_the_serial_bracket():
    """For C_r* anywhere from far below to far above the estimate (every widening, a midpoint
    on a widened end) and J = 1…8 points a round: the serial bracket's ends and its steps, in
    order and nothing else recorded; at most J new points a round, J = 3 two steps a round."""
    from fem_slip.workflows.critical import _bracket
    for star in np.exp(np.linspace(np.log(1e-2), np.log(1e2), 101)):
        for bisections in (0, 3):
            serial = []
            ends = _serial_bracket_reference(lambda c: serial.append(c) or c > star, 1.0, bisections)
            for J in range(1, 9):
                steps, rounds = [], []

                def run(crs):
                    rounds.append(crs)
                    return [c > star for c in crs]
                assert _bracket(run, bool, lambda c, s: steps.append(c), 1.0, bisections, J) == ends
                assert steps == serial, (star, bisections, J)
                assert all(0 < len(r) <= J and len(set(r)) == len(r) for r in rounds)
                if J == 3:           # two steps a round at least (a step already evaluated is free)
                    assert len(rounds) <= (len(serial) + 1) // 2, (star, bisections, rounds)


CHEAP_CRITICAL = """
import sys
from fem_slip.workflows.critical import CriticalSpec, critical_repulsion
spec = CriticalSpec.of(2.07e-3, ladder=(0.5, 1.0, 2.0), bisections=2, check_sweeps=False, preset="coarse",
                       darcy="bem", lam_min=1e-2, n=8)
critical_repulsion(spec, sys.argv[1], log=lambda *a: None, jobs=int(sys.argv[2]))
"""


def test_critical_gives_the_serial_json_for_any_jobs_and_under_mpi(tmp_path):
    """C_r* of a cheap case with --jobs 1, 2, 3 and on two MPI ranks, every run with one BLAS
    thread (thread counts change the round-off): critical.json byte for byte, the serial
    bisection's."""
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("mpirun not installed")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1")
    script = [sys.executable, "-c", CHEAP_CRITICAL]
    runs = {jobs: script + [str(tmp_path / jobs), jobs] for jobs in ("1", "2", "3")}
    runs["mpi"] = [mpirun, "-n", "2"] + script + [str(tmp_path / "mpi"), "1"]      # under mpirun: the ranks
    for name, argv in runs.items():
        p = subprocess.run(argv, capture_output=True, text=True, env=env)
        assert p.returncode == 0, (name, p.stdout + p.stderr)
    serial = (tmp_path / "1" / "critical.json").read_text()
    for name in ("2", "3", "mpi"):
        assert (tmp_path / name / "critical.json").read_text() == serial, name
    curve = json.loads(serial)["branches"]["curve"]
    assert {c["status"] == "slips" for c in curve} == {True, False}, curve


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


def test_a_singleton_gets_ob1_and_children_inherit_the_users_environment():
    """fem.backend's MPI_Init: a process no launcher started gets Open MPI's ob1 (UCX's device
    probe costs 0.2 s of every command); a user's choice, or a launcher's rank, keeps MPI's own;
    the environment children inherit is the one the process started with."""
    from fem_slip.fem.backend import mpi_init_environment
    assert mpi_init_environment({"PATH": "/bin"}) == {"OMPI_MCA_pml": "ob1"}
    assert mpi_init_environment({"OMPI_MCA_pml": "ucx"}) == {}
    for launcher in ("OMPI_COMM_WORLD_SIZE", "PMIX_RANK", "PMI_RANK"):
        assert mpi_init_environment({launcher: "2"}) == {}, launcher
    code = ("import os, json\n"
            "import fem_slip.fem.backend as fx\n"
            "print(json.dumps([os.environ.get('OMPI_MCA_pml'), fx.MPI.COMM_WORLD.size]))\n")
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("OMPI_", "PMIX_", "PMI_"))}
    for env in ({}, {"OMPI_MCA_pml": "ob1"}):
        p = subprocess.run([sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        after, size = json.loads(p.stdout.splitlines()[-1])
        assert size == 1 and after == env.get("OMPI_MCA_pml"), (env, after, size)
