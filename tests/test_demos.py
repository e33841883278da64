"""Every demo runs end to end on a small preset (as dolfinx's demo/test.py
does), so none can rot: exit code 0 and the files it promises."""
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
def test_demo_runs(demo, tmp_path):
    args, files = CASES[demo]
    p = subprocess.run([sys.executable, str(DEMOS / demo), *args, "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    for f in files:
        assert (tmp_path / f).stat().st_size > 0, f"{demo} did not write {f}"
