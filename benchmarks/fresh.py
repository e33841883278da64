"""A fem-slip command in a fresh process, as a user runs it: its own rusage (wall and CPU time,
peak memory) from ``os.wait4``, default threads, optionally its own empty FEM_SLIP_CACHE (cold
cap meshes and maps). Importable by the scripts beside this one as ``from fresh import run_fresh``."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Fresh", "cli_command", "run_fresh"]


@dataclass
class Fresh:
    exit: int
    wall_s: float
    cpu_s: float
    peak_gb: float
    load_before: float
    load_after: float


def cli_command(*args: str) -> list[str]:
    """The installed ``fem-slip`` beside this interpreter, else ``python -m fem_slip``."""
    cli = Path(sys.executable).with_name("fem-slip")
    return ([str(cli)] if cli.exists() else [sys.executable, "-m", "fem_slip"]) + list(args)


def run_fresh(cmd: list[str], log: Path, cache: Path | None = None) -> Fresh:
    """Run `cmd` (output to `log`); `cache`: FEM_SLIP_CACHE of the run (None: the user's). The
    peak counts this process's resident pages at the fork (Linux carries them over the exec): call
    it from a small process."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    if cache is not None:
        env["FEM_SLIP_CACHE"] = str(cache)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)
        try:
            _, status, ru = os.wait4(proc.pid, 0)        # the child's own rusage
        except BaseException:
            proc.kill()
            proc.wait()
            raise
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    return Fresh(proc.returncode, wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 2**20, load0, os.getloadavg()[0])
