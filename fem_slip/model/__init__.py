"""The model: one module per equation of docs/formulation.md — ``grid``
(the film grid), ``film`` (Reynolds, R), ``elastic`` (half-space
deflection, E), ``repulsion`` (D), ``porous`` (Darcy pore flow, P),
``observables``; ``coupled`` assembles them into one residual and Jacobian;
``transfer`` moves fields between nested grids."""
