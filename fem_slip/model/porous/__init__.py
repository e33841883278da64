"""Pore flow (P) inside a permeable particle: the gmsh cap meshes
(``meshes``), the Dirichlet-to-Neumann map of the 3D Darcy (Laplace) problem
by finite elements (``fem_map.DarcyFEM``) or by a half-space BEM
(``bem_map.DarcyBEM``), both reduced to the film grid (``base``), and the
half-space map as the Laplacian of the 1/r potential
(``halfspace_map.DarcyHalfSpace``: no 3D mesh, an operator on quadtrees)."""
