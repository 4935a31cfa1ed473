# polyhop: `make demo` and `make test` work on a fresh clone (they create .venv first).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
STAMP  := $(VENV)/.installed
OUT    ?= out

# Headless rendering for MuJoCo (used by the sim parts); harmless elsewhere.
export MUJOCO_GL ?= egl

.PHONY: venv demo demo-plan test lint typecheck bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip >/dev/null
	# torch: the CPU build, pinned (an unpinned torch pulls a multi-GB CUDA build)
	$(PIP) install "torch==2.13.0"
	$(PIP) install -e ".[dev,sim,stack,gpu,sam2]"
	# Meta's sam2 (pyproject.toml's sam2 extra has its dependencies): no deps, no build isolation
	# (either would bring another torch), no CUDA extension
	SAM2_BUILD_CUDA=0 $(PIP) install --no-deps --no-build-isolation "sam2==1.1.0"
	touch $(STAMP)

# The whole sim stack, headless, on the built-in small forest: until the goal is reached or
# 60 s pass; prints the summary and the recording (view it with `rerun $(OUT)/demo/recording.rrd`).
demo: venv
	$(PY) -m polyhop.cli up --mode sim --stop-at-goal --duration 60 --run-dir $(OUT)/demo

# One plan of the larger demo forest, as plan.json and plan.png.
demo-plan: venv
	$(PY) -m polyhop.cli plan configs/scenarios/demo-forest.yaml --out plan.json --plot plan.png --check

# Two phases: the unit and component tests on both cores, then the whole-stack runs
# (tests/integration) one at a time with the machine to themselves: on 2 cores a stack run
# beside the other worker's tests starved its processes (tracking, liveness) now and then.
test: venv
	$(PY) -m pytest -q -n 2 tests --ignore=tests/integration
	$(PY) -m pytest -q tests/integration

# ruff's lint rules and format, the import layers and the types (mypy: the package, planning and
# control strict; pyproject.toml); all also run in `make test`. import-linter and mypy run on a
# copy of the sources in the installed layout (tests/test_architecture.py), which they need.
lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q tests/test_architecture.py

# mypy alone (its cache in .pytest_cache: the first run takes about a minute, later ones seconds)
typecheck: venv
	$(PY) -m pytest -q tests/test_architecture.py -k mypy

bench: venv
	mkdir -p $(OUT)
	$(PY) -m polyhop.cli bench planning --out $(OUT)/bench-planning.json

clean:
	rm -rf $(VENV) $(OUT) plan.json plan.png .pytest_cache .hypothesis
