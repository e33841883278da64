"""The finite-element backend: every dolfinx and PETSc call of fem_slip
(``backend``). A later dolfinx (``fem.functionspace``, ``u.x.petsc_vec``,
``gmshio.read_from_msh`` …) is a change to ``backend.py`` alone."""
