# Two commands do all the set-up on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# MJX on the CPU needs this flag (jax 0.10.2: 20-100x faster rollouts, same results);
# it is set where processes start, never inside the library.
export XLA_FLAGS ?= --xla_cpu_use_fusion_emitters=false

.PHONY: demo test lint venv bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $@

venv: $(BIN)/.installed

demo: $(BIN)/.installed
	$(BIN)/momobs demo --out out

lint: $(BIN)/.installed
	$(BIN)/ruff check momobs_jax tuning tests benchmarks
	$(BIN)/ruff format --check momobs_jax tuning tests benchmarks

test: lint
	$(BIN)/python -m pytest -q

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/sim_cpu.py --seeds 64

clean:
	rm -rf $(VENV) out .pytest_cache
