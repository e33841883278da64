"""Regression pins: H_min, F_D, F_L, Q of seven states on the `coarse` preset,
fixed to the numbers of the code as of the layered restructuring (commit
after 4bf0183; unchanged by it to the last digit). A change that moves any
of them by more than 1e-7 relative shows here — deliberate changes update
the table and say why in the commit."""
import pytest

import fem_slip
from fem_slip import State

REL = 1e-7
# (λ, κ̄, C_r): (H_min, F_D, F_L, Q) — neutral/repulsive, impermeable/permeable,
# λ = 0.1 and 0.01; L_r = 0.1, R/h0 = 10, FEM P1 pore flow on the coarse cap
PINS = [
    ((0.1, 0, 0), (0.14084435108852378, 3.509465058271724, 19.00126504921339, 0.0)),
    ((0.01, 0, 0), (0.018088419226661656, 10.598956913497647, 146.97297113532326, 0.0)),
    ((0.1, 0, 2), (0.24133169074400956, 2.8080084900201023, 5.885869899830462, 0.0)),
    ((0.01, 0, 2), (0.22624418496514764, 3.0366807173534442, 0.8345394990064832, 0.0)),
    ((0.1, 0.000207, 0), (0.11310638991304986, 3.8063200886928557, 18.61411253496397, 0.014223698472518968)),
    ((0.1, 0.000207, 2), (0.23941329207750892, 2.8478173953362673, 5.308468270884877, 0.0039783970758321685)),
    ((0.01, 0.000207, 2), (0.22625952054434478, 3.063993245361624, 0.689463842422754, 0.0005203539740428309)),
]


@pytest.mark.parametrize("params,expected", PINS, ids=[f"lam={p[0]}-kappa={p[1]}-Cr={p[2]}" for p, _ in PINS])
def test_pinned_observables(params, expected):
    lam, kappa, Cr = params
    res = fem_slip.solve(State(lam=lam, kappa=kappa, Cr=Cr), "coarse")
    assert res.converged and res.report.residual <= 1e-8, res.report.status
    for name, want in zip(("H_min", "F_D", "F_L", "Q"), expected):
        got = getattr(res, name)
        if want == 0.0:
            assert got == 0.0, f"{name} = {got!r}, pinned 0 (impermeable: no pore flow)"
        else:
            assert got == pytest.approx(want, rel=REL), (
                f"{name} moved: {got!r} vs pinned {want!r} ({abs(got - want) / abs(want):.1e} > {REL:g} relative)")
