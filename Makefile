# Two commands from a fresh clone:  `make demo` (set up + one Stanley lap)  and  `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TRACKS ?= $(abspath ../shared/tracks)
export GLC_TRACKS_DIR ?= $(TRACKS)

.PHONY: setup demo test test-portability test-all bench paper clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

# The CPU build of torch first (requirements-cpu.txt), then the project with its test extras.
$(VENV)/.installed: $(BIN)/python pyproject.toml requirements-cpu.txt
	$(BIN)/pip install -r requirements-cpu.txt
	$(BIN)/pip install -e '.[test]'
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(BIN)/python launch/run.py controller=stanley track=kyalami perturb=none

# The test command (CI runs this): the whole suite but the `slow` tests.
test: setup
	$(BIN)/python -m pytest -m "not slow" -q

# The numerics-sensitive tests (cross-path comparisons, tests/numerics.py) again under other CPU
# kernel paths: ATEN_CPU_CAPABILITY=default / avx2, MKL_ENABLE_INSTRUCTIONS=SSE4_2 MKL_CBWR=COMPATIBLE,
# 2 torch threads per test (CI runs this after `make test`; tests/portability.py).
test-portability: setup
	$(BIN)/python tests/portability.py

test-all: setup
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python benchmarks/bench_plants.py
	$(BIN)/python benchmarks/bench_glc.py

# The paper's evaluation (66 cells, batched mode) and its report in outputs/experiments/paper_batched/.
paper: setup
	$(BIN)/python launch/run.py +experiment=paper_batched

clean:
	rm -rf $(VENV) outputs .pytest_cache
