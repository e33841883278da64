"""The public entry points: every parameter and field documented (NumPy
style, Parameters/Returns), ``__all__`` naming what each module offers, and
the README's Python example run as written (a doctest, output included)."""
import dataclasses
import doctest
import importlib
import inspect
import re
from pathlib import Path

import pytest

import fem_slip

ROOT = Path(__file__).resolve().parent.parent
FUNCTIONS = ["fem_slip.workflows.sweep.run_sweep", "fem_slip.workflows.sticking.stick_point",
             "fem_slip.workflows.critical.critical_repulsion"]
CLASSES = ["fem_slip.options.SolverOptions", "fem_slip.options.PoreFlowOptions", "fem_slip.workflows.sweep.SweepSpec",
           "fem_slip.workflows.branch_end.StickSpec", "fem_slip.workflows.critical.CriticalSpec"]
MODULES = ["fem_slip", "fem_slip.options", "fem_slip.workflows.sweep", "fem_slip.workflows.sticking",
           "fem_slip.workflows.branch_end", "fem_slip.workflows.critical"]


def _object(path):
    module, _, name = path.rpartition(".")
    return getattr(importlib.import_module(module), name)


def _section(doc, title):
    """The names a NumPy-style section documents ("a, b : type" lines at its
    indentation), or None without that section."""
    lines = inspect.cleandoc(doc).splitlines()
    for i, line in enumerate(lines[:-1]):
        if line.strip() == title and set(lines[i + 1].strip()) == {"-"}:
            body = lines[i + 2:]
            break
    else:
        return None
    names = []
    for line in body:
        if not line.strip():
            break
        if not line.startswith(" "):
            names += [n.strip() for n in line.split(" :")[0].split(",")]
    return names


@pytest.mark.parametrize("path", FUNCTIONS)
def test_entry_point_documents_every_parameter_and_its_return(path):
    f = _object(path)
    documented = _section(f.__doc__, "Parameters")
    assert documented is not None and _section(f.__doc__, "Returns"), f"{path}: no Parameters/Returns section"
    assert documented == list(inspect.signature(f).parameters), f"{path} documents {documented}"


@pytest.mark.parametrize("path", CLASSES)
def test_options_and_specs_document_every_field(path):
    cls = _object(path)
    documented = _section(cls.__doc__, "Parameters")
    assert documented == [f.name for f in dataclasses.fields(cls)], f"{path} documents {documented}"


@pytest.mark.parametrize("name", MODULES)
def test_all_names_what_the_module_offers(name):
    module = importlib.import_module(name)
    assert len(set(module.__all__)) == len(module.__all__), module.__all__
    for attr in module.__all__:
        assert hasattr(module, attr), f"{name}.__all__ names {attr!r}, which it does not have"
    for path in FUNCTIONS + CLASSES:            # an entry point is offered by the module defining it
        if path.rpartition(".")[0] == name:
            assert path.rpartition(".")[2] in module.__all__, path


def test_the_entry_points_are_offered_at_the_top():
    for path in FUNCTIONS + CLASSES:
        name = path.rpartition(".")[2]
        assert name in fem_slip.__all__ and getattr(fem_slip, name) is _object(path), path


def test_readme_python_example_runs_as_written(tmp_path, monkeypatch):
    """README.md's `>>>` example (its output rounded so it is stable) and the
    package docstring's; files it writes go to a temporary directory."""
    monkeypatch.chdir(tmp_path)
    readme = doctest.testfile(str(ROOT / "README.md"), module_relative=False, encoding="utf-8")
    package = doctest.testmod(fem_slip)
    assert readme.attempted >= 10 and package.attempted >= 2, (readme, package)
    assert readme.failed == 0 and package.failed == 0, "the README's or fem_slip's example printed otherwise (above)"
    assert re.search(r"```python\n>>> ", (ROOT / "README.md").read_text("utf-8")), "the example is a >>> session"
