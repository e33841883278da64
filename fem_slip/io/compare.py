"""Cross-validation of two solutions of the same state (FEM vs BEM pore flow,
or fem_slip vs fields computed elsewhere in the ``fields.npz`` format of
``result.load_fields``): relative differences of the observables and max/L2
differences of the P and V fields, the reference interpolated bilinearly onto
this solution's points."""
from __future__ import annotations

import numpy as np

OBSERVABLES = ("H_min", "F_D", "F_L", "Q")


def field_on(ref: dict, name: str, X, Y):
    """Reference field `name` bilinearly interpolated onto the points X × Y."""
    from scipy.interpolate import RegularGridInterpolator
    f = RegularGridInterpolator((ref["X"], ref["Y"]), ref[name], bounds_error=False, fill_value=None)
    XX, YY = np.meshgrid(X, Y, indexing="ij")
    return f(np.stack([XX.ravel(), YY.ravel()], axis=1)).reshape(XX.shape)


def differences(mine: dict, ref: dict) -> list[tuple]:
    """Rows (quantity, mine, reference, relative difference); `mine` and `ref`
    hold X, Y, fields and observables (``Result.full_fields() | observable_dict()``)."""
    rows = []
    for k in OBSERVABLES:
        if k in ref and k in mine:
            rows.append((k, mine[k], float(ref[k]), abs(mine[k] - ref[k]) / max(abs(ref[k]), 1e-300)))
    for k in ("P", "V"):
        if k in ref and k in mine:
            d = field_on(ref, k, mine["X"], mine["Y"]) - mine[k]
            rows.append((f"{k} max diff / max|{k}|", None, None, np.abs(d).max() / np.abs(mine[k]).max()))
            rows.append((f"{k} L2 diff / L2 {k}", None, None, float(np.sqrt(np.mean(d**2) / np.mean(mine[k] ** 2)))))
    return rows


def markdown(rows, label="reference") -> str:
    out = [f"| quantity | FEM | {label} | rel. diff |", "|---|---|---|---|"]
    for k, a, b, d in rows:
        out.append(f"| {k} | {'' if a is None else f'{a:.6g}'} | {'' if b is None else f'{b:.6g}'} | {d:.2e} |")
    return "\n".join(out)
