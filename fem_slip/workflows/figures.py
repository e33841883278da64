"""Figures (matplotlib, off-screen), each written as PNG with the data behind
it as CSV next to it.

* ``state_figures(result, out)``: gap, pressure, repulsive pressure and pore
  inflow along the sliding direction (Y = 0); a contour map of V; the
  deflection split into its hydrodynamic part K(λP) and repulsive part K(P_r).
* ``sweep_figures(docs, out)``: H_min(λ) and F_D(λ) families on log-log axes
  with the λ^{1/2} guide and the fits of each sweep.
* ``regime_map(docs, out)``: slip/stick over (λ, C_r) for one κ̄.
* ``phase_figure(doc, path)``: the phase boundaries λ_s(C_r) of ``phase.phase_diagram``, one per κ̄,
  with error bars, the stick regions shaded and C_r* marked.

Units as in ``result.py`` (X in r0, H and U_Z in h0, P in P_c, P_r in elastic
units, V in V_c, F_D in 6 η R U).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt(out_dir=None):
    """pyplot off-screen; with `out_dir`, also that directory (created) as a Path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if out_dir is None:
        return plt
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return plt, out


def _save(fig, path: Path) -> Path:
    """The figure, laid out, as PNG at `path`; closed."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _csv(path: Path, header: list[str], cols) -> Path:
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=",".join(header), comments="")
    return path


def state_figures(res, out_dir, stem="state") -> list[Path]:
    """Profiles at Y = 0, the V map and the deflection split of a converged Result."""
    from ..driver import CACHE
    plt, out = _plt(out_dir)
    g, s = res.grid, res.state
    j0 = 0 if g.symmetric else g.ny // 2            # the line Y = 0
    X = g.x
    written = []

    fig, ax = plt.subplots(4, 1, figsize=(6, 8), sharex=True)
    for a, (name, f, unit) in zip(ax, [("H", res.H, "h0"), ("P", res.P, "P_c"),
                                        ("P_r", res.P_r, "G_p (h0/R)^1/2"), ("V", res.V, "V_c")]):
        a.plot(X, f[:, j0], lw=1.5)
        a.set_ylabel(f"{name} [{unit}]")
        a.grid(alpha=0.3)
    ax[0].set_title(f"λ={s.lam:g}, κ̄={s.kappa:g}, C_r={s.Cr:g}: profiles along Y = 0")
    ax[-1].set_xlabel("X [r0] (sliding direction)")
    written.append(_save(fig, out / f"{stem}_profiles.png"))
    written.append(_csv(out / f"{stem}_profiles.csv", ["X", "H", "P", "P_r", "V"],
                        [X, res.H[:, j0], res.P[:, j0], res.P_r[:, j0], res.V[:, j0]]))

    full = res.full_fields()
    fig, a = plt.subplots(figsize=(6, 5))
    XX, YY = np.meshgrid(full["X"], full["Y"], indexing="ij")
    c = a.contourf(XX, YY, full["V"], levels=30, cmap="RdBu_r")
    fig.colorbar(c, label="V [V_c] (> 0: into the particle)")
    a.contour(XX, YY, full["H"], levels=[0.5 * res.H_min + 0.5 * float(np.median(full["H"]))],
              colors="k", linewidths=0.5)
    a.set(aspect="equal", xlabel="X [r0]", ylabel="Y [r0]", title="pore inflow V")
    written.append(_save(fig, out / f"{stem}_V_map.png"))
    written.append(_csv(out / f"{stem}_V_map.csv", ["X", "Y", "V"], [XX.ravel(), YY.ravel(), full["V"].ravel()]))

    pb = CACHE.problem(g)
    U_hyd = pb.elastic_apply(s.lam * res.P.ravel()).reshape(g.shape)
    U_rep = pb.elastic_apply(res.P_r.ravel()).reshape(g.shape)
    fig, a = plt.subplots(figsize=(6, 4))
    a.plot(X, res.U_Z[:, j0], "k", label="U_Z")
    a.plot(X, U_hyd[:, j0], "--", label="hydrodynamic K(λP)")
    a.plot(X, U_rep[:, j0], ":", label="repulsive K(P_r)")
    a.set(xlabel="X [r0]", ylabel="deflection [h0]")
    a.legend()
    a.grid(alpha=0.3)
    written.append(_save(fig, out / f"{stem}_deflection.png"))
    written.append(_csv(out / f"{stem}_deflection.csv", ["X", "U_Z", "U_hydrodynamic", "U_repulsive"],
                        [X, res.U_Z[:, j0], U_hyd[:, j0], U_rep[:, j0]]))
    return written


def _label(a):
    return f"κ̄={a['kappa']:g}, C_r={a['Cr']:g}"


def sticking_mark(doc):
    """The λ_s a sweep's figure marks: its branch end (None without one),
    which no converged state of the sweep lies below."""
    end = doc.get("branch_end") or {}
    return end.get("lambda_s")


def sweep_figures(docs, out_dir, stem="sweep") -> list[Path]:
    """H_min(λ) and F_D(λ) of several sweeps (sweep.json documents), their determined fits and
    the branch end λ_s of a sweep that sticks (dashed)."""
    plt, out = _plt(out_dir)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    rows_csv, lam_all = [], []
    for doc in docs:
        rows = [r for r in doc["rows"] if r["status"] == "converged"]
        if not rows:
            continue
        lam, h, fd = (np.array([r[k] for r in rows]) for k in ("lam", "H_min", "F_D"))
        lam_all += list(lam)
        line, = a1.loglog(lam, h, "o-", ms=3, label=_label(doc["args"]))
        a2.loglog(lam, fd, "o-", ms=3, color=line.get_color(), label=_label(doc["args"]))
        f = {k: v for k, v in doc["fits"].items() if not v.get("undetermined")}
        ll = np.geomspace(lam.min(), lam.max(), 100)
        if "sticking" in f:
            p = f["sticking"]["params"]
            x = ll[ll > p["lambda_s"]]
            a1.loglog(x, p["A"] * np.sqrt(x - p["lambda_s"]), ":", color=line.get_color(), lw=1)
        lam_s = sticking_mark(doc)
        if lam_s is not None:
            a1.axvline(lam_s, color=line.get_color(), lw=0.5, ls="--")
        if "plateau" in f:
            p = f["plateau"]["params"]
            a1.loglog(ll, p["a"] * ll + p["b"] * np.sqrt(ll) + p["H_r"], ":", color=line.get_color(), lw=1)
        for r in rows:
            rows_csv.append((doc["args"]["kappa"], doc["args"]["Cr"], r["lam"], r["H_min"], r["F_D"]))
    if lam_all:
        ll = np.geomspace(min(lam_all), max(lam_all), 2)
        ref = max(r[3] for r in rows_csv)
        a1.loglog(ll, ref * np.sqrt(ll / ll[-1]), "k--", lw=0.8, label="∝ λ^1/2")
    for a, yl in ((a1, "H_min [h0]"), (a2, "F_D [6ηRU]")):
        a.set(xlabel="λ", ylabel=yl)
        a.grid(alpha=0.3, which="both")
    a1.legend(fontsize=7)
    png = _save(fig, out / f"{stem}_H_min_F_D.png")
    path = out / f"{stem}_H_min_F_D.csv"
    with open(path, "w") as fcsv:
        fcsv.write("kappa,Cr,lam,H_min,F_D\n")
        for r in rows_csv:
            fcsv.write(",".join(f"{v:.10g}" for v in r) + "\n")
    return [png, path]


def regime_map(docs, out_dir, stem="regime_map", curve=None) -> list[Path]:
    """Slip/stick over (λ, C_r) for sweeps of one κ̄: each swept λ of each C_r is
    'slip' if a converged state exists there, 'stick' if the sweep stopped above it.
    `curve`: the branch ends λ_s(C_r) (``critical_repulsion(...)["branches"]["curve"]`` or rows
    {Cr, status, lambda_s}), the phase boundary with contact (●) and fold (◆) points; to <stem>_boundary.csv."""
    plt, out = _plt(out_dir)
    pts = []
    for doc in docs:
        a = doc["args"]
        lams = np.geomspace(a["lam_max"], a["lam_min"], a["n"])
        conv = {r["lam"] for r in doc["rows"] if r["status"] == "converged"}
        last = doc.get("lam_last_converged") or np.inf
        for lam in lams:
            slip = float(lam) in conv or lam >= last
            pts.append((a["Cr"], float(lam), 1 if slip else 0))
    pts = np.array(pts)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for v, mk, lab in ((1, "o", "slip"), (0, "x", "stick")):
        m = pts[:, 2] == v
        ax.scatter(pts[m, 1], pts[m, 0], marker=mk, label=lab, s=20)
    written = []
    if curve:
        pts_c = sorted((c["Cr"], c["lambda_s"], c["status"]) for c in curve if c["lambda_s"] is not None)
        if pts_c:
            cr, ls, st = zip(*pts_c)
            ax.plot(ls, cr, "k-", lw=1, label="branch end λ_s(C_r)")
            for mk, name in (("o", "contact"), ("D", "fold")):
                m = [i for i, x in enumerate(st) if x == name]
                if m:
                    ax.plot([ls[i] for i in m], [cr[i] for i in m], "k" + mk, ms=5, mfc="none")
            written.append(_csv(out / f"{stem}_boundary.csv", ["Cr", "lambda_s", "contact1_fold2"],
                                [np.array(cr), np.array(ls), np.array([1 if x == "contact" else 2 for x in st])]))
    kap = docs[0]["args"]["kappa"] if docs else float("nan")
    ax.set(xscale="log", xlabel="λ", ylabel="C_r", title=f"slip/stick regimes, κ̄={kap:g}")
    ax.legend()
    ax.grid(alpha=0.3)
    return [_save(fig, out / f"{stem}.png"), _csv(out / f"{stem}.csv", ["Cr", "lam", "slip"], [pts[:, 0], pts[:, 1], pts[:, 2]])] + written


def phase_figure(doc: dict, path, si=None) -> Path:
    """The slip and stick regions in the (C_r, λ) plane: one curve λ_s(C_r) ± its estimate per κ̄
    (log λ), the region below it shaded "stick", falling (dashed) to the bottom at C_r* whose
    bracket is the shaded band there; `si` (a ``params.Case``): the axes in c_r [Pa] and U [m/s]."""
    from matplotlib.ticker import FuncFormatter, LogLocator
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.8))
    xs = (lambda c: si.c_r_of(c)) if si is not None else (lambda c: c)
    ys = (lambda v: si.U_of(v)) if si is not None else (lambda v: v)
    lams = [r["lambda_s"] for c in doc["curves"] for r in c["rows"] if r["lambda_s"] is not None]
    floor = ys(0.3 * min(lams) if lams else 1e-3)
    for c in doc["curves"]:
        pts = [r for r in c["rows"] if r["lambda_s"] is not None and r["status"] in ("contact", "fold")]
        if not pts:
            continue
        x = np.array([xs(r["Cr"]) for r in pts])
        y = np.array([ys(r["lambda_s"]) for r in pts])
        e = np.array([ys(r["lambda_s_error"] or 0.0) for r in pts])
        label = f"κ̄ = {c['kappa']:g}"
        if c.get("Cr_star") is not None:
            label += f": C_r* = {c['Cr_star']:.3g} ± {c['Cr_star_error']:.2g}"
            if si is not None:
                label += f" ({xs(c['Cr_star']):.3g} Pa)"
        line = ax.errorbar(x, y, yerr=e, fmt="o-", ms=4, capsize=3, label=label)[0]
        color = line.get_color()
        xe, ye = x, y
        if c.get("Cr_star") is not None:          # sticking ends at C_r*: the boundary falls to λ → 0
            xe, ye = np.append(x, xs(c["Cr_star"])), np.append(y, floor)
            ax.plot(xe[-2:], ye[-2:], "--", color=color, lw=1.2)
            lo, hi = c["bracket"]
            ax.axvspan(xs(lo), xs(hi), ymax=0.08, color=color, alpha=0.35, lw=0)
        ax.fill_between(xe, floor, ye, color=color, alpha=0.10, lw=0)
    ax.set_yscale("log")
    ax.set_ylim(bottom=floor)
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.3g}"))
    ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: ""))
    ax.set_xlabel("c_r [Pa] (wall repulsion)" if si is not None else "C_r (wall repulsion strength)")
    ax.set_ylabel("U [m/s] (sliding speed)" if si is not None else "λ (flow strength)")
    ax.set_title("slip–stick phase boundary: below a curve the particle sticks")
    ax.text(0.03, 0.12, "stick", transform=ax.transAxes, fontsize=12, color="0.3")
    ax.text(0.85, 0.88, "slip", transform=ax.transAxes, fontsize=12, color="0.3")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    return _save(fig, Path(path))
