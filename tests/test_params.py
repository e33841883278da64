import math

import pytest

from fem_slip import ParameterError, PhysicalInputs, Scales, State


@pytest.mark.parametrize("kw, name", [
    ({"lam": 0.0}, "lam"), ({"lam": -1.0}, "lam"), ({"lam": math.nan}, "lam"),
    ({"lam": math.inf}, "lam"), ({"lam": 1, "kappa": -1e-3}, "kappa"),
    ({"lam": 1, "Cr": -0.1}, "Cr"), ({"lam": 1, "Lr": 0.0}, "Lr"),
    ({"lam": 1, "R_over_h0": 1.0}, "R_over_h0"), ({"lam": "abc"}, "lam"),
    ({"lam": 1e300}, "lam"), ({"lam": 150.0}, "lam"), ({"lam": 1, "kappa": 10.0}, "kappa"), ({"lam": 1, "Cr": 1e10}, "Cr"),
    ({"lam": 1, "Lr": 1e-5}, "Lr"), ({"lam": 1, "Lr": 100.0}, "Lr"), ({"lam": 1, "R_over_h0": 1e9}, "R_over_h0"),
])
def test_invalid_state_names_parameter_and_range(kw, name):
    with pytest.raises(ParameterError) as e:
        State(**kw)
    msg = str(e.value)
    assert msg.startswith(name + "=") and "valid range" in msg, msg


def test_state_is_immutable():
    s = State(lam=0.1)
    with pytest.raises(Exception):
        s.lam = 0.2


def test_physical_round_trip_reference_system():
    # docs/formulation.md §1 reference: water, G_p = 1e5 Pa, R = 220 nm, h0 = 22 nm, κ = 1e-18 m²,
    # electrostatic repulsion c_r = 7e4 Pa, l_r = 5 nm
    phys = PhysicalInputs(eta=1e-3, U=1e-3, R=220e-9, h0=22e-9, G_p=1e5, kappa=1e-18,
                          c_r=7e4, l_r=5e-9)
    s = phys.state()
    assert math.isclose(s.lam, 6e-3 * 1e-3 * 220e-9 / (1e5 * 22e-9**2), rel_tol=1e-14)
    assert math.isclose(s.kappa, 1e-18 / 22e-9**2, rel_tol=1e-14)
    assert math.isclose(s.Cr, 7e4 * math.sqrt(10) / 1e5, rel_tol=1e-14)
    assert math.isclose(s.Lr, 5 / 22, rel_tol=1e-14) and math.isclose(s.R_over_h0, 10, rel_tol=1e-14)
    back = PhysicalInputs.from_state(s, eta=1e-3, G_p=1e5, h0=22e-9)
    for k in ("U", "R", "kappa", "c_r", "l_r"):
        assert math.isclose(getattr(back, k), getattr(phys, k), rel_tol=1e-12), k
    sc = Scales.of(phys)
    assert math.isclose(sc.r0, math.sqrt(220e-9 * 22e-9))


def test_young_modulus_gives_Gp():
    p = PhysicalInputs(eta=1e-3, U=1e-3, R=1e-6, h0=1e-7, E=3e4, nu=0.5)
    assert math.isclose(p.Gp, math.pi * 3e4 / 0.75)
    with pytest.raises(ParameterError, match="exactly one of E"):
        PhysicalInputs(eta=1e-3, U=1e-3, R=1e-6, h0=1e-7, E=3e4, G_p=1e5)
