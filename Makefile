# Two commands do all the set-up on a fresh machine with only Python:
#   make demo   - create .venv if missing, install the package, run the main job
#   make test   - the same set-up, then the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint check-model clean kernels

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

# the per-sample kernels compiled ahead of time (scara_drake/kernels/compiled.py; a no-op when the
# module of the current sources exists); without a C compiler numba's JIT kernels run instead
kernels: $(STAMP)
	$(BIN)/scara-drake build-kernels || echo "make: the kernels are not compiled ahead of time; numba's JIT kernels will run"

demo: kernels
	$(BIN)/scara-drake check-model --states 50
	$(BIN)/scara-drake simulate --controller hinf --reference setpoint3 --out out/demo

test: kernels
	MPLBACKEND=Agg $(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check scara_drake tests examples

check-model: $(STAMP)
	$(BIN)/scara-drake check-model

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
