"""fem_slip: finite-element soft lubrication of (permeable) particles near
(repulsive) walls. Equations and scalings: docs/formulation.md.

    >>> import fem_slip
    >>> res = fem_slip.solve(fem_slip.State(lam=0.1, Cr=2.0), "coarse")
    >>> res.converged, round(res.H_min, 4)
    (True, 0.2413)

Layers (each imports only from the layers below it; tests/test_layers.py):
``params``/``options``/``storage``/``analytic`` → ``fem`` (dolfinx backend) →
``model`` (one module per equation) → ``solvers`` → ``io`` → ``driver``
(``solve``) → ``workflows`` (sweeps, fits, critical repulsion, figures) →
``cli``. ``solve`` is one solve; ``answer`` (``workflows.state``) answers every state, a
permeable particle below its sticking point with status ``sticks`` and λ_s. The heavy layers
are imported on first use of ``solve``, the
workflows (``run_sweep``, ``stick_point``, ``critical_repulsion``) on first use.
"""
from .options import PoreFlowOptions, SolverOptions
from .params import ParameterError, PhysicalInputs, Scales, State

__version__ = "0.2.0"

_LAZY = {"solve": "driver", "answer": "workflows.state", "Cache": "driver", "clear_cache": "driver", "FilmGrid": "model.grid",
         "Result": "io.result", "SweepSpec": "workflows.sweep", "run_sweep": "workflows.sweep",
         "StickSpec": "workflows.sticking", "stick_point": "workflows.sticking",
         "CriticalSpec": "workflows.critical", "critical_repulsion": "workflows.critical"}


def __getattr__(name):
    # the driver pulls in dolfinx: import it when first asked for, not on `import fem_slip`
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'fem_slip' has no attribute {name!r}")


__all__ = ["State", "PhysicalInputs", "Scales", "ParameterError", "SolverOptions", "PoreFlowOptions", "FilmGrid",
           "Result", "Cache", "solve", "answer", "clear_cache", "SweepSpec", "run_sweep", "StickSpec", "stick_point",
           "CriticalSpec", "critical_repulsion"]
