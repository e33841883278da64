# # A microgel in physical units: when does it stick, and what repulsion keeps it slipping?
#
# An experimentalist's question, in metres, pascals and m/s: a swollen
# PNIPAM-type microgel in water slides along a glass wall. Below which speed
# does it stick to the wall (at a neutral wall, e.g. at high salt where the
# double layers are screened)? And how strong must the wall's repulsion be to
# keep it slipping at every speed — is the double-layer repulsion at 1 mM
# salt enough?
#
# The case is a CASE.toml of SI values (written below); `fem-slip scales`
# shows its dimensionless state, `stick-point --si` gives the sticking speed
# U_s [m/s] and `critical --si` the critical repulsion amplitude c_r* [Pa].
#
# Parameters, and where they come from:
#
# * η = 0.89 mPa s: water at 25 °C (CRC Handbook of Chemistry and Physics).
# * E = 50 kPa, ν = 0.5: swollen PNIPAM microgels have Young's moduli of
#   tens to hundreds of kPa by AFM indentation and micromechanics
#   (Hashmi & Dufresne, Soft Matter 5, 3682 (2009); Burmistrova et al.,
#   Colloid Polym. Sci. 289, 613 (2011)); 50 kPa is an illustrative value in
#   that range, ν = 0.5 the incompressible (undrained) limit.
# * R = 500 nm: a typical swollen radius (illustrative).
# * h0 = 50 nm: the indentation into the wall, set by the load; illustrative,
#   chosen at the study's R/h0 = 10.
# * κ = 2.5e-18 m²: illustrative, of the order ξ² for a polymer mesh size ξ
#   of a nanometre or two (κ̄ = κ/h0² = 1e-3, inside the study's range).
# * l_r = 9.6 nm: the Debye length of a 1 mM 1:1 electrolyte, 0.304 nm/√(I/M)
#   (Israelachvili, Intermolecular and Surface Forces, 3rd ed., ch. 14).
# * c_r = 64 kT n γ² with γ = tanh(e ψ0/4kT): the weak-overlap double-layer
#   pressure between two like surfaces, P = c_r exp(−D/l_r) (same chapter),
#   for n = 1 mM and a surface potential ψ0 = −50 mV (illustrative).
#
# Run: `.venv/bin/python demos/microgel_in_si_units.py --out out/microgel`
# (about two minutes; `--levels coarse` for a quick look).

import argparse
import json
import math
from pathlib import Path

from fem_slip.cli import main as fem_slip

parser = argparse.ArgumentParser(
    description="A microgel in SI units: at which speed does it stick to a neutral wall, and how strong must "
                "the wall repulsion be to keep it slipping (stick-point and critical with --si).",
    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
parser.add_argument("--levels", default="coarse,default",
                    help="stick-point resolution levels: film presets, coarsest first (comma list)")
parser.add_argument("--preset", default="coarse", help="film grid preset of critical's branch ends (coarse, default, fine)")
parser.add_argument("--out", default="out/microgel", help="output directory (the two CASE.toml files, stick/, critical/, answer.json)")
args = parser.parse_args()
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

# ## The case, in SI
#
# The double-layer amplitude from its formula: kT at 25 °C, n the number
# density of each ion at 1 mM.
kT = 1.380649e-23 * 298.15                      # J
n = 1e-3 * 1e3 * 6.02214076e23                  # 1 mM → ions per m³
gamma = math.tanh(1.602176634e-19 * 0.050 / (4 * kT))
c_r = 64 * kT * n * gamma**2                    # Pa
case = {"eta": 0.89e-3, "R": 500e-9, "h0": 50e-9, "E": 50e3, "nu": 0.5, "kappa": 2.5e-18, "l_r": 9.6e-9}
neutral = out / "microgel_neutral.toml"         # high salt: no repulsion
neutral.write_text("".join(f"{k} = {v!r}\n" for k, v in {**case, "c_r": 0.0}.items()))
salt = out / "microgel_1mM.toml"                # 1 mM: the double-layer repulsion
salt.write_text("".join(f"{k} = {v!r}\n" for k, v in {**case, "c_r": c_r}.items()))
print(f"double-layer amplitude at 1 mM, psi0 = -50 mV: c_r = {c_r:.4g} Pa, l_r = 9.6 nm")

# ## Its dimensionless state and scales
assert fem_slip(["scales", str(salt)]) == 0

# ## 1. At which speed does it stick at a neutral wall?
#
# The solution branch is followed from strong flow down to where the gap
# closes (contact) or the branch turns (fold): λ_s, converted to U_s.
assert fem_slip(["stick-point", "--si", str(neutral), "--levels", args.levels, "--lam-min", "1e-3",
                 "--out", str(out / "stick")]) == 0
stick = json.loads((out / "stick" / "stick.json").read_text())

# ## 2. How strong must the repulsion be to keep it slipping?
#
# The critical repulsion C_r* (the branch ends, bisected in C_r) as c_r* in
# Pa at the case's l_r; critical.json says whether the 1 mM double layer is
# above it.
# (`--jobs 1`: one C_r at a time in this process; `--jobs N` evaluates N at once,
# the same bisection and the same critical.json)
assert fem_slip(["critical", "--si", str(salt), "--preset", args.preset, "--no-check-sweeps", "--jobs", "1",
                 "--out", str(out / "critical")]) == 0
crit = json.loads((out / "critical" / "critical.json").read_text())

answer = {"U_s_m_per_s": stick["si"]["U_s"], "lambda_s": stick["lambda_s"], "stick_status": stick["status"],
          "c_r_star_Pa": crit["si"]["c_r_star"], "c_r_star_error_Pa": crit["si"]["c_r_star_error"],
          "c_r_1mM_Pa": c_r, "keeps_slipping_at_1mM": crit["si"]["keeps_slipping"]}
(out / "answer.json").write_text(json.dumps(answer, indent=1))
U_s = "never (it slips)" if answer["U_s_m_per_s"] is None else f"below {answer['U_s_m_per_s'] * 1e3:.3g} mm/s"
print(f"\nanswer   at a neutral wall the microgel sticks {U_s};\n"
      f"         it keeps slipping at every speed if c_r > {answer['c_r_star_Pa']:.3g} Pa "
      f"(± {answer['c_r_star_error_Pa']:.2g}); the 1 mM double layer gives {c_r:.3g} Pa: "
      f"{'enough' if answer['keeps_slipping_at_1mM'] else 'not enough'}")
print(f"wrote    {out / 'answer.json'}")
