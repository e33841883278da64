"""Shipped cap meshes: the presets' meshes come with the package (the same
tetrahedra on every stack), are what the generator makes on the gmsh that made
them, and nothing else is read from the package."""
import filecmp
import tomllib

import gmsh
import pytest

from fem_slip.model.porous.meshes import CapMeshSpec, cap_mesh_file, generate, mesh_name, shipped_mesh
from fem_slip.storage import preset_dir

CAPS = preset_dir() / "caps"
MANIFEST = tomllib.loads((CAPS / "MANIFEST.toml").read_text())
PRESETS = [(p, g) for g in ("halfspace", "sphere") for p in ("coarse", "default", "fine")]


def test_every_preset_ships_its_mesh_and_nothing_else_ships():
    listed = {k for k, v in MANIFEST.items() if isinstance(v, dict)}
    wanted = {mesh_name(CapMeshSpec.preset(p, geometry=g)) for p, g in PRESETS}
    on_disk = {f.name for f in CAPS.glob("*.msh")}
    assert listed == wanted == on_disk, (listed ^ wanted) | (wanted ^ on_disk)
    for name in listed:
        spec = CapMeshSpec.preset(MANIFEST[name]["preset"], geometry=MANIFEST[name]["geometry"])
        assert mesh_name(spec) == name, f"{name} is listed for a preset whose mesh is {mesh_name(spec)}"


def test_preset_meshes_are_read_from_the_package_not_generated(tmp_path, monkeypatch):
    monkeypatch.setenv("FEM_SLIP_CACHE", str(tmp_path))
    spec = CapMeshSpec.preset("coarse")
    assert cap_mesh_file(spec) == CAPS / mesh_name(spec)
    assert not any(tmp_path.iterdir()), "a shipped preset mesh must not be regenerated into the cache"
    other = CapMeshSpec(radius=5.0, h_fine=1.0, r_fine=2.0, h_far=2.5, grading=2.0)
    assert shipped_mesh(other) is None
    assert cap_mesh_file(other).parent == tmp_path


@pytest.mark.skipif(gmsh.__version__ != MANIFEST["gmsh"],
                    reason=f"the shipped meshes were made by gmsh {MANIFEST['gmsh']}; this is {gmsh.__version__}")
@pytest.mark.parametrize("geometry", ["halfspace", "sphere"])
def test_shipped_meshes_are_what_the_generator_makes(tmp_path, geometry):
    spec = CapMeshSpec.preset("coarse", geometry=geometry)
    generate(spec, tmp_path / "fresh.msh")
    assert filecmp.cmp(tmp_path / "fresh.msh", CAPS / mesh_name(spec), shallow=False), (
        f"meshes/caps/{mesh_name(spec)} is stale: run `make cap-meshes` on gmsh {MANIFEST['gmsh']}")


def test_a_pore_flow_map_is_keyed_by_its_mesh_file(tmp_path, monkeypatch):
    """A cached map reduced on one gmsh's tetrahedra is never reused for another's."""
    from fem_slip.model.porous.meshes import mesh_digest
    monkeypatch.setenv("FEM_SLIP_CACHE", str(tmp_path))
    spec = CapMeshSpec(radius=3.0, h_fine=0.9, r_fine=1.5, h_far=1.8, grading=1.5)
    path = cap_mesh_file(spec)
    before = mesh_digest(spec)
    generate(CapMeshSpec(radius=3.0, h_fine=0.7, r_fine=1.5, h_far=1.8, grading=1.5), path)
    assert mesh_digest(spec) != before
