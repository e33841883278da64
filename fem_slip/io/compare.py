"""Cross-validation of two solutions of the same state (FEM vs BEM pore flow,
or fem_slip vs fields computed elsewhere, read by ``reference.Reference``):
relative differences of the observables and max/L2 differences of the P and
V fields, the reference interpolated onto this solution's nodes."""
from __future__ import annotations

import numpy as np

from ..model.observables import OBSERVABLES
from .reference import Reference



def differences(mine: dict, ref: Reference) -> list[tuple]:
    """Rows (quantity, mine, reference, relative difference); `mine` holds X,
    Y, fields and observables (``Result.full_fields() | observable_dict()``)."""
    ref.check_domain(max(abs(mine["X"][0]), abs(mine["X"][-1])))
    rows = []
    for k in OBSERVABLES:
        if k in ref.scalars and k in mine:
            r = float(ref.scalars[k])
            rows.append((k, mine[k], r, abs(mine[k] - r) / max(abs(r), 1e-300)))
    for k in ("P", "V"):
        if k in ref.fields and k in mine:
            d = ref.on(k, mine["X"], mine["Y"]) - mine[k]
            scale = max(np.abs(mine[k]).max(), 1e-300)
            rows.append((f"{k} max diff / max|{k}|", None, None, np.abs(d).max() / scale))
            rows.append((f"{k} L2 diff / L2 {k}", None, None,
                         float(np.sqrt(np.mean(d**2) / max(np.mean(mine[k] ** 2), 1e-300)))))
    return rows


def markdown(rows, label="reference") -> str:
    """A markdown table of `rows` (pipes inside a cell, as in max|P|, escaped)."""
    cell = lambda t: str(t).replace("|", "\\|")
    out = [f"| quantity | FEM | {cell(label)} | rel. diff |", "|---|---|---|---|"]
    for k, a, b, d in rows:
        out.append(f"| {cell(k)} | {'' if a is None else f'{a:.6g}'} | {'' if b is None else f'{b:.6g}'} "
                   f"| {d:.2e} |")
    return "\n".join(out)
