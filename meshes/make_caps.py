"""Regenerate the shipped cap meshes of the presets (meshes/caps/) and their
MANIFEST.toml with this machine's gmsh: `make cap-meshes`.

Run it on the reference stack (Debian 12's gmsh) after changing a cap preset
or the mesh generator; on another gmsh the tetrahedra, and so the permeable
pins, change."""
from pathlib import Path

import gmsh

from fem_slip.model.porous.meshes import CapMeshSpec, generate, mesh_name

HERE = Path(__file__).resolve().parent
PRESETS, GEOMETRIES = ("coarse", "default", "fine"), ("halfspace", "sphere")


def main():
    out = HERE / "caps"
    out.mkdir(exist_ok=True)
    for old in out.glob("*.msh"):
        old.unlink()
    lines = ["# Cap meshes of the presets, shipped so that every stack reads the same tetrahedra.",
             "# Made by `make cap-meshes` (meshes/make_caps.py) with the gmsh below;",
             "# tests/test_meshes.py checks that list and files agree, and regenerates them on that gmsh.",
             f'gmsh = "{gmsh.__version__}"', ""]
    for geometry in GEOMETRIES:
        for preset in PRESETS:
            spec = CapMeshSpec.preset(preset, geometry=geometry)
            generate(spec, out / mesh_name(spec))
            lines += [f'["{mesh_name(spec)}"]', f'preset = "{preset}"', f'geometry = "{geometry}"', ""]
            print("wrote", out / mesh_name(spec))
    (out / "MANIFEST.toml").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
