"""Progress of a long run: one updating line on stderr (stage, elapsed time,
an ETA where one can be estimated) and one JSON object per stage in
``DIR/progress.jsonl`` (at least ``stage`` and ``elapsed_s``), so a run can be
watched (``tail -f``) and post-mortemed.

Layer 0: the solvers and workflows call ``report(stage, …)``, a no-op until
the command line ``activate``\\ s a reporter (the library stays silent).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from .storage import json_text

FILE = "progress.jsonl"
_ACTIVE: "Progress | None" = None


class Progress:
    """The reporter: `out_dir` (None: no file) gets progress.jsonl from the first stage on (an
    earlier run's is removed: a log, not a result); `quiet` silences the stderr line only."""

    def __init__(self, out_dir=None, quiet=False, stream=None):
        self.t0 = time.monotonic()
        self.quiet, self.stream = quiet, stream or sys.stderr
        self.path = None if out_dir is None else Path(out_dir) / FILE
        if self.path is not None and self.path.parent.is_dir():
            self.path.unlink(missing_ok=True)      # (an --out that is no directory: refused by the command)
        self._shown = False
        self.context = ""          # prefixed to every stage (e.g. the task of a batch)

    def report(self, stage: str, done: int | None = None, total: int | None = None,
               eta_s: float | None = None, **fields):
        elapsed = time.monotonic() - self.t0
        stage = f"{self.context}: {stage}" if self.context else stage
        if eta_s is None and done and total and total > done:
            eta_s = elapsed / done * (total - done)        # stages of similar cost
        rec = {"stage": stage, "elapsed_s": round(elapsed, 3)}
        if done is not None:
            rec["done"] = done
        if total is not None:
            rec["total"] = total
        if eta_s is not None:
            rec["eta_s"] = round(float(eta_s), 1)
        rec.update(fields)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a") as f:
                f.write(json_text(rec, indent=None) + "\n")
        if not self.quiet:
            count = f" [{done}/{total}]" if done is not None and total else ""
            eta = f", ETA {_hms(eta_s)}" if eta_s is not None else ""
            line = f"progress {stage}{count}: {_hms(elapsed)} elapsed{eta}"
            # a terminal: one line, rewritten in place (cursor left at its start, so
            # other output overwrites it); a file or pipe: one line per stage
            self.stream.write(f"\r\033[K{line}\r" if self._tty() else line + "\n")
            self.stream.flush()
            self._shown = True

    def _tty(self) -> bool:
        try:
            return self.stream.isatty()
        except (AttributeError, ValueError):
            return False

    def close(self):
        if not self.quiet and self._shown and self._tty():
            self.stream.write("\r\033[K")
            self.stream.flush()
        self._shown = False


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def activate(out_dir=None, quiet=False, stream=None) -> Progress:
    global _ACTIVE
    _ACTIVE = Progress(out_dir, quiet, stream)
    return _ACTIVE


def deactivate():
    global _ACTIVE
    if _ACTIVE is not None:
        _ACTIVE.close()
    _ACTIVE = None


def report(stage: str, done=None, total=None, eta_s=None, **fields):
    """Report a stage to the active reporter (nothing without one)."""
    if _ACTIVE is not None:
        _ACTIVE.report(stage, done, total, eta_s, **fields)


def set_context(text: str = ""):
    """Prefix every following stage with `text` (a batch's task); "" clears."""
    if _ACTIVE is not None:
        _ACTIVE.context = text


def newline():
    """End the updating line before other output is printed."""
    if _ACTIVE is not None:
        _ACTIVE.close()
