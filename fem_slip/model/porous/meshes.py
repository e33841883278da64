"""gmsh meshes of the particle cap Ω₃ for the pore-flow problem (P).

Lengths in r0 (the film's X, Y scale). Only the half y ≥ 0 is meshed (the
problem is symmetric in Y; y = 0 carries the natural zero-flux condition).
Physical groups:

    volume 1 : the cap,
    surface 1 (BASE): the surface facing the wall, where p = P (film pressure),
    surface 2 (FAR) : the far boundary (condition chosen in `fem_map.py`),
    surface 3 (SYMMETRY): y = 0 (natural condition; not used explicitly).

Geometries:
  * ``halfspace`` – the half ball {|x| < R_cap, z > 0} of the BEM's half-space,
    with the flat base z = 0 (a half disk here);
  * ``sphere`` – the particle itself, a ball of radius R_s = sqrt(R/h0) [r0]
    touching the base plane: lower hemisphere BASE (the film pressure at the
    projected (X, Y)), upper hemisphere FAR (bulk fluid, p = 0).

The mesh size is h_fine within r_fine of the contact (where the film pressure
varies), growing linearly to h_far over `grading` (gmsh Distance → Threshold
field). Meshes are keyed by all their parameters. The presets' meshes ship
with the package (``meshes/caps/``, ``MANIFEST.toml``): gmsh 4.8 (Debian 12)
and 4.13 (Debian 13) make tetrahedra different enough to move a permeable
state's H_min by 0.5 % on the coarse cap, so every stack reads the same files.
Any other mesh is generated into the on-disk cache (``storage.cache_dir()``).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ...fem import backend as fx
from ...storage import cache_dir, preset_dir

BASE, FAR, SYMMETRY = 1, 2, 3
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CapMeshSpec:
    geometry: str = "halfspace"     # "halfspace" | "sphere"
    radius: float = 12.0            # cap radius R_cap (halfspace) [r0]
    sphere_radius: float = 10.0**0.5  # R_s = sqrt(R/h0) (sphere) [r0]
    h_fine: float = 0.15            # mesh size on the base near the contact [r0]
    r_fine: float = 3.0             # radius of the fine region [r0]
    h_far: float = 3.0              # mesh size far away [r0]
    grading: float = 8.0            # distance over which the size grows [r0]

    def __post_init__(self):
        if self.geometry not in ("halfspace", "sphere"):
            raise ValueError(f"geometry={self.geometry!r} is unknown; valid: halfspace, sphere")
        for name in ("radius", "sphere_radius", "h_fine", "r_fine", "h_far", "grading"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r} must be finite and > 0")

    @classmethod
    def preset(cls, name: str, geometry: str = "halfspace", **overrides) -> "CapMeshSpec":
        with open(preset_dir() / "cap_presets.toml", "rb") as f:
            presets = tomllib.load(f)
        if name not in presets:
            raise ValueError(f"preset={name!r} is unknown; valid presets: {', '.join(presets)}")
        return cls(geometry=geometry, **{**presets[name], **overrides})

    def key(self) -> str:
        return hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


def mesh_name(spec: CapMeshSpec) -> str:
    return f"{spec.geometry}-{spec.key()}.msh"


def shipped_mesh(spec: CapMeshSpec) -> Path | None:
    """The .msh shipped with the package for `spec` (a preset's), or None."""
    path = preset_dir() / "caps" / mesh_name(spec)
    return path if path.exists() else None


def cap_mesh_file(spec: CapMeshSpec) -> Path:
    """Path of the .msh for `spec`: the shipped one, else the cached one (generated if needed)."""
    shipped = shipped_mesh(spec)
    if shipped is not None:
        return shipped
    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / mesh_name(spec)
    if not path.exists():
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.msh")   # per process: no race
        generate(spec, tmp)
        tmp.replace(path)            # atomic: a killed run leaves no half file
    return path


def generate(spec: CapMeshSpec, path: Path):
    """Mesh `spec` with gmsh into `path` (deterministic for one gmsh version)."""
    import gmsh
    gmsh.initialize(["-noenv"])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("cap")
        occ = gmsh.model.occ
        big = 4.0 * max(spec.radius, spec.sphere_radius)
        if spec.geometry == "halfspace":
            ball = occ.addSphere(0, 0, 0, spec.radius)
            # keep z > 0 and y > 0
            box = occ.addBox(-big, 0, 0, 2 * big, big, big)
            vols, _ = occ.intersect([(3, ball)], [(3, box)])
        else:
            Rs = spec.sphere_radius
            ball = occ.addSphere(0, 0, Rs, Rs)
            box = occ.addBox(-big, 0, -big, 2 * big, big, 2 * big)
            vols, _ = occ.intersect([(3, ball)], [(3, box)])
            # split at the equator: the lower hemisphere faces the film (BASE)
            cut = occ.addBox(-big, 0, -big, 2 * big, big, big + Rs)
            vols, _ = occ.fragment(vols, [(3, cut)])
            occ.synchronize()
            inside = [(d, t) for d, t in gmsh.model.getEntities(3)
                      if np.sum((np.array(occ.getCenterOfMass(d, t)) - [0, 0, Rs]) ** 2) < Rs**2]
            occ.remove([e for e in gmsh.model.getEntities(3) if e not in inside], recursive=True)
            vols = inside
        occ.synchronize()
        vol_tags = [t for _, t in vols]
        base, far, sym = [], [], []
        for dim, tag in gmsh.model.getBoundary(vols, oriented=False):
            com = occ.getCenterOfMass(dim, tag)
            if abs(com[1]) < 1e-9 * big:
                sym.append(tag)
            elif spec.geometry == "halfspace" and abs(com[2]) < 1e-9 * big:
                base.append(tag)
            elif spec.geometry == "sphere" and com[2] < spec.sphere_radius:
                base.append(tag)
            else:
                far.append(tag)
        gmsh.model.addPhysicalGroup(3, vol_tags, 1)
        gmsh.model.addPhysicalGroup(2, base, BASE)
        gmsh.model.addPhysicalGroup(2, far, FAR)
        gmsh.model.addPhysicalGroup(2, sym, SYMMETRY)
        # size field: fine near the contact point (0, 0, 0), coarse far away
        fd = gmsh.model.mesh.field.add("Distance")
        pt = occ.addPoint(0, 0, 0)
        occ.synchronize()
        gmsh.model.mesh.field.setNumbers(fd, "NodesList", [pt])
        ft = gmsh.model.mesh.field.add("Threshold")
        gmsh.model.mesh.field.setNumber(ft, "InField", fd)
        gmsh.model.mesh.field.setNumber(ft, "SizeMin", spec.h_fine)
        gmsh.model.mesh.field.setNumber(ft, "SizeMax", spec.h_far)
        gmsh.model.mesh.field.setNumber(ft, "DistMin", spec.r_fine)
        gmsh.model.mesh.field.setNumber(ft, "DistMax", spec.r_fine + spec.grading)
        gmsh.model.mesh.field.setAsBackgroundMesh(ft)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.Algorithm3D", 1)     # Delaunay
        gmsh.model.mesh.generate(3)
        gmsh.write(str(path))
    finally:
        gmsh.finalize()


def mesh_digest(spec: CapMeshSpec) -> str:
    """A short hash of the .msh file's content, the key of a map reduced on this mesh (another
    gmsh makes other tetrahedra from the same spec)."""
    return hashlib.sha1(cap_mesh_file(spec).read_bytes()).hexdigest()[:12]


def read_cap_mesh(spec: CapMeshSpec):
    """(mesh, cell_tags, facet_tags) of the cached cap mesh (serial); an unreadable cached file
    (truncated, corrupt) is logged, regenerated and read again."""
    path = cap_mesh_file(spec)
    try:
        return fx.read_gmsh(path)
    except Exception as e:           # gmsh raises plain Exceptions for unreadable files
        if path == shipped_mesh(spec):
            raise RuntimeError(f"the shipped cap mesh {path} is unreadable ({e}): a broken installation") from e
        log.warning("cached cap mesh %s is unreadable (%s); regenerating it", path, e)
        path.unlink(missing_ok=True)
        return fx.read_gmsh(cap_mesh_file(spec))
