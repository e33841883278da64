"""Architecture: the package's layers import downward only, there is no
import cycle (function-level imports included), and dolfinx/PETSc are
called from the finite-element backend alone."""
import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "fem_slip"

# rank of each layer; a module may import modules of its own rank or lower
LAYERS = [
    (0, ("params", "options", "storage", "analytic", "limits", "progress", "farm")),
    (1, ("fem",)),
    (2, ("model",)),
    (3, ("solvers",)),
    (4, ("io",)),
    (5, ("driver",)),
    (6, ("workflows",)),
    (7, ("cli", "__main__", "__init__")),
]
BACKEND_ONLY = ("dolfinx", "petsc4py")          # the FE stack: fem/backend.py only
# weak forms, and the backend's mesh domain (ufl.Mesh of a basix/ufl element: version-specific)
UFL_ALLOWED = ("model.film", "model.observables", "model.porous.fem_map", "fem.backend")


def _modules():
    out = {}
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG).with_suffix("")
        parts = list(rel.parts)
        is_pkg = parts[-1] == "__init__"
        name = ".".join(parts[:-1] if is_pkg else parts) or "__init__"
        out[name] = (path, is_pkg)
    return out


def _rank(name: str) -> int:
    head = name.split(".")[0]
    for rank, heads in LAYERS:
        if head in heads:
            return rank
    raise AssertionError(f"module {name!r} is in no layer: add it to LAYERS")


def _imports(name, path, is_pkg, modules):
    """(imported package-internal module, line) for every import statement
    anywhere in the module (top level and inside functions), plus external
    top-level package names."""
    tree = ast.parse(path.read_text(), str(path))
    pkg_parts = name.split(".") if is_pkg else name.split(".")[:-1]
    if name == "__init__":
        pkg_parts = []
    internal, external = [], []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("fem_slip"):
                    internal.append((a.name[len("fem_slip."):] or "__init__", node.lineno))
                else:
                    external.append((a.name.split(".")[0], node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                mod = node.module or ""
                if not mod.startswith("fem_slip"):
                    external.append((mod.split(".")[0], node.lineno))
                    continue
                base = mod[len("fem_slip."):] if mod != "fem_slip" else ""
            else:
                up = pkg_parts[: len(pkg_parts) - (node.level - 1)]
                base = ".".join(up + ([node.module] if node.module else []))
            for a in node.names:
                cand = f"{base}.{a.name}" if base else a.name
                target = cand if cand in modules else (base or "__init__")
                internal.append((target, node.lineno))
    return internal, external


MODULES = _modules()
GRAPH = {}
for _name, (_path, _is_pkg) in MODULES.items():
    GRAPH[_name] = _imports(_name, _path, _is_pkg, MODULES)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_go_downward(name):
    internal, _ = GRAPH[name]
    for target, line in internal:
        assert target in MODULES, f"{name}:{line} imports unknown module {target!r}"
        assert _rank(target) <= _rank(name), (
            f"{name} (layer {_rank(name)}) imports {target} (layer {_rank(target)}) at line {line}")


def test_no_import_cycle():
    """Depth-first search over all package-internal imports (function-level
    ones too): any back edge is a cycle, reported with its path."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t, _ in GRAPH[m][0]:
            if t == m or t not in GRAPH:
                continue
            if state.get(t) == "open":
                cycle = stack[stack.index(t):] + [t]
                raise AssertionError("import cycle: " + " → ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)


def test_the_fe_stack_is_behind_the_backend():
    for name, (internal, external) in GRAPH.items():
        for pkg, line in external:
            if pkg in BACKEND_ONLY:
                assert name == "fem.backend", f"{name}:{line} imports {pkg}; go through fem_slip.fem.backend"
            if pkg == "ufl":
                assert name in UFL_ALLOWED, f"{name}:{line} imports ufl outside the weak-form modules"


def test_the_checker_sees_a_cycle_and_an_upward_import(tmp_path):
    """The walker itself: relative function-level imports are resolved."""
    src = "def f():\n    from ..driver import solve\n    from . import film\n"
    (tmp_path / "m.py").write_text(src)
    internal, _ = _imports("model.coupled", tmp_path / "m.py", False, MODULES)
    assert ("driver", 2) in internal and ("model.film", 3) in internal


def _set_statuses(tree):
    """(status, line) of every literal status the code sets: `x.status = "s"`,
    `status="s"` in a call, `Branch(points, folds, "s")`, `return "s"` or a
    returned tuple led by one in a function whose name says it decides a status."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant):
            if any(isinstance(t, ast.Attribute) and t.attr == "status" for t in node.targets):
                out.append((node.value.value, node.lineno))
        elif isinstance(node, ast.Call):
            out += [(k.value.value, node.lineno) for k in node.keywords
                    if k.arg == "status" and isinstance(k.value, ast.Constant)]
            if getattr(node.func, "id", None) == "Branch" and len(node.args) > 2:
                arg = node.args[2]
                consts = [arg] if isinstance(arg, ast.Constant) else [v for v in ast.walk(arg) if isinstance(v, ast.Constant)]
                out += [(c.value, node.lineno) for c in consts if isinstance(c.value, str)]
        elif isinstance(node, ast.FunctionDef) and node.name in ("classify", "_status"):
            for r in ast.walk(node):
                if isinstance(r, ast.Return) and r.value is not None:
                    lead = r.value.elts[0] if isinstance(r.value, ast.Tuple) else r.value
                    consts = [lead] if isinstance(lead, ast.Constant) else [
                        v for v in ast.walk(lead) if isinstance(v, ast.Constant)]
                    out += [(c.value, r.lineno) for c in consts if isinstance(c.value, str)]
    return out


def test_every_status_the_code_sets_is_in_the_one_vocabulary():
    """solvers/report.py documents every status; a new one must be added there."""
    from fem_slip.solvers import report
    vocabulary = set(report.REPORT_STATUSES + report.TRACE_STATUSES + report.BRANCH_ENDS + report.SWEEP_STATUSES
                     + report.PHASE_STATUSES)
    found = []
    for name, (path, _) in MODULES.items():
        found += [(s, name, line) for s, line in _set_statuses(ast.parse(path.read_text()))]
    assert len(found) > 20, f"the scan found only {len(found)} status assignments: it no longer sees the code"
    unknown = [f"{name}:{line} sets {s!r}" for s, name, line in found if s not in vocabulary]
    assert not unknown, "statuses missing from solvers/report.py: " + "; ".join(unknown)
    assert set(report.PATH_STATUS_OF_END) <= set(report.BRANCH_ENDS)
    assert set(report.PATH_STATUS_OF_END.values()) <= set(report.PATH_STATUSES)
