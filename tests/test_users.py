"""Users' side of the outputs: files readable by others (the umask), pictures
without empty maps or overlapping colour-bar text, physical (SI) units in and
out, limits on memory and time, progress reports."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


def _cli(*args, env=None, cwd=None):
    return subprocess.run([sys.executable, "-m", "fem_slip", *args], capture_output=True, text=True, env=env,
                          cwd=cwd)


def _one_line_refusal(p, *words):
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stdout + p.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


# -- readable outputs -----------------------------------------------------------------------
@pytest.mark.parametrize("mask", [0o022, 0o027, 0o077])
def test_atomic_write_gives_the_umask_mode(tmp_path, mask):
    from fem_slip.storage import atomic_write
    old = os.umask(mask)
    try:
        atomic_write(tmp_path / "a.json", "{}")
        atomic_write(tmp_path / "b.npz", lambda f: np.savez(f, x=np.zeros(2)))
    finally:
        os.umask(old)
    for name in ("a.json", "b.npz"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~mask, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.npz"], "no temporary left"


def test_solve_outputs_are_readable_by_others(tmp_path):
    out = tmp_path / "d"
    p = subprocess.run([sys.executable, "-c", "import os, sys; os.umask(0o022); from fem_slip.cli import main; "
                        f"sys.exit(main(['solve', '--lam', '0.1', '--preset', 'coarse', '--out', {str(out)!r}, "
                        "'--vtk']))"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    for name in ("result.json", "fields.npz", "film.vtu", "film.units.json"):
        assert (out / name).stat().st_mode & 0o777 == 0o644, name


# -- pictures -------------------------------------------------------------------------------
def _fields(zero=("P_r", "V")):
    X = np.linspace(-3, 3, 41)
    XX, YY = np.meshgrid(X, X, indexing="ij")
    f = {"X": X, "Y": X.copy(), "P": np.exp(-XX**2 - YY**2) * XX, "H": 1 + XX**2 + YY**2,
         "U_Z": np.exp(-XX**2 - YY**2), "P_r": np.exp(-(XX + 1)**2 - YY**2), "V": -XX * np.exp(-XX**2 - YY**2)}
    for k in zero:
        f[k] = np.zeros_like(XX)
    return f


def _panel_colours(png, row, col):
    """Distinct colours in the map area of panel (row, col) of film_fields.png
    (2 × 3 panels; the caption strip and the colour bar excluded)."""
    import matplotlib.image as mpimg
    img = mpimg.imread(png)[..., :3]
    h, w = img.shape[0] // 2, img.shape[1] // 3
    block = img[row * h + h // 8: row * h + (3 * h) // 4, col * w + w // 8: col * w + (7 * w) // 8]
    return len(np.unique((block * 255).astype(np.uint8).reshape(-1, 3), axis=0)), float(block.mean())


@pytest.mark.filterwarnings("ignore")
def test_identically_zero_fields_get_no_map(tmp_path):
    pytest.importorskip("pyvista")
    from fem_slip.io.render import film_pictures
    film_pictures(_fields(zero=()), tmp_path / "all")
    film_pictures(_fields(), tmp_path / "zero")
    n_all, _ = _panel_colours(tmp_path / "all" / "film_fields.png", 1, 0)     # P_r drawn
    n_zero, mean = _panel_colours(tmp_path / "zero" / "film_fields.png", 1, 0)
    assert n_all > 30, "P_r is drawn when it is not zero"
    assert n_zero <= 2 and mean > 0.95, "no (uniformly coloured) map for an identically zero P_r"
    for col in range(3):                                                       # P, H, U_Z still drawn
        assert _panel_colours(tmp_path / "zero" / "film_fields.png", 0, col)[0] > 30
