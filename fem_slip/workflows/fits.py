"""Fits of H_min(λ) sweeps (docs/formulation.md §7).

* strong flows:   H_min ≈ C λ^a                       (a ≈ 0.5 for every particle)
* sticking:       H_min ≈ A (λ − λ_s)^{1/2}           (permeable, neutral wall;
                  also with a free exponent β, to test the law)
* repulsive wall: H_min ≈ a λ + b λ^{1/2} + H_r        (plateau H_r at weak flows)

Each fit is linear least squares in suitable variables and returns its
parameters with one-standard-error uncertainties (fit covariance scaled by the
residual variance) and the points it used. A fit needs more points in its
range than parameters (the scatter is its error bar: an exactly determined fit
has none) and a sticking point no converged state contradicts; else it raises
``Undetermined``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Fit:
    name: str
    params: dict            # parameter → value
    errors: dict            # parameter → one standard error
    n_points: int
    lam_range: tuple

    def to_dict(self):
        return {**asdict(self), "undetermined": None}


class Undetermined(ValueError):
    """A fit its data cannot support: too few points inside its range, or a
    value the data contradict. ``record``: the fit's dictionary with the
    reason under "undetermined" and every parameter and error None."""

    def __init__(self, name, params, reason, n_points=0):
        super().__init__(f"{name} fit undetermined: {reason}")
        self.record = {"name": name, "params": dict.fromkeys(params), "errors": dict.fromkeys(params),
                       "n_points": int(n_points), "lam_range": None, "undetermined": reason}


def _lstsq(A, y):
    """Coefficients and their standard errors of y ≈ A c."""
    c, *_ = np.linalg.lstsq(A, y, rcond=None)
    dof = A.shape[0] - A.shape[1]          # > 0: the callers need more points than parameters
    s2 = float(np.sum((A @ c - y) ** 2)) / dof
    cov = s2 * np.linalg.pinv(A.T @ A)
    return c, np.sqrt(np.maximum(np.diag(cov), 0.0)), cov


def _check(lam, h, name, params, where="", n=None):
    """The usable points; Undetermined unless more than len(params) of them
    (``n``: the number inside the fit's range, when it has one)."""
    lam, h = np.asarray(lam, float), np.asarray(h, float)
    ok = np.isfinite(lam) & np.isfinite(h) & (lam > 0) & (h > 0)
    lam, h = lam[ok], h[ok]
    got = lam.size if n is None else n(lam)
    need = len(params) + 1
    if got < need:
        raise Undetermined(name, params, f"needs at least {need} converged points{where} ({len(params)} "
                                         f"parameters and their scatter), got {got}", got)
    return lam, h


def strong_flow_exponent(lam, h_min, lam_from: float = 0.25) -> Fit:
    """H_min ≈ C λ^a over the points with λ ≥ lam_from (at least three)."""
    lam, h = _check(lam, h_min, "strong_flow", ("a", "C"), f" with λ >= {lam_from:g}",
                    n=lambda x: int((x >= lam_from).sum()))
    use = lam >= lam_from
    A = np.vstack([np.log(lam[use]), np.ones(use.sum())]).T
    c, e, _ = _lstsq(A, np.log(h[use]))
    return Fit("strong_flow", {"a": float(c[0]), "C": float(np.exp(c[1]))},
               {"a": float(e[0]), "C": float(np.exp(c[1]) * e[1])}, int(use.sum()),
               (float(lam[use].min()), float(lam[use].max())))


def sticking_point(lam, h_min, n_last: int = 4) -> Fit:
    """H_min² ≈ A² (λ − λ_s) through the `n_last` lowest-λ converged points (the law holds only
    close to sticking): λ_s = −c/a of the line H² = a λ + c, its error by the delta method.
    Undetermined where λ_s is at or above the lowest of these λ (a converged state there)."""
    params = ("lambda_s", "A")
    lam, h = _check(lam, h_min, "sticking", params, " near sticking")
    order = np.argsort(lam)[: max(3, n_last)]
    x, y = lam[order], h[order] ** 2
    A = np.vstack([x, np.ones_like(x)]).T
    (a, c), _, cov = _lstsq(A, y)
    if a <= 0:
        raise Undetermined("sticking", params, "H_min does not decrease towards sticking", x.size)
    lam_s = -c / a
    if lam_s >= x.min():
        raise Undetermined("sticking", params, f"the square-root law puts lambda_s = {lam_s:.4g} above the "
                                               f"converged state at {x.min():.4g}: the approach is not a "
                                               "square root", x.size)
    grad = np.array([c / a**2, -1.0 / a])           # ∂λ_s/∂(a, c)
    err = float(np.sqrt(max(grad @ cov @ grad, 0.0)))
    return Fit("sticking", {"lambda_s": float(lam_s), "A": float(np.sqrt(a))},
               {"lambda_s": err, "A": float(np.sqrt(cov[0, 0]) / (2 * np.sqrt(a)))},
               int(x.size), (float(x.min()), float(x.max())))


def sticking_power(lam, h_min, n_last: int = 4) -> Fit:
    """H_min ≈ A (λ − λ_s)^β, free β, through the `n_last` lowest-λ points (nonlinear least
    squares, λ_s below the lowest λ): whether the data follow the square-root law near sticking."""
    from scipy.optimize import curve_fit
    params = ("lambda_s", "beta", "A")
    lam, h = _check(lam, h_min, "sticking_power", params, " near sticking")
    order = np.argsort(lam)[: max(4, n_last)]
    x, y = lam[order], h[order]
    lo = x.min()
    try:
        base = sticking_point(x, y, n_last).params["lambda_s"]
    except ValueError:
        base = lo - 0.1 * np.ptp(x)
    p0 = [min(base, lo - 1e-6 * lo), 0.5, max(y.max(), 1e-12) / np.sqrt(max(x.max() - min(base, lo), 1e-12))]
    f = lambda l, ls, beta, A: A * np.clip(l - ls, 1e-300, None) ** beta
    try:
        p, cov = curve_fit(f, x, y, p0=p0, bounds=([0.0, 0.05, 0.0], [lo * (1 - 1e-9), 3.0, np.inf]),
                           maxfev=20000)
    except RuntimeError as e:                   # no convergence within maxfev
        raise Undetermined("sticking_power", params, f"the fit did not converge ({e})", x.size) from None
    if not np.all(np.isfinite(cov)):
        raise Undetermined("sticking_power", params, "the fit's covariance is singular", x.size)
    if p[0] >= lo * (1 - 1e-6):
        raise Undetermined("sticking_power", params, "lambda_s ends on its bound, the lowest converged λ", x.size)
    e = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return Fit("sticking_power", {"lambda_s": float(p[0]), "beta": float(p[1]), "A": float(p[2])},
               {"lambda_s": float(e[0]), "beta": float(e[1]), "A": float(e[2])}, int(x.size),
               (float(x.min()), float(x.max())))


def plateau(lam, h_min, lam_to: float = 0.5) -> Fit:
    """H_min ≈ a λ + b λ^{1/2} + H_r over the points with λ ≤ lam_to (at least four)."""
    lam, h = _check(lam, h_min, "plateau", ("a", "b", "H_r"), f" with λ <= {lam_to:g}",
                    n=lambda x: int((x <= lam_to).sum()))
    use = lam <= lam_to
    x = lam[use]
    A = np.vstack([x, np.sqrt(x), np.ones_like(x)]).T
    c, e, _ = _lstsq(A, h[use])
    return Fit("plateau", {"a": float(c[0]), "b": float(c[1]), "H_r": float(c[2])},
               {"a": float(e[0]), "b": float(e[1]), "H_r": float(e[2])}, int(use.sum()),
               (float(x.min()), float(x.max())))
