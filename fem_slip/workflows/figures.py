"""Figures (matplotlib, off-screen), each written as PNG with the data behind
it as CSV next to it.

* ``state_figures(result, out)``: gap, pressure, repulsive pressure and pore
  inflow along the sliding direction (Y = 0); a contour map of V; the
  deflection split into its hydrodynamic part K(λP) and repulsive part K(P_r).
* ``sweep_figures(docs, out)``: H_min(λ) and F_D(λ) families on log-log axes
  with the λ^{1/2} guide and the fits of each sweep.
* ``regime_map(docs, out)``: slip/stick over (λ, C_r) for one κ̄.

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
