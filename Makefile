# fem_slip: one command sets up and runs the main demo (`make demo`),
# one sets up and runs the tests (`make test`). Set-up is idempotent.
SHELL    := /bin/bash
.SHELLFLAGS := -eo pipefail -c
SYS_PY   := /usr/bin/python3
VENV     := .venv
PY       := $(VENV)/bin/python
APT_PKGS := libopenblas0-pthread python3-dolfinx-real python3-gmsh python3-meshio python3-venv \
            python3-pip python3-setuptools python3-wheel python3-scipy python3-matplotlib python3-pytest \
            python3-pytest-xdist python3-mpi4py openmpi-bin libegl1 libegl-mesa0
STAMP    := $(VENV)/.fem_slip-installed
RENDER   := pyvista==0.49.0 vtk==9.7.2      # off-screen pictures (PyPI), Debian's numpy kept

.PHONY: setup demo test test-trixie demo-trixie bench bench-pore bench-stacks validate cap-meshes clean
setup: $(STAMP)

# Debian's FEniCSx is built for /usr/bin/python3; install it with apt when missing. The same list
# serves Debian 12 (dolfinx 0.5.2) and 13 (0.9); libegl* is VTK's off-screen (EGL/Mesa) context.
.apt-done: Makefile
	@if ! dpkg -s $(APT_PKGS) >/dev/null 2>&1 \
	    || ! $(SYS_PY) -c "import dolfinx, gmsh, meshio, scipy, matplotlib, pytest, xdist, setuptools, ensurepip, mpi4py" 2>/dev/null; then \
	  apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $(APT_PKGS); \
	fi
	@touch $@

# The venv sees Debian's packages; the constraint keeps Debian's numpy (PETSc's ABI).
$(STAMP): .apt-done pyproject.toml
	@test -x $(PY) || $(SYS_PY) -m venv --system-site-packages $(VENV)
	@$(SYS_PY) -c "import numpy; print('numpy==' + numpy.__version__)" > $(VENV)/constraints.txt
	$(PY) -m pip install -q --no-build-isolation --no-deps -e . -c $(VENV)/constraints.txt
	$(PY) -m pip install -q $(RENDER) -c $(VENV)/constraints.txt
	@touch $@

demo: setup
	$(PY) demos/impermeable_repulsive_wall.py --out out/demo

# two pytest-xdist workers, whole files each (a file's module fixtures computed once)
test: setup
	$(PY) -m pytest -q -n 2 --dist loadfile tests

# the same suite (and the main demo) on Debian 13's dolfinx 0.9, in a debootstrap root that is
# made on first use (a few minutes) and kept (.ci/trixie; needs root)
test-trixie:
	.ci/trixie test

demo-trixie:
	.ci/trixie demo

# the presets' cap meshes shipped in meshes/caps/ (run on Debian 12's gmsh; see meshes/make_caps.py)
cap-meshes: setup
	$(PY) meshes/make_caps.py

# the benchmark tables of docs/ (tens of minutes; results in benchmarks/results/, copied into docs/*.md)
bench: setup
	mkdir -p benchmarks/results
	$(PY) benchmarks/bench_presets.py --picard | tee benchmarks/results/presets.md
	$(PY) benchmarks/bench_critical.py | tee benchmarks/results/critical.md
	$(PY) benchmarks/bench_weak_flow.py | tee benchmarks/results/weak_flow.md
	$(PY) benchmarks/bench_darcy.py | tee benchmarks/results/darcy.md
	$(PY) benchmarks/bench_sphere.py | tee benchmarks/results/sphere_rh0.md
	$(PY) benchmarks/stress.py --out benchmarks/results/stress.csv | tee benchmarks/results/stress.md
	$(PY) benchmarks/bench_sticking.py | tee benchmarks/results/sticking.md
	$(PY) benchmarks/bench_critical_branches.py | tee benchmarks/results/critical_branches.md
	$(PY) benchmarks/bench_accuracy.py | tee benchmarks/results/accuracy.md
	$(PY) benchmarks/bench_sticking_refined.py | tee benchmarks/results/sticking_refined.md
	$(PY) benchmarks/bench_interactive.py
	$(PY) benchmarks/update_docs.py

# the FEM pore flow on refined films (hours in all: cached tasks, rerun to resume)
bench-pore: setup
	$(PY) benchmarks/bench_pore_refined.py

# bench_presets on `default` on both stacks, with OpenBLAS's default threads and with one:
# benchmarks/results/stacks-{bookworm,trixie}[-1thread].md
STACK_BENCH := benchmarks/bench_presets.py --presets default --states 0,1,4
bench-stacks: setup
	mkdir -p benchmarks/results
	$(PY) $(STACK_BENCH) | tee benchmarks/results/stacks-bookworm.md
	.ci/trixie -- '.venv/bin/python $(STACK_BENCH)' | tee benchmarks/results/stacks-trixie.md
	OPENBLAS_NUM_THREADS=1 $(PY) $(STACK_BENCH) | tee benchmarks/results/stacks-bookworm-1thread.md
	OPENBLAS_NUM_THREADS=1 .ci/trixie -- '.venv/bin/python $(STACK_BENCH)' | tee benchmarks/results/stacks-trixie-1thread.md

# docs/validation.md: the published claims checked one by one (benchmarks/validate.py; ~80 min from
# scratch on two cores plus ~2 h for claim 4d's FEM sticking points, shared with `make bench-pore`;
# incremental: cached tasks in benchmarks/results/validation_runs/)
validate: setup
	cd benchmarks && ../$(PY) validate.py

clean:
	rm -rf $(VENV) .apt-done out
