"""The dimensionless state and its physical (SI) counterpart.

Scalings (docs/formulation.md §1): in-plane lengths r0 = sqrt(R h0); gap and deflection
h0; film pressure P_c = 6 η U R^{1/2} / h0^{3/2}; pore inflow
V_c = U h0^{1/2} / (2 R^{1/2}); forces 6 η R U. With G_p = π E / (1 − ν²):

    λ   = 6 η U R / (G_p h0²)                 flow strength
    κ̄   = κ / h0²                             permeability
    C_r = c_r R^{1/2} / (G_p h0^{1/2})        repulsion strength
    L_r = l_r / h0                            repulsion length
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass


class ParameterError(ValueError):
    """An input outside its valid range; the message names parameter and range."""


def _check(name, value, ok, valid):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name}={value!r} is not a number; valid range: {valid}") from None
    if not math.isfinite(v) or not ok(v):
        raise ParameterError(f"{name}={value!r} is out of range; valid range: {valid}")
    return v


# The ranges the model is meant for, refused up front: the study's ranges with margins of
# orders of magnitude. Beyond them the lubrication scalings fail (λ ≫ 1: the gap is not thin
# against the facet — at λ = 10 on L = 3 the minimum gap sits near the domain's edge, at λ = 100
# on it; κ̄ ~ 1: the pore flow empties the film) or the repulsion overflows exp(−H/L_r) /
# dominates by > 1e4 (C_r, L_r); a solve outside them takes minutes to fail (--kappa 10: 109 s,
# --Cr 1e10: 8 s).
RANGES = (
    ("lam", lambda v: 0 < v <= 1e2, "0 < lam <= 100 (study range 1e-4 … 2)"),
    ("kappa", lambda v: 0 <= v <= 1.0, "0 <= kappa <= 1 (study range 0 … 2.07e-3)"),
    ("Cr", lambda v: 0 <= v <= 1e4, "0 <= Cr <= 1e4 (study range 0 … 10)"),
    ("Lr", lambda v: 1e-3 <= v <= 10.0, "1e-3 <= Lr <= 10 (study value 0.1)"),
    ("R_over_h0", lambda v: 1 < v <= 1e6, "1 < R_over_h0 <= 1e6 (study value 10)"),
)


def check_lam(name: str, value) -> float:
    """A flow strength under another name (lam_max, lam_start, …): λ's range, the message naming `name`."""
    ok, valid = next((ok, valid) for n, ok, valid in RANGES if n == "lam")
    return _check(name, value, ok, valid.replace("lam", name, 1))


def check_integer(name: str, value, low: int) -> int:
    """An integer >= `low` (not a bool), or ParameterError naming `name`."""
    ok = (lambda v: v == int(v) and v >= low and not isinstance(value, bool))
    return int(_check(name, value, ok, f"integer >= {low}"))


def check_accuracy(accuracy) -> float:
    """A relative accuracy request, 0 < accuracy < 1, or ParameterError."""
    return _check("accuracy", accuracy, lambda v: 0 < v < 1, "0 < accuracy < 1 (a relative error, e.g. 0.01)")


@dataclass(frozen=True)
class State:
    """Dimensionless steady state (λ, κ̄, C_r, L_r, R/h0); immutable and validated."""
    lam: float
    kappa: float = 0.0
    Cr: float = 0.0
    Lr: float = 0.1
    R_over_h0: float = 10.0

    def __post_init__(self):
        for name, ok, valid in RANGES:
            object.__setattr__(self, name, _check(name, getattr(self, name), ok, valid))

    def as_dict(self) -> dict:
        return asdict(self)

    def with_(self, **changes) -> "State":
        return State(**{**self.as_dict(), **changes})

    @property
    def repulsive(self) -> bool:
        return self.Cr > 0.0

    @property
    def permeable(self) -> bool:
        return self.kappa > 0.0


@dataclass(frozen=True)
class ParticleSpec:
    """The particle a workflow follows over λ (κ̄, C_r, L_r, R/h0: a State's fields and ranges):
    the base of the workflow specs, which add their λ range and how to solve."""
    kappa: float
    Cr: float = 0.0
    Lr: float = 0.1
    R_over_h0: float = 10.0

    def state(self, lam) -> State:
        """The particle's State at flow strength `lam`."""
        return State(lam=float(lam), kappa=self.kappa, Cr=self.Cr, Lr=self.Lr, R_over_h0=self.R_over_h0)

    def check_lams(self, top: str):
        """Check the λ range from the field `top` (strongest flow) down to lam_min, each in λ's
        range under its own name, and the particle (a State's ranges): ParameterError naming the field."""
        hi, lo = check_lam(top, getattr(self, top)), check_lam("lam_min", self.lam_min)
        if not lo < hi:
            raise ParameterError(f"lam_min={self.lam_min!r} is out of range; valid range: lam_min < {top} "
                                 f"= {getattr(self, top)!r} (from strong to weak flow)")
        self.state(hi)


@dataclass(frozen=True)
class PhysicalInputs:
    """SI inputs: viscosity eta [Pa s], sliding speed U [m/s], radius R [m],
    compression h0 [m], Young's modulus E [Pa] and Poisson ratio nu (or G_p
    [Pa] directly), permeability kappa [m²], repulsion c_r [Pa] and l_r [m]."""
    eta: float
    U: float
    R: float
    h0: float
    E: float | None = None
    nu: float = 0.5
    G_p: float | None = None
    kappa: float = 0.0
    c_r: float = 0.0
    l_r: float = 1e-9

    def __post_init__(self):
        for name in ("eta", "U", "R", "h0", "l_r"):
            _check(name, getattr(self, name), lambda v: v > 0, f"{name} > 0 (SI units)")
        for name in ("kappa", "c_r"):
            _check(name, getattr(self, name), lambda v: v >= 0, f"{name} >= 0 (SI units)")
        if (self.E is None) == (self.G_p is None):
            raise ParameterError("give exactly one of E (with nu) or G_p; valid: E > 0 and -1 < nu < 0.5, or G_p > 0")
        if self.E is not None:
            _check("E", self.E, lambda v: v > 0, "E > 0 Pa")
            _check("nu", self.nu, lambda v: -1 < v <= 0.5, "-1 < nu <= 0.5")
        else:
            _check("G_p", self.G_p, lambda v: v > 0, "G_p > 0 Pa")

    @property
    def Gp(self) -> float:
        """G_p = π E / (1 − ν²) [Pa]."""
        return self.G_p if self.G_p is not None else math.pi * self.E / (1.0 - self.nu**2)

    def state(self) -> State:
        return State(lam=6 * self.eta * self.U * self.R / (self.Gp * self.h0**2),
                     kappa=self.kappa / self.h0**2,
                     Cr=self.c_r * math.sqrt(self.R) / (self.Gp * math.sqrt(self.h0)),
                     Lr=self.l_r / self.h0,
                     R_over_h0=self.R / self.h0)

    @classmethod
    def from_state(cls, state: State, *, eta: float, G_p: float, h0: float) -> "PhysicalInputs":
        """The reverse map: given η, G_p and h0 (the state cannot fix them), recover U, R, κ, c_r, l_r."""
        R = state.R_over_h0 * h0
        return cls(eta=eta, U=state.lam * G_p * h0**2 / (6 * eta * R), R=R, h0=h0, G_p=G_p,
                   kappa=state.kappa * h0**2, c_r=state.Cr * G_p * math.sqrt(h0 / R),
                   l_r=state.Lr * h0)


@dataclass(frozen=True)
class Scales:
    """Physical units of the dimensionless fields for given SI inputs."""
    r0: float        # in-plane length [m]
    h0: float        # gap, deflection [m]
    P_c: float       # film pressure [Pa]
    V_c: float       # pore inflow velocity [m/s]
    F: float         # force [N]

    @classmethod
    def of(cls, p: PhysicalInputs) -> "Scales":
        return cls(r0=math.sqrt(p.R * p.h0), h0=p.h0,
                   P_c=6 * p.eta * p.U * math.sqrt(p.R) / p.h0**1.5,
                   V_c=p.U * math.sqrt(p.h0) / (2 * math.sqrt(p.R)),
                   F=6 * p.eta * p.R * p.U)


# -- a physical case file (CASE.toml) ------------------------------------------------------
# Every key of CASE.toml: its unit and accepted range, wide enough for any soft colloid
# (nm … mm, Pa … GPa) yet narrow enough to catch a value typed in the wrong unit (R = 220 for
# 220 nm; E = 50 for 50 kPa in a gel passes: the derived state is checked against RANGES too).
CASE_KEYS = {
    "eta": ("Pa s", lambda v: 1e-6 <= v <= 1e6, "1e-6 <= eta <= 1e6 Pa s"),
    "U": ("m/s", lambda v: 0 < v <= 1e3, "0 < U <= 1e3 m/s"),
    "R": ("m", lambda v: 1e-10 <= v <= 1.0, "1e-10 <= R <= 1 m"),
    "h0": ("m", lambda v: 1e-12 <= v <= 0.1, "1e-12 <= h0 <= 0.1 m, below R"),
    "E": ("Pa", lambda v: 1e-3 <= v <= 1e12, "1e-3 <= E <= 1e12 Pa"),
    "nu": ("", lambda v: -1 < v <= 0.5, "-1 < nu <= 0.5"),
    "G_p": ("Pa", lambda v: 1e-3 <= v <= 1e13, "1e-3 <= G_p <= 1e13 Pa"),
    "kappa": ("m²", lambda v: 0 <= v <= 1e-4, "0 <= kappa <= 1e-4 m²"),
    "c_r": ("Pa", lambda v: 0 <= v <= 1e13, "0 <= c_r <= 1e13 Pa"),
    "l_r": ("m", lambda v: 1e-13 <= v <= 0.1, "1e-13 <= l_r <= 0.1 m"),
}


@dataclass(frozen=True)
class Case:
    """A physical case read from CASE.toml (``read_case``): the ``PhysicalInputs`` fields in SI,
    the sliding speed U [m/s] and repulsion amplitude c_r [Pa] None where the command computes
    them (sticking speed, critical repulsion); l_r [m] None only without repulsion (c_r = 0)."""
    eta: float
    R: float
    h0: float
    Gp: float                 # π E / (1 − ν²) [Pa]
    kappa: float
    l_r: float | None
    U: float | None = None
    c_r: float | None = None
    source: str = "CASE.toml"
    given: tuple = ()          # the keys as written in the file, in order

    # dimensionless groups as functions of the quantity a command may scan
    def lam_of(self, U: float) -> float:
        """λ = 6 η U R / (G_p h0²) for a speed U [m/s]."""
        return 6 * self.eta * U * self.R / (self.Gp * self.h0**2)

    def U_of(self, lam: float) -> float:
        """The speed U [m/s] of a flow strength λ."""
        return lam * self.Gp * self.h0**2 / (6 * self.eta * self.R)

    @property
    def elastic_pressure(self) -> float:
        """G_p (h0/R)^{1/2} [Pa]: the unit of P_r, C_r and the film load λP."""
        return self.Gp * math.sqrt(self.h0 / self.R)

    def Cr_of(self, c_r: float) -> float:
        return c_r / self.elastic_pressure

    def c_r_of(self, Cr: float) -> float:
        """The repulsion amplitude c_r [Pa] of a dimensionless C_r."""
        return Cr * self.elastic_pressure

    @property
    def Lr(self) -> float:
        return 0.1 if self.l_r is None else self.l_r / self.h0

    def groups(self) -> dict:
        """The dimensionless numbers this case fixes (lam without U, Cr without c_r left out),
        each checked against RANGES."""
        out = {"kappa": self.kappa / self.h0**2, "R_over_h0": self.R / self.h0}
        if self.U is not None:
            out["lam"] = self.lam_of(self.U)
        if self.c_r is not None:
            out["Cr"] = self.Cr_of(self.c_r)
        if self.l_r is not None:
            out["Lr"] = self.Lr
        formula = {"lam": "6 eta U R/(G_p h0²)", "kappa": "kappa/h0²", "Cr": "c_r R^1/2/(G_p h0^1/2)",
                   "Lr": "l_r/h0", "R_over_h0": "R/h0"}
        for name, ok, valid in RANGES:
            if name in out and not ok(out[name]):
                raise ParameterError(f"{self.source}: its dimensionless {name} {formula[name]} is "
                                     f"{out[name]:.4g}, outside the model's range {valid}")
        return out

    def state(self, lam: float | None = None, Cr: float | None = None) -> State:
        """The dimensionless State (λ from U unless given, C_r from c_r unless given)."""
        g = self.groups()
        lam = g.get("lam") if lam is None else lam
        Cr = g.get("Cr", 0.0) if Cr is None else Cr
        return State(lam=lam, kappa=g["kappa"], Cr=Cr, Lr=self.Lr, R_over_h0=g["R_over_h0"])

    def inputs(self) -> PhysicalInputs:
        """The full PhysicalInputs (needs U and c_r)."""
        return PhysicalInputs(eta=self.eta, U=self.U, R=self.R, h0=self.h0, G_p=self.Gp, kappa=self.kappa,
                              c_r=self.c_r or 0.0, l_r=self.l_r if self.l_r is not None else 0.1 * self.h0)

    def scales(self) -> dict:
        """r0, h0 [m], the elastic pressure G_p (h0/R)^{1/2} [Pa] and, with U, P_c [Pa],
        V_c [m/s], the force unit 6 η R U [N], the flux unit V_c r0² [m³/s] (docs/formulation.md §1)."""
        out = {"r0": math.sqrt(self.R * self.h0), "h0": self.h0, "elastic_pressure": self.elastic_pressure}
        if self.U is not None:
            s = Scales.of(self.inputs())
            out.update(P_c=s.P_c, V_c=s.V_c, F=s.F, Q=s.V_c * s.r0**2)
        return out

    def si_observables(self, H_min, F_D, F_L, Q) -> dict:
        """A state's observables in SI: H_min [m], F_D, F_L [N], Q [m³/s], the scales and inputs."""
        s = self.scales()
        return {"H_min": H_min * s["h0"], "F_D": F_D * s["F"], "F_L": F_L * s["F"], "Q": Q * s["Q"],
                "scales": s, "inputs": self.as_dict()}

    def as_dict(self) -> dict:
        """The inputs in SI as the file gave them (for the outputs' ``si`` blocks)."""
        return {"eta": self.eta, "U": self.U, "R": self.R, "h0": self.h0, "G_p": self.Gp,
                "kappa": self.kappa, "c_r": self.c_r, "l_r": self.l_r, "source": self.source}


SCALE_UNITS = {"r0": "m", "h0": "m", "elastic_pressure": "Pa", "P_c": "Pa", "V_c": "m/s", "F": "N", "Q": "m³/s"}


def read_case(path, optional=(), name: str | None = None, repulsion: bool = False) -> Case:
    """Read a physical case: a TOML file whose top-level keys are the ``PhysicalInputs``
    fields in SI (``CASE_KEYS``): eta, U, R, h0, E and nu (or G_p), kappa, c_r, l_r. Required:
    every key but those in `optional` (of U, c_r) and nu (0.5 when absent: an incompressible
    gel); l_r only when c_r > 0 or `repulsion` (the critical repulsion depends on its length).
    A missing, unknown or non-numeric key, a value outside its SI range, or a derived group
    outside ``RANGES`` raises ParameterError naming the file and the key (`name` labels it)."""
    import tomllib
    src = name or str(path)
    with open(path, "rb") as f:               # OSError (missing file): the caller's one line
        try:
            raw = tomllib.load(f)
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ParameterError(f"{src} is not valid TOML ({e})") from None
    keys = ", ".join(CASE_KEYS)
    unknown = [k for k in raw if k not in CASE_KEYS]
    if unknown:
        raise ParameterError(f"{src}: unknown key {unknown[0]!r}; valid keys (SI): {keys}")
    vals = {}
    for k, v in raw.items():
        unit, ok, valid = CASE_KEYS[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ParameterError(f"{src}: {k} = {v!r} is not a number; give it in {unit or 'units of 1'}, "
                                 f"valid range {valid}")
        if not math.isfinite(v) or not ok(float(v)):
            raise ParameterError(f"{src}: {k} = {v!r} is out of range; valid range {valid}"
                                 + (f" (SI: {unit})" if unit else ""))
        vals[k] = float(v)
    if ("E" in vals) == ("G_p" in vals):
        raise ParameterError(f"{src}: give exactly one of E [Pa] (with nu, default 0.5) or G_p [Pa] "
                             f"= pi E/(1 - nu²); it has {'both' if 'E' in vals else 'neither'}")
    if "nu" in vals and "G_p" in vals:
        raise ParameterError(f"{src}: nu acts with E only (G_p already holds it); remove nu or give E")
    required = [k for k in ("eta", "U", "R", "h0", "kappa", "c_r") if k not in optional]
    c_r = vals.get("c_r")
    if (c_r is not None and c_r > 0) or repulsion:
        required.append("l_r")
    missing = [k for k in required if k not in vals]
    if missing:
        k = missing[0]
        raise ParameterError(f"{src}: missing key {k} [{CASE_KEYS[k][0] or '1'}] (required: "
                             f"{', '.join(required)}; E or G_p)")
    if vals["h0"] >= vals["R"]:
        raise ParameterError(f"{src}: h0 = {vals['h0']:g} m is not below R = {vals['R']:g} m; valid: h0 < R "
                             "(h0 is the indentation of the particle into the wall)")
    Gp = vals.get("G_p") or math.pi * vals["E"] / (1 - vals.get("nu", 0.5)**2)
    case = Case(eta=vals["eta"], R=vals["R"], h0=vals["h0"], Gp=Gp, kappa=vals["kappa"],
                l_r=vals.get("l_r"), U=vals.get("U"), c_r=c_r, source=src, given=tuple(raw))
    case.groups()                             # the dimensionless ranges, before any work
    return case
