"""Workflows built on ``fem_slip.solve``: λ sweeps with resume and MPI
(``sweep``), fits of their curves (``fits``), the critical repulsion
(``critical``) and figures (``figures``)."""
