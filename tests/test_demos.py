"""Every demo runs end to end on a small preset (as dolfinx's demo/test.py
does), so none can rot: exit code 0 and the files it promises."""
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


def test_every_demo_is_tested():
    assert sorted(p.name for p in DEMOS.glob("*.py")) == sorted(CASES)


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
