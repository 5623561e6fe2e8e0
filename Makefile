# Two commands do all the set-up on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# MJX on the CPU needs this flag (jax 0.10.2: 20-100x faster rollouts, same results);
# it is set where processes start, never inside the library.
export XLA_FLAGS ?= --xla_cpu_use_fusion_emitters=false
# pytest workers for `make test` (pytest-xdist); `make test PYTEST_WORKERS=0` runs in-process.
PYTEST_WORKERS ?= 2
# Bytecode of the package and tests (pytest's assertion rewrites) is cached between runs
# (__pycache__, git-ignored): with PYTHONDONTWRITEBYTECODE set, every worker of every run
# recompiles them (about 4 s each here).
unexport PYTHONDONTWRITEBYTECODE
WHEEL_DIR := build/wheel-check
# The docstrings' examples run with the suite (pytest's doctest collection over the package).
DOCTESTS := --doctest-modules tests momobs_jax

.PHONY: demo test test-fast lint typecheck venv constraints wheel-check bench notebooks clean
.PHONY: docs

# Ranges in pyproject.toml, exact tested versions in constraints.txt (`make constraints`).
$(BIN)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test]"
	touch $@

venv: $(BIN)/.installed

demo: $(BIN)/.installed
	$(BIN)/momobs demo --out out

lint: $(BIN)/.installed
	$(BIN)/ruff check momobs_jax tests benchmarks .ci docs/reference
	$(BIN)/ruff format --check momobs_jax tests benchmarks .ci docs/reference

# mypy in its default mode over momobs_jax ([tool.mypy] in pyproject.toml).
typecheck: $(BIN)/.installed
	$(BIN)/mypy

# Everything (CI): lint, types, the whole suite over $(PYTEST_WORKERS) worker processes.
# The tests keep JAX's compilation cache in ~/.cache/momobs-jax/jax (tests/conftest.py): a
# CI runner that keeps that folder between runs compiles the MJX rollouts only once.
test: lint typecheck
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist loadgroup --no-loadscope-reorder --durations=20 $(DOCTESTS)

# The edit loop: every test not marked slow (the notebooks, the demo and CLI runs, the long
# MJX rollouts and studies, the compile-count tests, and all but one form or dtype of each
# parametrised equality), on the same workers as `make test` (1 min 53 s here, 616 tests, with
# a warm compilation cache, 2026-12-22; a third of it tracing and lowering to XLA).
test-fast: $(BIN)/.installed
	$(BIN)/python -m pytest -q -m "not slow" -n $(PYTEST_WORKERS) --dist loadgroup $(DOCTESTS)

# Rewrites constraints.txt from what the venv has installed (after an upgrade that passes).
constraints: $(BIN)/.installed
	$(BIN)/python .ci/constraints.py > constraints.txt

# Builds the sdist and, from it, the wheel (`python -m build`), installs the wheel with the
# constraints into a fresh venv and runs it from outside the source tree.
wheel-check: $(BIN)/.installed
	rm -rf $(WHEEL_DIR)
	$(BIN)/python -m build --outdir $(WHEEL_DIR)/dist .
	$(PYTHON) -m venv $(WHEEL_DIR)/venv
	$(WHEEL_DIR)/venv/bin/python -m pip install -q --upgrade pip
	$(WHEEL_DIR)/venv/bin/python -m pip install -q -c constraints.txt $(WHEEL_DIR)/dist/*.whl
	cd $(WHEEL_DIR) && venv/bin/python $(CURDIR)/.ci/wheel_smoke.py && venv/bin/momobs --help

# The documentation site (mkdocs.yml: docs/, the API reference from the docstrings, the
# notebooks as pages, not executed) into site/, strictly: a warning fails it. CI builds it too
# (tests/test_api_site.py, which also checks every public name has its entry).
docs: $(BIN)/.installed
	$(BIN)/mkdocs build --strict --site-dir site

# Every notebook at full size, executed and rendered (executed .ipynb + HTML) into out/notebooks/.
notebooks: $(BIN)/.installed
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test,notebooks]"
	$(BIN)/python -m ipykernel install --user --name momobs-jax >/dev/null
	mkdir -p out/notebooks
	for nb in notebooks/*.py; do \
	  name=$$(basename $$nb .py); \
	  $(BIN)/jupytext --to ipynb --output out/notebooks/$$name.ipynb $$nb && \
	  MPLBACKEND=module://matplotlib_inline.backend_inline $(BIN)/jupyter nbconvert --to notebook --execute --inplace \
	    --ExecutePreprocessor.timeout=3600 --ExecutePreprocessor.kernel_name=momobs-jax out/notebooks/$$name.ipynb && \
	  $(BIN)/jupyter nbconvert --to html out/notebooks/$$name.ipynb || exit 1; \
	done

# The CPU benchmarks (tables into out/bench/, curated in benchmarks/RESULTS.md); on a GPU
# through the device tool: `bash benchmarks/device.sh` (see its header).
bench: $(BIN)/.installed
	mkdir -p out/bench
	$(BIN)/python benchmarks/sim_cpu.py --seeds 64 | tee out/bench/sim_cpu.txt
	$(BIN)/python benchmarks/observer_throughput.py --B 1000,10000,100000,1000000 --T 1000 \
	  --numpy-max-work 2e8 --out out/bench/throughput_f32_T1000.md
	$(BIN)/python benchmarks/observer_throughput.py --B 1000,10000,100000 --T 10000 \
	  --numpy-max-work 2e8 --out out/bench/throughput_f32_T10000.md
	$(BIN)/python benchmarks/observer_throughput.py --B 1000,10000,100000,1000000 --T 1000 \
	  --x64 --numpy-max-work 2e8 --out out/bench/throughput_f64.md
	$(BIN)/python benchmarks/monte_carlo.py --gains 100 --seeds 8 --duration 2.0 \
	  --out out/bench/monte_carlo.md
	$(BIN)/python benchmarks/tuning_step.py --seeds 8 --starts 4 --out out/bench/tuning_step.md

clean:
	rm -rf $(VENV) out site .pytest_cache .mypy_cache $(WHEEL_DIR)
