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
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ...fem import backend as fx
from ...storage import cache_dir, preset_dir, prune_cache, touch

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

    ALGORITHM_3D = 1                # Delaunay: the same tetrahedra on every run of one gmsh

    @property
    def h_min(self) -> float:
        return self.h_fine

    def key(self) -> str:
        return hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]

    def set_sizes(self, gmsh):
        """Size field: h_fine within r_fine of the contact point, growing linearly to h_far over
        `grading` (gmsh Distance → Threshold)."""
        occ = gmsh.model.occ
        fd = gmsh.model.mesh.field.add("Distance")
        pt = occ.addPoint(0, 0, 0)
        occ.synchronize()
        gmsh.model.mesh.field.setNumbers(fd, "NodesList", [pt])
        ft = gmsh.model.mesh.field.add("Threshold")
        gmsh.model.mesh.field.setNumber(ft, "InField", fd)
        gmsh.model.mesh.field.setNumber(ft, "SizeMin", self.h_fine)
        gmsh.model.mesh.field.setNumber(ft, "SizeMax", self.h_far)
        gmsh.model.mesh.field.setNumber(ft, "DistMin", self.r_fine)
        gmsh.model.mesh.field.setNumber(ft, "DistMax", self.r_fine + self.grading)
        gmsh.model.mesh.field.setAsBackgroundMesh(ft)


@dataclass(frozen=True, eq=False)
class FilmCapSpec:
    """A cap mesh that follows a refined (quadtree) film: the element size on the base is
    `factor` × the size of the film leaf beneath, graded at slope `rate` (size growth per unit
    distance) across the base, out of Ω₂ and up into the volume, capped at `h_far` [r0].

    The in-plane field is a raster over Ω₂ (spacing ≤ h0/8; a cell holds the smallest leaf it
    meets) of s(p) = min_q (factor · leaf(q) + rate · |p − q|), by one Euclidean distance
    transform per leaf size; beyond Ω₂ it grows from the root band's size s_b = factor · h0 at
    the same slope, and at height d above the base the size is s + rate · d. A gmsh size
    callback evaluates it (raster look-up), so the mesh is a function of the film grid's leaves
    and these parameters only; its key is their content hash."""
    raster: np.ndarray = field(repr=False)    # (nx, ny) graded base sizes over Ω₂ [r0]
    L: float = 3.0                  # film half-width [r0]
    h_root: float = 0.09375         # film root spacing h0 [r0]
    geometry: str = "halfspace"
    radius: float = 12.0            # R_cap (halfspace) [r0]
    sphere_radius: float = 10.0**0.5  # R_s (sphere) [r0]
    factor: float = 1.0
    rate: float = 0.3
    h_far: float = 3.0

    RASTER_DEPTH = 3                # raster spacing h0 / 2^3
    # base size / leaf size and the grading slope of the root level per Lagrange degree, the slope
    # falling as (h_f/h0)^(1/4) with the finest leaf h_f: the volume is refined with the film, so
    # the level-to-level estimate sees its error too (P1 at slope 0.3 is 0.5 % off in F_D, 0.1 at
    # 0.1; P2 at 0.3 within 6e-4 of 0.15 and of R_cap 48: benchmarks/results/pore_refined.md)
    FACTOR = {1: 1.0, 2: 2.0}
    RATE = {1: 0.2, 2: 0.3}
    # HXT: 3-6× faster than Delaunay on these graded meshes, but not repeatable run to run, so
    # the first mesh written for a key is the one every later run reads (``cap_mesh_file``)
    ALGORITHM_3D = 10

    RADIUS = 24.0
    # the far size: H_FAR, or FAR_PER_RADIUS × R_s on a sphere larger than H_FAR / FAR_PER_RADIUS
    # (33 r0, R/h0 > 1100): its far part lies ≥ R_s from the contact, where the graded size
    # (slope ~0.1) is larger still, and a 3 r0 cap would fill a ball of 100 r0 (R/h0 = 1e4)
    # with ~10⁶ tetrahedra
    H_FAR = 3.0
    FAR_PER_RADIUS = 0.09

    @classmethod
    def resolution(cls, degree: int, h_ratio: float = 1.0, geometry: str = "halfspace",
                   sphere_radius: float = 10.0**0.5, **overrides) -> dict:
        """The (factor, rate, radius, h_far) of a refined cap for Lagrange `degree` under a film
        whose finest leaf is h_ratio × the root spacing (h_far: ``H_FAR``, or on a large sphere of
        radius `sphere_radius` [r0] ``FAR_PER_RADIUS`` × it)."""
        h_far = max(cls.H_FAR, cls.FAR_PER_RADIUS * sphere_radius) if geometry == "sphere" else cls.H_FAR
        return {"factor": cls.FACTOR[degree], "rate": cls.RATE[degree] * h_ratio**0.25, "radius": cls.RADIUS,
                "h_far": h_far, **overrides}

    @classmethod
    def from_quadtree(cls, grid, geometry="halfspace", *, factor=1.0, rate=0.3, radius=12.0,
                      sphere_radius=10.0**0.5, h_far=3.0) -> "FilmCapSpec":
        from scipy.ndimage import distance_transform_edt
        if not grid.symmetric:
            raise ValueError("FilmCapSpec needs the symmetric half film grid (the cap is meshed for y >= 0)")
        R = cls.RASTER_DEPTH
        n0 = grid.n0
        raster = np.full((2 * n0 * 2**R, n0 * 2**R), np.inf)
        for d in np.unique(grid.depths):
            sel = grid.depths == d
            size = factor * grid.h0 / 2.0**d
            if d <= R:
                r = 2 ** (R - int(d))
                a = np.arange(r)
                ci = (grid.ii[sel] * r)[:, None, None] + a[None, :, None]
                cj = (grid.jj[sel] * r)[:, None, None] + a[None, None, :]
                ci, cj = np.broadcast_arrays(ci, cj)
            else:
                ci, cj = grid.ii[sel] >> (int(d) - R), grid.jj[sel] >> (int(d) - R)
            np.minimum.at(raster, (ci.ravel(), cj.ravel()), size)
        ds = grid.h0 / 2**R
        graded = raster.copy()
        for v in np.unique(raster):
            mask = raster <= v
            if mask.all():
                continue
            graded = np.minimum(graded, v + rate * ds * distance_transform_edt(~mask))
        return cls(np.minimum(graded, h_far), float(grid.L), float(grid.h0), geometry, float(radius),
                   float(sphere_radius), float(factor), float(rate), float(h_far))

    def __post_init__(self):
        if self.geometry not in ("halfspace", "sphere"):
            raise ValueError(f"geometry={self.geometry!r} is unknown; valid: halfspace, sphere")
        for name in ("L", "h_root", "radius", "sphere_radius", "factor", "rate", "h_far"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r} must be finite and > 0")

    VERSION = 1                     # bump when size() or the geometry changes: other meshes, other keys

    def key(self) -> str:
        """Hash of the content the mesh depends on (the radius of the other geometry excluded)."""
        h = hashlib.sha1(np.ascontiguousarray(self.raster, np.float64).tobytes())
        radius = self.radius if self.geometry == "halfspace" else self.sphere_radius
        h.update(json.dumps([self.VERSION, self.L, self.h_root, self.geometry, radius, self.factor,
                             self.rate, self.h_far, list(self.raster.shape)]).encode())
        return h.hexdigest()[:12]

    def __eq__(self, other):
        return isinstance(other, FilmCapSpec) and other.key() == self.key()

    def __hash__(self):
        return hash(self.key())

    @property
    def h_min(self) -> float:
        return float(self.raster.min())

    def size(self, x, y, z) -> float:
        """The mesh size at (x, y, z) [r0] (module docstring of the class)."""
        L, y = self.L, abs(y)
        if abs(x) <= L and y <= L:
            ds = self.h_root / 2**self.RASTER_DEPTH
            nx, ny = self.raster.shape
            s = self.raster[min(int((x + L) / ds), nx - 1), min(int(y / ds), ny - 1)]
        else:
            s = self.factor * self.h_root + self.rate * np.hypot(max(abs(x) - L, 0.0), max(y - L, 0.0))
        if self.geometry == "sphere":
            Rs = self.sphere_radius
            r2 = min(x * x + y * y, Rs * Rs)
            z = max(z - (Rs - (Rs * Rs - r2) ** 0.5), 0.0)
        return min(self.h_far, s + self.rate * max(z, 0.0))

    def set_sizes(self, gmsh):
        # gmsh 4.8 passes (dim, tag, x, y, z), 4.13 also the current size: accept both
        gmsh.model.mesh.setSizeCallback(lambda dim, tag, x, y, z, *rest: self.size(x, y, z))
        gmsh.option.setNumber("Mesh.MeshSizeMax", self.h_far)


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
        try:
            generate(spec, tmp)
            try:                     # atomic, and the first writer wins: concurrent runs read one mesh
                os.link(tmp, path)
            except FileExistsError:
                pass
            except OSError:          # a file system without hard links: atomic, the last writer wins
                tmp.replace(path)
        finally:                     # also when gmsh fails: no half file left behind
            tmp.unlink(missing_ok=True)
        prune_cache(directory, keep=(path,))    # the cache stays under its bound
    elif not touch(path):            # used now: the last the bound removes; pruned meanwhile: again
        return cap_mesh_file(spec)
    return path


def generate(spec, path: Path):
    """Mesh `spec` (a CapMeshSpec or FilmCapSpec) with gmsh into `path`: the same file on every
    run of one gmsh version for a CapMeshSpec (Delaunay), not for a FilmCapSpec (HXT)."""
    import gmsh
    gmsh.initialize(["-noenv"])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("cap")
        _cap_geometry(gmsh, spec)
        spec.set_sizes(gmsh)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.Algorithm3D", spec.ALGORITHM_3D)
        gmsh.model.mesh.generate(3)
        gmsh.write(str(path))
    finally:
        gmsh.finalize()


def _cap_geometry(gmsh, spec):
    """The cap's solid (y >= 0) and its physical groups in the current gmsh model."""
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
