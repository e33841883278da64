"""Memory and time limits of a run, and the memory model that projects a
refined level or a dense pore-flow map before it is built.

Layer 0. The command line ``configure``\\ s a limit (``--max-memory``, default:
the memory available at start minus a margin; ``--max-time`` on the
workflows). Before they allocate, the quadtree levels call ``check_level``
(``MemoryLimit``, a MemoryError) and the driver projects a preset's dense map
(``dense_map_gb``: refused before any work); the long loops call
``check_time`` (``TimeLimit``). Unconfigured (the Python API's default),
nothing is checked.

The model, an upper envelope of the peak resident memory of ``solve`` runs
(docs/performance.md, "Memory"): a quadtree level of N film nodes takes
LEVEL_BASE_GB (+ COUPLED_BASE_GB with repulsion or pore flow: the root level's
dense operators) + N · LEVEL_GB_PER_NODE (the slope at λ = 1e-4, whose nested
deflection boxes cost most per node); a dense pore-flow map on a uniform
preset of N nodes DENSE_BASE_GB[engine] + DENSE_GB_PER_N2[engine] · N² (BEM:
~20 float64 N × N arrays during assembly; FEM: the map and a copy, plus the
cap's factorisation in the base).
"""
from __future__ import annotations

import os
import resource
import time

GB = 1e9
# upper envelopes of measured peak RSS (docs/performance.md, "Memory")
LEVEL_BASE_GB = 0.25
COUPLED_BASE_GB = 0.25
LEVEL_GB_PER_NODE = 2.4e-5
# the FEM pore flow on a refined film adds its cap (mesh, P1/P2 matrices, MUMPS factorisation):
# measured 1.0 GB over the film's projection at 25.5 k nodes (P2) and 1.5 GB at 43 k (P1)
FEM_CAP_GB_PER_NODE = 5e-5
# a cap's MUMPS Cholesky factorisation, projected before it is made (a refined level's own
# projection cannot see it: near contact the cap's size follows the finest leaves). Measured on
# P2 caps of refined films, half ball and sphere, n = 4.4 k … 726 k unknowns: 1.9–2.0 n^1.456
# entries (INFOG(29)), 9 bytes each while factorising (INFOG(22): 5.7 GB at 726 k); the presets'
# caps (graded from a uniform fine region) fill more, 3.2 n^1.456 (568 MB at 97 k, 882 MB at
# 136 k); a n^b with margins of 10-20 % on a and 10 % on the bytes
CAP_FACTOR_ENTRIES = {"refined": (2.2, 1.456), "preset": (3.6, 1.456)}
CAP_FACTOR_BYTES_PER_ENTRY = 10.0
DENSE_BASE_GB = {"bem": 0.25, "fem": 0.55, "halfspace": 0.25}
DENSE_GB_PER_N2 = {"bem": 1.6e-7, "fem": 1.6e-8, "halfspace": 4e-8}
MARGIN_GB, MARGIN_FRACTION = 0.5, 0.1     # the default limit leaves this much free

_LIMIT_GB: float | None = None
_DEADLINE: float | None = None
_BUDGET_S: float | None = None


class MemoryLimit(MemoryError):
    """A level or map whose projected memory exceeds the limit; not built."""

    def __init__(self, what: str, projected_gb: float, limit_gb: float):
        self.what, self.projected_gb, self.limit_gb = what, projected_gb, limit_gb
        super().__init__(f"{what} would need {projected_gb:.2f} GB (projected), over the memory limit "
                         f"{limit_gb:.2f} GB")

    def __reduce__(self):          # re-raised in the parent of a farm worker (fem_slip.farm)
        return MemoryLimit, (self.what, self.projected_gb, self.limit_gb)


def memory_error_text(e: MemoryError) -> str:
    """What a MemoryError says in a record or message: the projection of a MemoryLimit, else
    that an allocation failed."""
    return str(e) if isinstance(e, MemoryLimit) else "ran out of memory" + (f" ({e})" if str(e) else "")


class TimeLimit(Exception):
    """The time budget ran out (not a RuntimeError: the solvers catch those as linear-algebra failures)."""


def rss_gb() -> float:
    """The process's resident memory now [GB]."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / GB
    except (OSError, ValueError):
        return peak_rss_gb()


def peak_rss_gb() -> float:
    """The process's peak resident memory so far [GB] (Linux: ru_maxrss in kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1e3 / GB


def available_gb() -> float:
    """Memory this process may still take [GB]: the least of MemAvailable, the cgroup's
    memory.max less its use, and the address-space limit less the process's virtual size."""
    out = []
    try:
        with open("/proc/meminfo") as f:
            info = dict(ln.split(":", 1) for ln in f)
        out.append(int(info["MemAvailable"].split()[0]) * 1e3 / GB)
    except (OSError, KeyError, ValueError):
        pass
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            cap = f.read().strip()
        if cap != "max":
            with open("/sys/fs/cgroup/memory.current") as f:
                out.append((int(cap) - int(f.read())) / GB)
    except (OSError, ValueError):
        pass
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        try:
            with open("/proc/self/statm") as f:
                vsize = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
            out.append((soft - vsize) / GB)
        except (OSError, ValueError):
            pass
    return max(min(out), 0.0) if out else float("inf")


def default_limit_gb() -> float:
    """The default --max-memory: held plus available, less the larger of MARGIN_GB and MARGIN_FRACTION."""
    avail = available_gb()
    return rss_gb() + max(avail - max(MARGIN_GB, MARGIN_FRACTION * avail), 0.0)


def configure(max_memory_gb: float | None = None, max_time_s: float | None = None):
    """Set (None: clear) the memory limit [GB] and the time budget [s] from now."""
    global _LIMIT_GB, _DEADLINE, _BUDGET_S
    _LIMIT_GB = max_memory_gb
    _BUDGET_S = max_time_s
    _DEADLINE = None if max_time_s is None else time.monotonic() + max_time_s


def current() -> tuple:
    """(memory limit [GB], time budget [s], seconds left of it), each None when unset: what a
    worker process of ``fem_slip.farm`` starts from."""
    left = None if _DEADLINE is None else max(_DEADLINE - time.monotonic(), 0.0)
    return _LIMIT_GB, _BUDGET_S, left


def configure_share(max_memory_gb, budget_s, left_s):
    """A worker's limits: its share of the memory [GB], and the deadline `left_s` [s] from now
    of the run's budget `budget_s` [s] (the one its message names)."""
    global _LIMIT_GB, _DEADLINE, _BUDGET_S
    _LIMIT_GB, _BUDGET_S = max_memory_gb, budget_s
    _DEADLINE = None if left_s is None else time.monotonic() + left_s


def limit_gb() -> float | None:
    return _LIMIT_GB


def level_gb(nodes: int, coupled: bool = False, fem: bool = False) -> float:
    """Projected peak resident memory [GB] of a refined level of `nodes` film nodes;
    `coupled`: with repulsion or pore flow; `fem`: with the FEM pore flow's refined cap."""
    return (LEVEL_BASE_GB + (COUPLED_BASE_GB if coupled else 0.0)
            + nodes * (LEVEL_GB_PER_NODE + (FEM_CAP_GB_PER_NODE if fem else 0.0)))


def dense_map_gb(nodes: int, engine: str = "bem") -> float:
    """Projected peak resident memory [GB] of a solve with a dense "fem"/"bem"/"halfspace" pore-flow map on
    `nodes` film nodes."""
    return DENSE_BASE_GB[engine] + DENSE_GB_PER_N2[engine] * nodes**2


def check_level(nodes: int, coupled: bool = False, fem: bool = False):
    """Refuse (MemoryLimit) a refined level whose projection exceeds the limit."""
    if _LIMIT_GB is not None:
        need = level_gb(nodes, coupled, fem)
        if need > _LIMIT_GB:
            raise MemoryLimit(f"a refined level of {nodes} nodes", need, _LIMIT_GB)


def cap_factor_gb(n: int, kind: str = "refined") -> float:
    """Projected memory [GB] of the MUMPS Cholesky factorisation of a 3D cap with n unknowns
    (kind: a cap refined with the film, or a preset's)."""
    a, b = CAP_FACTOR_ENTRIES[kind]
    return a * n**b * CAP_FACTOR_BYTES_PER_ENTRY / GB


def check_cap(n: int, kind: str = "refined"):
    """Refuse (MemoryLimit) a cap factorisation that would take the process over the limit
    (what it holds now plus the projection)."""
    if _LIMIT_GB is not None:
        need = rss_gb() + cap_factor_gb(n, kind)
        if need > _LIMIT_GB:
            raise MemoryLimit(f"the factorisation of a 3D cap of {n} unknowns", need, _LIMIT_GB)


def check_time():
    """Raise TimeLimit once the configured budget has run out."""
    if _DEADLINE is not None and time.monotonic() > _DEADLINE:
        raise TimeLimit(f"time_limit: the --max-time budget of {_BUDGET_S:g} s ran out")
