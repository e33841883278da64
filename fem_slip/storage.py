"""Files that must never be half-written, and the on-disk cache.

Layer 0 of fem_slip (imports nothing of the package): results, sweeps and the
cached meshes and pore-flow maps all go through ``atomic_write``; the cached
pore-flow maps through a ``DiskStore``.

The cache directory is ``$FEM_SLIP_CACHE`` if set, else
``$XDG_CACHE_HOME/fem_slip`` (default ``~/.cache/fem_slip``) — never inside
the installed package.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


_UMASK_LOCK = threading.Lock()


def json_text(doc, indent=1) -> str:
    """`doc` as standard JSON (what jq, JavaScript or a spreadsheet reads): a non-finite number
    (an estimate not available) as null, not Python's NaN/Infinity; numpy scalars as numbers."""
    def finite(v):
        if isinstance(v, dict):
            return {k: finite(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [finite(x) for x in v]
        if isinstance(v, (float, np.floating)):
            return float(v) if np.isfinite(v) else None
        return v
    return json.dumps(finite(doc), indent=indent, allow_nan=False, default=lambda o: o.item())


def _umask() -> int:
    """The process's umask (os.umask can only be read by setting it; the lock
    keeps another thread from creating a file in between)."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def atomic_write(path: Path, data):
    """Write `data` (str, bytes, or a function writing to a binary file) to `path` through a
    temporary file in the same directory and a rename: a killed run leaves the old file or the
    new one, never half of one (two processes writing the same file both succeed: the last
    rename wins). Mode 0666 less the umask, as any tool's new file (mkstemp's own 0600 would
    hide results from colleagues and web servers)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


PREVIOUS = "previous"      # where set_aside moves an earlier run's files


def set_aside(out_dir, names) -> str | None:
    """Make `out_dir` hold only what the coming run writes: what an earlier run left there
    under `names` (glob patterns of top-level files or directories) moves to
    ``out_dir/previous/``, replacing an even earlier run's (one earlier run is kept, never
    mixed with this one). Returns a one-line note of what moved (None: nothing)."""
    out = Path(out_dir)
    if not out.is_dir():
        return None
    found = sorted({p for pat in names for p in out.glob(pat) if p.name != PREVIOUS})
    if not found:
        return None
    prev = out / PREVIOUS
    replaced = prev.exists() or prev.is_symlink()
    if prev.is_dir() and not prev.is_symlink():
        shutil.rmtree(prev)
    elif replaced:
        prev.unlink()
    prev.mkdir()
    for p in found:
        os.replace(p, prev / p.name)
    return (f"moved {', '.join(p.name for p in found)} of an earlier run to {prev}/"
            + (" (replacing the older run kept there)" if replaced else ""))


# fem_slip's own entries in the cache directory (anything else there is left alone)
CACHE_ENTRIES = ("halfspace-*.msh", "sphere-*.msh", "dtn-*.npz", "*.tmp", "*.tmp.msh")


def cache_entries(directory: Path) -> list[Path]:
    """The files of `directory` that fem_slip wrote there (cap meshes, maps, temporaries)."""
    d = Path(directory)
    return sorted({p for pat in CACHE_ENTRIES for p in d.glob(pat) if p.is_file()}) if d.is_dir() else []


CACHE_MAX_GB = 10.0        # default bound of the cache's entries (FEM_SLIP_CACHE_MAX_GB)
# an entry used this recently is never removed: a running process may be about to read it
# (a cap mesh is read seconds after cap_mesh_file returns it; a map when its level is built)
CACHE_GRACE_S = 3600.0
CACHE_TEMP_AGE_S = 86400.0  # a temporary this old is a killed run's: removed by the next prune


def cache_limit_bytes() -> float:
    """The cache's bound: $FEM_SLIP_CACHE_MAX_GB (in GB, > 0), else CACHE_MAX_GB; a ValueError
    naming the variable and its valid range otherwise."""
    env = os.environ.get("FEM_SLIP_CACHE_MAX_GB")
    if env is None or env.strip() == "":
        return CACHE_MAX_GB * 1e9
    try:
        gb = float(env)
    except ValueError:
        gb = float("nan")
    if not (gb > 0 and np.isfinite(gb)):
        raise ValueError(f"FEM_SLIP_CACHE_MAX_GB={env!r}: the cache's bound in GB must be a number > 0 "
                         f"(default {CACHE_MAX_GB:g})")
    return gb * 1e9


def touch(path: Path) -> bool:
    """Mark a cache entry as used now (its mtime: ``prune_cache`` removes the least recently used
    first); False if it is gone (another process pruned it). A read-only cache is left as it is."""
    try:
        os.utime(path)
    except FileNotFoundError:
        return False
    except OSError:
        pass
    return True


def prune_cache(directory: Path | None = None, keep=(), limit: float | None = None,
                now: float | None = None) -> list[Path]:
    """Keep fem_slip's entries in the cache directory under `limit` bytes (default
    ``cache_limit_bytes()``): the least recently used go first, never those in `keep`, one used
    within CACHE_GRACE_S, or a temporary being written. Returns the removed files. A removed
    cap mesh is meshed again when next needed: HXT makes other tetrahedra (answers within the
    mesh's error), so a bound that is reached often is worth raising."""
    d = Path(directory) if directory is not None else cache_dir()
    if limit is None:
        try:
            limit = cache_limit_bytes()
        except ValueError as e:         # the CLI refuses it up front; a library run keeps its result
            log.warning("%s; the cache is not pruned", e)
            return []
    now = time.time() if now is None else now
    entries, removed = [], []
    for p in cache_entries(d):
        try:
            st = p.stat()
        except OSError:                 # removed meanwhile by another process
            continue
        if p.name.endswith("tmp") or p.name.endswith(".tmp.msh"):
            if now - st.st_mtime > CACHE_TEMP_AGE_S and _unlink(p):    # a killed run's
                removed.append(p)
            continue
        entries.append((st.st_mtime, st.st_size, p))
    total = sum(e[1] for e in entries)
    keep = {Path(k).resolve() for k in keep}
    for mtime, size, p in sorted(entries, key=lambda e: e[0]):
        if total <= limit:
            break
        if now - mtime < CACHE_GRACE_S or p.resolve() in keep:
            continue
        if _unlink(p):
            removed.append(p)
            total -= size
    if removed:
        log.warning("cache %s: removed %d least recently used entries to stay under %.3g GB "
                    "(FEM_SLIP_CACHE_MAX_GB)", d, len(removed), limit / 1e9)
    return removed


def _unlink(p: Path) -> bool:
    """Remove p; False where this process may not (a shared cache): left to its owner."""
    try:
        p.unlink(missing_ok=True)
    except OSError:
        return False
    return True


def usable_cache_dir() -> Path:
    """cache_dir(), created if missing; an OSError names FEM_SLIP_CACHE when it is set."""
    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        what = f"FEM_SLIP_CACHE={str(d)!r}" if os.environ.get("FEM_SLIP_CACHE") else f"the cache directory {d}"
        raise OSError(f"{what} cannot be created ({e.strerror or e}); point FEM_SLIP_CACHE at a "
                               "writable directory") from None
    return d


def cache_dir() -> Path:
    """The on-disk cache directory (created on first use); a FEM_SLIP_CACHE
    that names an existing non-directory is refused by name (NotADirectoryError)."""
    env = os.environ.get("FEM_SLIP_CACHE")
    if env:
        if os.path.exists(env) and not os.path.isdir(env):
            raise NotADirectoryError(f"FEM_SLIP_CACHE={env!r} is a file, not a directory; point it at a "
                                     "directory (created on first use) or unset it")
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(xdg) / "fem_slip"


class DiskStore:
    """Arrays keyed by a string, one ``<prefix>-<sha1>.npz`` per key in ``directory`` (default
    ``cache_dir()``). The full key is stored and compared on load (a hash collision or stale
    file is a miss); an unreadable file is logged, a miss, then overwritten atomically.
    ``enabled=False``: every get a miss, every put a no-op (an in-memory-only run)."""

    def __init__(self, directory: Path | None = None, prefix: str = "entry", enabled: bool = True):
        self._directory = None if directory is None else Path(directory)
        self.prefix, self.enabled = prefix, enabled

    @property
    def directory(self) -> Path:
        return self._directory or cache_dir()

    def path(self, key: str) -> Path:
        return self.directory / f"{self.prefix}-{hashlib.sha1(key.encode()).hexdigest()[:16]}.npz"

    def get(self, key: str) -> dict | None:
        if not self.enabled:
            return None
        path = self.path(key)
        if not path.exists():
            return None
        try:
            with np.load(path) as f:
                if str(f["key"]) != key:
                    return None
                out = {k: f[k] for k in f.files if k != "key"}
            touch(path)
            return out
        except Exception as e:          # truncated or corrupt: rebuild, never crash a run
            log.warning("cache entry %s is unreadable (%s); rebuilding it", path, e)
            return None

    def put(self, key: str, **arrays) -> Path | None:
        if not self.enabled:
            return None
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda f: np.savez(f, key=np.array(key), **arrays))
        prune_cache(path.parent, keep=(path,))
        return path

    def entries(self) -> list[Path]:
        return sorted(self.directory.glob(f"{self.prefix}-*.npz")) if self.directory.exists() else []

    def clear(self) -> int:
        files = self.entries()
        for p in files:
            p.unlink(missing_ok=True)
        return len(files)


def preset_dir() -> Path:
    """The folder of the preset definitions (film_presets.toml, cap_presets.toml):
    ``fem_slip/_meshes`` in an installed package (the wheel ships ``meshes/`` there), else the
    checkout's top-level ``meshes/``."""
    here = Path(__file__).resolve().parent
    for d in (here / "_meshes", here.parent / "meshes"):
        if (d / "film_presets.toml").exists():
            return d
    raise FileNotFoundError(f"no film_presets.toml in {here / '_meshes'} or {here.parent / 'meshes'}: "
                            "a broken installation")
