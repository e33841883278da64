"""Every demo runs end to end on a small preset (as dolfinx's demo/test.py
does), so none can rot: exit code 0, the files it promises, and a number it
prints equal to its pinned value (as scikit-fem's tests/test_examples.py
does), so a demo that computes the wrong thing fails."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

DEMOS = Path(__file__).resolve().parent.parent / "demos"
CASES = {
    "impermeable_repulsive_wall.py": (["--preset", "coarse"], ["profiles.png", "neutral/result.json",
                                                               "repulsive/film.vtu", "repulsive/surface.png"]),
    "cross_validate_bem.py": (["--preset", "coarse"], ["P_V_fem_bem.png", "fem/pore.vtu", "bem/fields.npz"]),
    "permeable_neutral_wall.py": (["--preset", "coarse", "--n", "6"], ["P_V_profiles.png", "pictures/pore.png",
                                                                      "pictures/film_fields.png"]),
    "slip_stick_map.py": (["--preset", "coarse", "--n", "6", "--Cr", "0,1"],
                          ["regime_map.png", "regime_map.csv", "regime_map_boundary.csv", "state_deflection.png"]),
    "microgel_in_si_units.py": (["--levels", "coarse"], ["answer.json", "stick/stick.json",
                                                         "critical/critical.json", "microgel_1mM.toml"]),
}

# What each demo prints, pinned to its value on the arguments above: (what, pattern of the printed
# line, pinned value, tolerance relative to it). Each tolerance is a few times the rounding of the
# printed digits (≤ 4e-5 relative for 5-6 digits, 4e-4 for c_r*'s 4), far below any change of the
# model or the solver. The same states elsewhere: tests/test_pins.py (F_D 10.598956913 on coarse),
# docs/validation.md and docs/workflows.md (λ_s 0.12879 κ̄ = 1.03e-3 coarse FEM P1, 0.16033 κ̄ =
# 2.07e-3 coarse BEM), tests/test_sweep.py (0.160328).
PINS = {
    "impermeable_repulsive_wall.py": [("F_D of the neutral state", r"^neutral +C_r=0 +converged:.* F_D=(\S+)",
                                       10.5990, 1e-4)],
    "cross_validate_bem.py": [("H_min of the BEM state", r"^BEM: converged,.* H_min=(\S+)", 0.157659, 1e-4)],
    "permeable_neutral_wall.py": [("λ_s of the sweep's branch end", r"^sticking point λ_s = (\S+) \(contact",
                                   0.12879, 2e-4)],
    "slip_stick_map.py": [("λ_s of the C_r = 0 branch", r"^C_r=0 +branch: contact at λ_s=(\S+)$", 0.16033, 2e-4)],
    "microgel_in_si_units.py": [("λ_s at the neutral wall", r"^stick +contact: lambda_s = (\S+),", 0.127744, 1e-4),
                                ("c_r* [Pa]", r"^si +c_r\* = (\S+) ±", 1.218e4, 2e-3)],
}


def test_every_demo_is_tested():
    assert sorted(p.name for p in DEMOS.glob("*.py")) == sorted(CASES) == sorted(PINS)


@pytest.mark.parametrize("demo", sorted(CASES))
def test_demo_help_describes_every_option(demo):
    """`--help` has a description and, for every option, what it means and its
    default (cross_validate_bem.py had neither)."""
    src = (DEMOS / demo).read_text()
    p = subprocess.run([sys.executable, str(DEMOS / demo), "--help"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    usage, _, rest = p.stdout.partition("\n\n")
    description = rest.split("\n\n")[0]
    assert len(description) > 40 and not description.startswith("options"), p.stdout
    options = [o for o in set(_OPTION.findall(src)) if o != "--help"]
    assert options, src
    text = " ".join(p.stdout.split())
    for opt in options:
        entry = text.split(f" {opt} ", 1)[1].split(" --", 1)[0]
        assert "(default:" in entry and len(entry) > 25, (opt, entry)


_OPTION = re.compile(r'add_argument\("(--[\w-]+)"')


@pytest.mark.parametrize("demo", sorted(CASES))
def test_demo_runs(demo, tmp_path):
    args, files = CASES[demo]
    p = subprocess.run([sys.executable, str(DEMOS / demo), *args, "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert not re.search(r"± \d\.\de-1\d", p.stdout), "an error bar of round-off: an exactly determined fit"
    for f in files:
        assert (tmp_path / f).stat().st_size > 0, f"{demo} did not write {f}"
    for what, pattern, pinned, rel in PINS[demo]:
        m = re.search(pattern, p.stdout, re.M)
        assert m, f"{demo} printed no line matching {pattern!r} ({what}):\n{p.stdout[-2000:]}"
        got = float(m.group(1))
        assert got == pytest.approx(pinned, rel=rel), (
            f"{demo}: {what} = {got:g}, pinned {pinned:g}; tolerance {rel:g} relative to the pinned value")


@pytest.mark.parametrize("demo, args, word", [
    ("impermeable_repulsive_wall.py", ["--Cr", "0"], "--Cr"),
    ("impermeable_repulsive_wall.py", ["--preset", "corse"], "auto"),
    ("cross_validate_bem.py", ["--kappa", "0"], "kappa"),
    ("permeable_neutral_wall.py", ["--kappa", "0"], "--kappa"),
    ("slip_stick_map.py", ["--Cr", "0,x"], "--Cr"),
    ("slip_stick_map.py", ["--Cr", "-1"], "Cr=-1"),
    ("slip_stick_map.py", ["--preset", "corse"], "corse"),
])
def test_demo_refuses_bad_arguments_in_one_line(demo, args, word, tmp_path):
    """Bad arguments: argparse's usage and one error line, exit 2, before any solve (no traceback)."""
    p = subprocess.run([sys.executable, str(DEMOS / demo), *args, "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    last = p.stderr.strip().splitlines()[-1]
    assert p.returncode == 2 and "Traceback" not in p.stderr and word in last, p.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").rglob("*.json")), "refused before solving"


def test_slip_stick_map_refuses_a_directory_of_other_sweeps(tmp_path):
    d = tmp_path / "o" / "Cr=0"
    d.mkdir(parents=True)
    (d / "sweep.json").write_text('{"args": {"n": 99}}')
    p = subprocess.run([sys.executable, str(DEMOS / "slip_stick_map.py"), "--Cr", "0", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "other arguments" in p.stderr.strip().splitlines()[-1], p.stderr
