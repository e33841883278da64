"""Independent tasks over the machine: local worker processes, or the ranks of
an MPI run. One engine for the sweeps' batches, ``critical``'s bracket points
and ``make validate``'s tasks.

``map(fn, items, jobs)`` returns ``[fn(x) for x in items]`` in item order:

* under ``mpirun -n K`` (mpi4py's COMM_WORLD larger than one rank) item i runs
  on rank i mod K and every rank gets every result (an allgather: the ranks
  go on with the same data, and take the same decisions);
* otherwise with ``jobs`` > 1 in that many ``spawn``\\ ed processes (dolfinx
  and PETSc are not fork-safe once initialised, nor thread-safe), each with
  one BLAS/OpenMP thread (they would oversubscribe the cores; one thread
  also gives the round-off of ``OPENBLAS_NUM_THREADS=1``, the same in every
  worker), the memory limit shared between them and the time budget what is
  left of it;
* ``jobs`` = 1, or a call from inside a farm task: in this process, in order
  (the serial run, with this process's threads).

`fn` and the items must be picklable: a module-level function, plain data.
Inside ``with session(jobs):`` every ``map`` reuses one set of workers, and
with them what each worker has cached (compiled forms, pore-flow maps).

A failed task is raised in the caller once the tasks already running end
(no new one starts). Layer 0: mpi4py, the standard library, params, limits.
"""
from __future__ import annotations

__all__ = ["map", "session", "workers", "default_jobs", "world", "is_root"]

import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager

from . import limits
from .params import check_integer

# the thread pools of the numerical libraries, read once when they load (before a worker's first import)
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")
_in_task = False                          # a worker process, or an MPI rank inside a task: farms run serially
_session = None                           # (pool, workers) of the open ``session``


def world():
    """mpi4py's COMM_WORLD, or None without mpi4py."""
    try:
        from mpi4py import MPI
        return MPI.COMM_WORLD
    except ImportError:         # pragma: no cover - mpi4py ships with dolfinx
        return None


def _mpi():
    """COMM_WORLD when this is a farm of ranks (more than one, not inside a task), else None."""
    comm = world()
    return comm if comm is not None and comm.size > 1 and not _in_task else None


def is_root() -> bool:
    """Rank 0 of an MPI run, or a serial run: the process that writes shared results."""
    comm = world()
    return comm is None or comm.rank == 0


def default_jobs() -> int:
    """The local cores: os.cpu_count()."""
    return os.cpu_count() or 1


def workers(jobs: int | None = None) -> int:
    """How many tasks run at once: the ranks under MPI, 1 inside a farm task, else `jobs`
    (None: ``default_jobs()``; an integer >= 1, checked: ParameterError)."""
    if jobs is not None:
        check_integer("jobs", jobs, 1)
    comm = _mpi()
    if comm is not None:
        return comm.size
    if _in_task:
        return 1
    if _session is not None:
        return _session[1]
    return int(jobs) if jobs is not None else default_jobs()


def map(fn, items, jobs: int | None = None, done=None) -> list:  # noqa: A001  (the farm's map)
    """[fn(x) for x in items], concurrently over `jobs` processes or the MPI ranks (module
    docstring); in a ``session`` over its workers (`jobs` is then the session's). `done(i,
    result)`, if given, is called in this process as each of its results arrives."""
    items = list(items)
    done = done or (lambda i, r: None)
    comm = _mpi()
    if comm is not None:
        return _mpi_map(comm, fn, items, done)
    if _session is not None:
        return _collect(_session[0], fn, items, done)
    n = workers(jobs)
    if n <= 1 or not items:
        return [_call(fn, i, x, done) for i, x in enumerate(items)]
    # a single item too: every task of a concurrent run has the workers' one BLAS thread
    with _pool(min(n, len(items))) as pool:
        return _collect(pool, fn, items, done)


def _call(fn, i, x, done):
    r = fn(x)
    done(i, r)
    return r


@contextmanager
def session(jobs: int | None = None):
    """One set of `jobs` workers for every ``map`` inside (none when they would be one: serial)."""
    global _session
    n = workers(jobs)
    if n <= 1 or _session is not None or _mpi() is not None:
        yield n
        return
    with _pool(n) as pool:
        _session = (pool, n)
        try:
            yield n
        finally:
            _session = None


def _mpi_map(comm, fn, items, done):
    global _in_task
    mine = {}
    _in_task = True
    try:
        for i, x in enumerate(items):
            if i % comm.size == comm.rank:
                mine[i] = _call(fn, i, x, done)
    finally:
        _in_task = False
    out = {}
    for part in comm.allgather(mine):
        out.update(part)
    return [out[i] for i in range(len(items))]


@contextmanager
def _pool(n):
    mem, budget, left = limits.current()
    share = (None if mem is None else mem / n, budget, left)
    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    # the spawned interpreters inherit this environment: their libraries start with one thread
    os.environ.update({k: "1" for k in THREAD_VARS})
    try:
        with ProcessPoolExecutor(max_workers=n, mp_context=_spawn(), initializer=_start_worker,
                                 initargs=share) as pool:
            yield pool
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _start_worker(*limit_share):
    global _in_task
    _in_task = True
    limits.configure_share(*limit_share)


def _collect(pool, fn, items, done):
    futures = {pool.submit(fn, x): i for i, x in enumerate(items)}
    out = [None] * len(items)
    try:
        for f in as_completed(futures):
            i = futures[f]
            out[i] = f.result()
            done(i, out[i])
        return out
    except BaseException:
        for f in futures:        # the first failure ends the farm: nothing new starts
            f.cancel()
        raise


def _spawn():
    import multiprocessing
    return multiprocessing.get_context("spawn")
